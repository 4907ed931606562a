"""Exact sparse 3-D convolution in plain PyTorch (CPU or any device): voxelisation, kernel maps, layers."""

from pipeline.sparse.conv import sparse_conv
from pipeline.sparse.kernel_map import (
    KernelMap,
    RowMaps,
    build_kernel_map,
    kernel_offsets,
    neighbour_rows,
    restrict_kernel_map,
    two_conv_maps,
)
from pipeline.sparse.nn import (
    SparseBatchNorm,
    SparseConv3d,
    SparseConvTranspose3d,
    SparseReLU,
    cat,
    relu,
)
from pipeline.sparse.tensor import CoordinateManager, SparseTensor
from pipeline.sparse.voxelize import Voxelization, voxelize, voxelize_batch

__all__ = [
    "CoordinateManager",
    "KernelMap",
    "RowMaps",
    "SparseBatchNorm",
    "SparseConv3d",
    "SparseConvTranspose3d",
    "SparseReLU",
    "SparseTensor",
    "Voxelization",
    "build_kernel_map",
    "cat",
    "kernel_offsets",
    "neighbour_rows",
    "relu",
    "restrict_kernel_map",
    "sparse_conv",
    "two_conv_maps",
    "voxelize",
    "voxelize_batch",
]
