"""Sparse tensors and the per-batch cache of coordinates and kernel maps they share."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pipeline.sparse.kernel_map import KernelMap, build_kernel_map
from pipeline.sparse.keys import check_key_range, pack_keys, unpack_keys


class CoordinateManager:
    """Coordinates per tensor stride and kernel maps between strides, for one batch; built lazily, then reused.

    Coordinates at tensor stride S are ``floor(c / S) * S`` of the stride-1 coordinates c, deduplicated and sorted
    by (b, x, y, z); the stride-1 rows keep the order they were given in. All convolutions of a network on one batch
    share one manager, so a decoder's transposed conv reuses the map its encoder's strided conv built.
    """

    def __init__(self, coords: torch.Tensor) -> None:
        """coords: (M, 4) integer (batch, x, y, z) voxel coordinates at tensor stride 1, unique rows."""
        if coords.ndim != 2 or coords.shape[1] != 4:
            raise ValueError(f"coords must have shape (M, 4) (batch, x, y, z), got {tuple(coords.shape)}")
        if coords.dtype not in (torch.int32, torch.int64):
            raise ValueError(f"coords must be int32 or int64, got {coords.dtype}")
        coords = coords.long()
        check_key_range(coords[:, 0], coords[:, 1:])
        self._coords: dict[int, torch.Tensor] = {1: coords}
        self._sorted_keys: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self._kernel_maps: dict[tuple[int, int, int], KernelMap] = {}
        sorted_keys, _ = self.sorted_keys(1)
        if len(sorted_keys) > 1 and bool((sorted_keys[1:] == sorted_keys[:-1]).any()):
            raise ValueError("coords contain duplicate rows; voxelize the points first")

    @property
    def device(self) -> torch.device:
        return self._coords[1].device

    def coords(self, stride: int) -> torch.Tensor:
        """(M_S, 4) int64 coordinates at tensor stride ``stride`` (multiples of it)."""
        _check_stride(stride)
        if stride not in self._coords:
            fine = self._coords[1]
            grid = torch.div(fine[:, 1:], stride, rounding_mode="floor")
            unique_keys = torch.unique(pack_keys(fine[:, 0], grid), sorted=True)
            batch, coarse_grid = unpack_keys(unique_keys)
            self._coords[stride] = torch.cat([batch[:, None], coarse_grid * stride], dim=1)
        return self._coords[stride]

    def sorted_keys(self, stride: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Ascending keys (M_S,) of the stride-``stride`` voxels in their own grid units, and their rows (M_S,)."""
        if stride not in self._sorted_keys:
            coords = self.coords(stride)
            keys = pack_keys(coords[:, 0], torch.div(coords[:, 1:], stride, rounding_mode="floor"))
            self._sorted_keys[stride] = torch.sort(keys, stable=True)
        return self._sorted_keys[stride]

    def kernel_map(self, stride_in: int, stride_out: int, kernel_size: int) -> KernelMap:
        """The map of a k^3 conv from stride ``stride_in`` to ``stride_out`` (see ``pipeline.sparse.kernel_map``)."""
        _check_stride(stride_in)
        _check_stride(stride_out)
        if stride_out % stride_in:
            raise ValueError(f"stride_out must be a multiple of stride_in, got {stride_out} and {stride_in}")
        cache_key = (stride_in, stride_out, kernel_size)
        if cache_key not in self._kernel_maps:
            self._kernel_maps[cache_key] = self._build_kernel_map(stride_in, stride_out, kernel_size)
        return self._kernel_maps[cache_key]

    def _build_kernel_map(self, stride_in: int, stride_out: int, kernel_size: int) -> KernelMap:
        sorted_keys_in, order_in = self.sorted_keys(stride_in)
        coords_out = self.coords(stride_out)
        # output voxels expressed in input-stride grid units (exact: stride_in divides them)
        base_keys_out = pack_keys(coords_out[:, 0], torch.div(coords_out[:, 1:], stride_in, rounding_mode="floor"))
        _, order_out = self.sorted_keys(stride_out)  # ascending keys at stride_out ascend at stride_in too
        return build_kernel_map(
            sorted_keys_in, order_in, base_keys_out, kernel_size, stride_in == stride_out, order_out
        )


def _check_stride(stride: int) -> None:
    if stride < 1:
        raise ValueError(f"tensor stride must be a positive integer, got {stride}")


@dataclass(frozen=True, eq=False)
class SparseTensor:
    """Features (M, C) on the voxels of ``manager.coords(stride)`` (M, 4); ``stride`` is the tensor stride."""

    features: torch.Tensor
    stride: int
    manager: CoordinateManager

    def __post_init__(self) -> None:
        num_voxels = len(self.manager.coords(self.stride))
        if self.features.ndim != 2 or self.features.shape[0] != num_voxels:
            raise ValueError(
                f"features must have shape ({num_voxels}, C) for the {num_voxels} voxels at stride {self.stride}, "
                f"got {tuple(self.features.shape)}"
            )

    @classmethod
    def from_coords(cls, coords: torch.Tensor, features: torch.Tensor) -> SparseTensor:
        """A stride-1 tensor with a fresh manager; coords (M, 4) integer (batch, x, y, z), features (M, C)."""
        return cls(features, 1, CoordinateManager(coords))

    @property
    def coords(self) -> torch.Tensor:
        """(M, 4) int64 (batch, x, y, z), multiples of ``stride``."""
        return self.manager.coords(self.stride)

    def replace_features(self, features: torch.Tensor) -> SparseTensor:
        """The same voxels with new features (M, C')."""
        return SparseTensor(features, self.stride, self.manager)
