"""Linearised int64 keys of voxel coordinates (b, x, y, z).

A key packs the batch index into the top 9 bits and each spatial coordinate, shifted by ``COORD_BIAS`` so that
negative coordinates are fine, into 18 bits: ``key = b << 54 | (x + bias) << 36 | (y + bias) << 18 | (z + bias)``.
Because every field stays inside its 18 bits (coordinates are validated to keep ``KEY_MARGIN`` free on both sides),
adding a kernel offset to a coordinate adds a constant to its key: ``key(g + d) = key(g) + offset_key(d)``.
Sorting keys sorts voxels by (b, x, y, z).
"""

from __future__ import annotations

import torch

AXIS_BITS = 18
BATCH_BITS = 9
COORD_BIAS = 1 << (AXIS_BITS - 1)
KEY_MARGIN = 256  # room left for kernel offsets: |offset| < KEY_MARGIN in grid units
COORD_LIMIT = COORD_BIAS - KEY_MARGIN  # valid grid coordinates: [-COORD_LIMIT, COORD_LIMIT)
MAX_BATCH = 1 << BATCH_BITS


def check_key_range(batch: torch.Tensor, grid: torch.Tensor) -> None:
    """Raise ValueError unless batch (M,) lies in [0, MAX_BATCH) and grid (M, 3) in [-COORD_LIMIT, COORD_LIMIT)."""
    if grid.numel() == 0:
        return
    low, high = int(grid.min()), int(grid.max())
    if low < -COORD_LIMIT or high >= COORD_LIMIT:
        raise ValueError(
            f"voxel coordinates span [{low}, {high}]; valid range is [{-COORD_LIMIT}, {COORD_LIMIT}) "
            "(use a larger voxel size or re-centre the cloud)"
        )
    b_low, b_high = int(batch.min()), int(batch.max())
    if b_low < 0 or b_high >= MAX_BATCH:
        raise ValueError(f"batch indices span [{b_low}, {b_high}]; valid range is [0, {MAX_BATCH})")


def pack_keys(batch: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Keys (M,) int64 of batch indices (M,) and grid coordinates (M, 3); ranges are not checked here."""
    shifted = grid.long() + COORD_BIAS
    return (
        (batch.long() << (3 * AXIS_BITS))
        | (shifted[:, 0] << (2 * AXIS_BITS))
        | (shifted[:, 1] << AXIS_BITS)
        | shifted[:, 2]
    )


def offset_keys(offsets: torch.Tensor) -> torch.Tensor:
    """Key increments (K,) int64 of grid offsets (K, 3): ``pack_keys(b, g + d) == pack_keys(b, g) + offset_keys(d)``."""
    offsets = offsets.long()
    return offsets[:, 0] * (1 << (2 * AXIS_BITS)) + offsets[:, 1] * (1 << AXIS_BITS) + offsets[:, 2]


def unpack_keys(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of ``pack_keys``: batch indices (M,) and grid coordinates (M, 3), int64."""
    field_mask = (1 << AXIS_BITS) - 1
    batch = keys >> (3 * AXIS_BITS)
    grid = torch.stack([(keys >> shift) & field_mask for shift in (2 * AXIS_BITS, AXIS_BITS, 0)], dim=1)
    return batch, grid - COORD_BIAS
