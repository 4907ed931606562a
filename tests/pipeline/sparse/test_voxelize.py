"""Voxelisation, linearised keys and coordinates per tensor stride."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.sparse import CoordinateManager, SparseTensor, voxelize, voxelize_batch
from pipeline.sparse.keys import COORD_LIMIT, offset_keys, pack_keys, unpack_keys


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
