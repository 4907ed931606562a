"""Points -> integer voxel coordinates, keeping the mapping between raw points and voxels both ways."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

from pipeline.sparse.keys import check_key_range, pack_keys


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
