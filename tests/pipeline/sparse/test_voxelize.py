"""Voxelisation, linearised keys and coordinates per tensor stride."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.sparse import CoordinateManager, SparseTensor, voxelize, voxelize_batch
from pipeline.sparse.keys import COORD_LIMIT, offset_keys, pack_keys, unpack_keys
from pipeline.sparse.voxelize import is_voxelisation


def random_points(seed: int, num_points: int = 2000, scale: float = 5.0) -> np.ndarray:
    return np.random.default_rng(seed).normal(scale=scale, size=(num_points, 3)).astype(np.float32)


def test_voxelize_keeps_the_mapping_both_ways() -> None:
    points = random_points(0)
    coords, point_to_voxel, voxel_to_point = voxelize(points, 0.5)
    grid = torch.from_numpy(np.floor(points.astype(np.float64) / 0.5).astype(np.int64))
    assert (grid < 0).any()  # negative coordinates are covered
    assert torch.equal(coords[point_to_voxel, 1:], grid)
    assert torch.equal(coords[:, 0], torch.zeros(len(coords), dtype=torch.int64))
    assert len(torch.unique(coords, dim=0)) == len(coords) == len(np.unique(grid.numpy(), axis=0))
    # the representative is the lowest raw index inside its voxel
    assert torch.equal(point_to_voxel[voxel_to_point], torch.arange(len(coords)))
    lowest = torch.full((len(coords),), len(points)).scatter_reduce(
        0, point_to_voxel, torch.arange(len(points)), "amin"
    )
    assert torch.equal(voxel_to_point, lowest)


def test_voxels_are_sorted_by_batch_then_xyz() -> None:
    coords = voxelize(random_points(1), 0.3).coords
    keys = pack_keys(coords[:, 0], coords[:, 1:])
    assert bool((keys[1:] > keys[:-1]).all())
    assert np.array_equal(coords.numpy(), np.unique(coords.numpy(), axis=0))


def test_voxelize_batch_indexes_the_concatenation() -> None:
    cloud_a, cloud_b = random_points(2, 500), random_points(3, 700)
    coords, point_to_voxel, voxel_to_point = voxelize_batch([cloud_a, cloud_b], 0.5)
    both = torch.from_numpy(np.concatenate([cloud_a, cloud_b]))
    batch = torch.cat([torch.zeros(500, dtype=torch.int64), torch.ones(700, dtype=torch.int64)])
    assert torch.equal(coords[point_to_voxel, 0], batch)
    assert torch.equal(coords[:, 1:], torch.floor(both[voxel_to_point].double() / 0.5).long())
    assert len(coords) == len(voxelize(cloud_a, 0.5).coords) + len(voxelize(cloud_b, 0.5).coords)


def test_voxelize_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="voxel_size"):
        voxelize(random_points(0), 0.0)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        voxelize(np.zeros((4, 2)), 0.3)
    with pytest.raises(ValueError, match="valid range"):
        voxelize(np.array([[0.0, 0.0, (COORD_LIMIT + 5) * 0.3]]), 0.3)
    with pytest.raises(ValueError, match="batch_index"):
        voxelize(random_points(0, 10), 0.3, batch_index=np.zeros(3, dtype=np.int64))


def test_keys_are_linear_in_offsets_and_invertible() -> None:
    gen = torch.Generator().manual_seed(0)
    grid = torch.randint(-COORD_LIMIT, COORD_LIMIT, (1000, 3), generator=gen)
    batch = torch.randint(0, 300, (1000,), generator=gen)
    offsets = torch.randint(-5, 6, (1000, 3), generator=gen)
    assert torch.equal(pack_keys(batch, grid + offsets), pack_keys(batch, grid) + offset_keys(offsets))
    unpacked_batch, unpacked_grid = unpack_keys(pack_keys(batch, grid))
    assert torch.equal(unpacked_batch, batch) and torch.equal(unpacked_grid, grid)


def test_coordinates_per_stride_are_floored_multiples() -> None:
    coords = voxelize(random_points(4), 0.3).coords
    manager = CoordinateManager(coords)
    coords_np = coords.numpy()
    for stride in (2, 4, 8):
        coarse = np.concatenate([coords_np[:, :1], np.floor_divide(coords_np[:, 1:], stride) * stride], axis=1)
        expected = np.unique(coarse, axis=0)
        assert np.array_equal(manager.coords(stride).numpy(), expected)


def test_manager_keeps_the_given_row_order_and_rejects_duplicates() -> None:
    coords = voxelize(random_points(5), 0.3).coords
    shuffled = coords[torch.randperm(len(coords), generator=torch.Generator().manual_seed(0))]
    assert torch.equal(SparseTensor.from_coords(shuffled, torch.ones(len(coords), 1)).coords, shuffled)
    with pytest.raises(ValueError, match="duplicate"):
        CoordinateManager(torch.cat([coords, coords[:1]]))
    with pytest.raises(ValueError, match=r"shape \(M, 4\)"):
        CoordinateManager(coords[:, 1:])
    with pytest.raises(ValueError, match="int32 or int64"):
        CoordinateManager(coords.double())
    with pytest.raises(ValueError, match="features must have shape"):
        SparseTensor.from_coords(coords, torch.ones(len(coords) + 1, 1))


def test_is_voxelisation_accepts_exactly_the_voxelisers_map(shared_data) -> None:
    raw = np.fromfile(shared_data / "semantickitti_scan" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    points = raw[:, :3]  # a strided view, as archives hand out
    voxels = voxelize(points, 0.3)
    voxel_to_point, point_to_voxel = voxels.voxel_to_point.numpy(), voxels.point_to_voxel.numpy()
    assert is_voxelisation(points, 0.3, voxel_to_point)
    assert is_voxelisation(points.astype(np.float64), 0.3, voxel_to_point)
    assert not is_voxelisation(points, 0.5, voxel_to_point)
    assert not is_voxelisation(points, 0.3, voxel_to_point[::-1].copy())  # out of key order
    assert not is_voxelisation(points, 0.3, np.delete(voxel_to_point, 7))  # a voxel left out
    extra = np.concatenate([points, np.float32([[500.0, 0.0, 0.0]])])  # a point in a voxel the map lacks
    assert not is_voxelisation(extra, 0.3, voxel_to_point)
    crowded = np.flatnonzero(np.bincount(point_to_voxel) > 1)[0]
    not_lowest = voxel_to_point.copy()
    not_lowest[crowded] = np.flatnonzero(point_to_voxel == crowded)[1]  # another point of the same voxel
    assert not is_voxelisation(points, 0.3, not_lowest)
    moved = points.copy()
    moved[5] += 1.0  # a point into another voxel
    assert not is_voxelisation(moved, 0.3, voxel_to_point)
    for bad in (np.nan, 1e9):  # what voxelize cannot key
        broken = points.copy()
        broken[9, 1] = bad
        assert not is_voxelisation(broken, 0.3, voxel_to_point)
    assert not is_voxelisation(points, 0.3, np.zeros(0, dtype=np.int64))
    assert is_voxelisation(points[:0], 0.3, np.zeros(0, dtype=np.int64))


@pytest.mark.parametrize("voxel_size", [0.05, 0.1, 0.25, 0.3, 0.7])
def test_is_voxelisation_floors_as_voxelize_on_voxel_boundaries(voxel_size: float) -> None:
    # points on multiples of the voxel size in float32 and one step either side, where a floor computed another
    # way (a reciprocal, float32) would put some in the neighbouring voxel
    rng = np.random.default_rng(int(voxel_size * 100))
    on_grid = (rng.integers(-400, 400, size=(6000, 3)) * np.float32(voxel_size)).astype(np.float32)
    on_grid[::3] = np.nextafter(on_grid[::3], np.float32(np.inf))
    on_grid[1::3] = np.nextafter(on_grid[1::3], np.float32(-np.inf))
    points = np.concatenate([on_grid, random_points(1, 3000, scale=20.0)])
    voxel_to_point = voxelize(points, voxel_size).voxel_to_point.numpy()
    assert is_voxelisation(points, voxel_size, voxel_to_point)
    for delta in (-1, 1):  # the neighbouring voxels' maps are not this one
        shifted = voxelize(points + np.float32(delta * voxel_size / 2), voxel_size).voxel_to_point.numpy()
        assert not is_voxelisation(points, voxel_size, shifted)
