"""Sparse-tensor layers: convolutions (submanifold, strided, transposed, 1x1), BatchNorm, ReLU, concatenation."""

from __future__ import annotations

import math

import torch
from torch import nn

from pipeline.sparse.conv import sparse_conv
from pipeline.sparse.tensor import SparseTensor


class _KernelConv(nn.Module):
    """Holds the weight (k^3, C_in, C_out) and optional bias (C_out,) of a sparse conv."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int, bias: bool) -> None:
        super().__init__()
        if in_channels < 1 or out_channels < 1:
            raise ValueError(f"channel counts must be >= 1, got in={in_channels}, out={out_channels}")
        if kernel_size < 1 or stride < 1:
            raise ValueError(f"kernel_size and stride must be >= 1, got kernel_size={kernel_size}, stride={stride}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride = kernel_size, stride
        self.weight = nn.Parameter(torch.empty(kernel_size**3, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None

    def reset_parameters(self, fan_in: int) -> None:
        """Uniform in +-1/sqrt(fan_in), as MinkowskiEngine initialises its kernels."""
        bound = 1.0 / math.sqrt(fan_in)
        with torch.no_grad():
            self.weight.uniform_(-bound, bound)
            if self.bias is not None:
                self.bias.uniform_(-bound, bound)

    def _add_bias(self, features: torch.Tensor) -> torch.Tensor:
        return features if self.bias is None else features + self.bias

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
            f"bias={self.bias is not None}"
        )


class SparseConv3d(_KernelConv):
    """Sparse conv: submanifold (stride 1, odd kernel, output on the input voxels) or strided.

    A stride-f conv maps a tensor at tensor stride s to the voxels at stride s f (``floor(c / (s f)) * s f``);
    ``kernel_size == 1, stride == 1`` is a per-voxel linear layer. Kernel offsets: see ``pipeline.sparse.kernel_map``.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1, bias: bool = False):
        super().__init__(in_channels, out_channels, kernel_size, stride, bias)
        if stride == 1 and kernel_size % 2 == 0:
            raise ValueError(f"a submanifold (stride 1) conv needs an odd kernel_size, got {kernel_size}")
        self.reset_parameters(in_channels * kernel_size**3)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if self.kernel_size == 1 and self.stride == 1:
            return x.replace_features(self._add_bias(x.features @ self.weight[0]))
        stride_out = x.stride * self.stride
        kernel_map = x.manager.kernel_map(x.stride, stride_out, self.kernel_size)
        features = sparse_conv(x.features, self.weight, kernel_map)
        return SparseTensor(self._add_bias(features), stride_out, x.manager)


class SparseConvTranspose3d(_KernelConv):
    """Transposed strided conv from tensor stride S back to the existing voxels at stride S / f.

    It uses the pairs of the stride-f conv from S / f to S, swapped: fine voxel i receives coarse voxel o through
    offset d when ``i = o + (S / f) d`` (dense equivalent: ``conv_transpose3d(stride=f, padding=(k - 1) // 2)``).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int, bias: bool = False):
        super().__init__(in_channels, out_channels, kernel_size, stride, bias)
        if stride < 2:
            raise ValueError(f"a transposed conv needs stride >= 2, got {stride}")
        self.reset_parameters(out_channels * kernel_size**3)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.stride % self.stride:
            raise ValueError(f"tensor stride {x.stride} is not divisible by the transposed conv stride {self.stride}")
        stride_out = x.stride // self.stride
        kernel_map = x.manager.kernel_map(stride_out, x.stride, self.kernel_size).transposed
        features = sparse_conv(x.features, self.weight, kernel_map)
        return SparseTensor(self._add_bias(features), stride_out, x.manager)


class SparseBatchNorm(nn.Module):
    """BatchNorm over the voxels of a sparse tensor (``nn.BatchNorm1d`` on its features)."""

    def __init__(self, num_channels: int, momentum: float = 0.1, eps: float = 1e-5) -> None:
        super().__init__()
        self.norm = nn.BatchNorm1d(num_channels, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_features(self.norm(x.features))


class SparseReLU(nn.Module):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return relu(x)


def relu(x: SparseTensor) -> SparseTensor:
    return x.replace_features(torch.relu(x.features))


def cat(*tensors: SparseTensor) -> SparseTensor:
    """Concatenate features (M, C_1 + C_2 + ...) of tensors on the same voxels (same manager and stride)."""
    first = tensors[0]
    for other in tensors[1:]:
        if other.manager is not first.manager or other.stride != first.stride:
            raise ValueError(
                f"cat needs tensors on the same voxels: strides {first.stride} and {other.stride}, "
                f"same manager: {other.manager is first.manager}"
            )
    return first.replace_features(torch.cat([t.features for t in tensors], dim=1))
