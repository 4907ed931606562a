"""Points -> integer voxel coordinates, keeping the mapping between raw points and voxels both ways."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from numba import njit

from pipeline.sparse.keys import AXIS_BITS, COORD_BIAS, COORD_LIMIT, check_key_range, pack_keys


class Voxelization(NamedTuple):
    """Occupied voxels of a (batched) cloud, sorted by (b, x, y, z).

    coords: (M, 4) int64, columns (batch, x, y, z) in voxel units.
    point_to_voxel: (N,) int64, the voxel row of every raw point (``inverse``).
    voxel_to_point: (M,) int64, one representative raw point per voxel (the lowest raw index in it).
    """

    coords: torch.Tensor
    point_to_voxel: torch.Tensor
    voxel_to_point: torch.Tensor


def voxelize(
    points: torch.Tensor | np.ndarray,
    voxel_size: float,
    batch_index: torch.Tensor | np.ndarray | None = None,
    device: torch.device | str | None = None,
) -> Voxelization:
    """Quantise points (N, 3) to voxels of edge ``voxel_size``: voxel = floor(point / voxel_size).

    ``batch_index`` (N,) assigns points to clouds of a batch (all 0 when None). Tensors stay on their device unless
    ``device`` is given; numpy input goes to ``device`` (CPU by default).
    """
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    points_t = torch.as_tensor(points, device=device)
    if points_t.ndim != 2 or points_t.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {tuple(points_t.shape)}")
    num_points = points_t.shape[0]
    if batch_index is None:
        batch = torch.zeros(num_points, dtype=torch.int64, device=points_t.device)
    else:
        batch = torch.as_tensor(batch_index, device=points_t.device).long()
        if batch.shape != (num_points,):
            raise ValueError(f"batch_index must have shape ({num_points},), got {tuple(batch.shape)}")
    # float64 so that the floor does not depend on the input precision
    grid = torch.floor(points_t.double() / voxel_size).long()
    check_key_range(batch, grid)
    keys = pack_keys(batch, grid)  # (N,)
    unique_keys, point_to_voxel = torch.unique(keys, sorted=True, return_inverse=True)
    raw_index = torch.arange(num_points, device=points_t.device)
    voxel_to_point = torch.full((len(unique_keys),), num_points, dtype=torch.int64, device=points_t.device)
    voxel_to_point.scatter_reduce_(0, point_to_voxel, raw_index, reduce="amin")
    coords = torch.cat([batch[voxel_to_point, None], grid[voxel_to_point]], dim=1)
    return Voxelization(coords, point_to_voxel, voxel_to_point)


def voxelize_batch(
    clouds: Sequence[torch.Tensor | np.ndarray], voxel_size: float, device: torch.device | str | None = None
) -> Voxelization:
    """Voxelise several clouds (N_b, 3) as batch items 0..B-1.

    Indices refer to the concatenation of the clouds in order: ``point_to_voxel`` is (sum N_b,) and
    ``voxel_to_point`` indexes the concatenated raw points.
    """
    if len(clouds) == 0:
        raise ValueError("voxelize_batch needs at least one cloud, got none")
    tensors = [torch.as_tensor(cloud, device=device) for cloud in clouds]
    batch_index = torch.cat(
        [torch.full((len(t),), b, dtype=torch.int64, device=t.device) for b, t in enumerate(tensors)]
    )
    return voxelize(torch.cat(tensors), voxel_size, batch_index)


def is_voxelisation(points: np.ndarray, voxel_size: float, voxel_to_point: np.ndarray) -> bool:
    """Whether ``voxel_to_point`` (M,) is ``voxelize(points, voxel_size).voxel_to_point`` for points (N, 3), without
    voxelising again.

    voxelize orders voxels by key and represents each by its lowest point index, so the map is that one iff the
    representatives' keys rise strictly, every point's key is among them, and no point of a voxel precedes its
    representative. One pass over the points looks each key up in a hash table of the M voxel keys (numba): 1.8
    against 6.1-6.7 ms for the same checks in torch (searchsorted into the voxel keys) on the 123k-point KITTI scan.
    """
    num_points = len(points)
    if len(voxel_to_point) == 0 or voxel_to_point.min() < 0 or voxel_to_point.max() >= num_points:
        return num_points == 0 and len(voxel_to_point) == 0
    representatives = np.ascontiguousarray(voxel_to_point, dtype=np.int64)
    return bool(_is_voxelisation(np.asarray(points), float(voxel_size), representatives))


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing's multiplier


@njit(cache=True)
def _voxel_key(point, voxel_size):
    """voxelize's key of one point in batch 0 (float64 floor of point / voxel_size); -1 outside the key range."""
    key = np.int64(0)
    for axis in range(3):
        grid = np.floor(np.float64(point[axis]) / voxel_size)
        if not (grid >= -COORD_LIMIT and grid < COORD_LIMIT):  # NaN fails too
            return -1
        key = (key << AXIS_BITS) | (np.int64(grid) + COORD_BIAS)
    return key


@njit(cache=True)
def _is_voxelisation(points, voxel_size, representatives):
    num_voxels = len(representatives)
    voxel_keys = np.empty(num_voxels, dtype=np.int64)
    for v in range(num_voxels):
        voxel_keys[v] = _voxel_key(points[representatives[v]], voxel_size)
        if voxel_keys[v] < 0 or (v > 0 and voxel_keys[v] <= voxel_keys[v - 1]):
            return False
    # the voxels' keys in an open-addressing table at most half full, probed linearly
    bits = 1
    while (1 << bits) < 2 * num_voxels:
        bits += 1
    mask, shift = (1 << bits) - 1, np.uint64(64 - bits)
    table = np.full(1 << bits, -1, dtype=np.int64)
    for v in range(num_voxels):
        slot = np.int64((np.uint64(voxel_keys[v]) * _GOLDEN) >> shift)
        while table[slot] >= 0:
            slot = (slot + 1) & mask
        table[slot] = v
    for n in range(len(points)):
        key = _voxel_key(points[n], voxel_size)
        if key < 0:
            return False
        slot = np.int64((np.uint64(key) * _GOLDEN) >> shift)
        while table[slot] >= 0 and voxel_keys[table[slot]] != key:
            slot = (slot + 1) & mask
        if table[slot] < 0 or representatives[table[slot]] > n:
            return False
    return True
