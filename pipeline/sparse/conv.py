"""Sparse convolution over a kernel map: gather -> GEMM -> index_add, with a hand-written backward.

The forward of a conv with weight W (K, C_in, C_out) over pairs (i, o, k) is ``out[o] += in[i] @ W[k]``; the input
gradient is ``grad_in[i] += grad[o] @ W[k]^T`` and ``grad W[k] = sum of outer(in[i], grad[o])`` over the pairs of k.
The pairs are processed in chunks of at most CHUNK_ELEMENTS gathered values, reusing two scratch buffers per call:
memory stays bounded and the gathered rows are still in cache for their GEMM and scatter.
Inputs with few columns (C_in * K <= DENSE_GATHER_MAX_COLUMNS, e.g. FCGF's first layer, C_in = 1, K = 125) take a
dense path instead: gather a (N_out, K * C_in) neighbour matrix, zeros where a neighbour is missing, and do one GEMM.
The scatter adds a chunk's products into their rows offset by offset: within one offset every output row (and every
input row) occurs at most once, so on the CPU a numba loop adds each offset's rows in parallel and the offsets one
after another (``_add_rows``): each row sums its terms in the order index_add_ does, 5x faster than index_add_
(43k x 24 values into 220k rows, 2 threads). Elsewhere index_add_ does it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from numba import prange
from torch.autograd.function import once_differentiable

from pipeline.kernels import Kernel
from pipeline.sparse.kernel_map import KernelMap

DENSE_GATHER_MAX_COLUMNS = 256
CHUNK_ELEMENTS = 1 << 20


def sparse_conv(features_in: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """Convolve features_in (N_in, C_in) with weight (K, C_in, C_out) over ``kernel_map``; returns (N_out, C_out)."""
    if features_in.ndim != 2 or features_in.shape[0] != kernel_map.num_in:
        raise ValueError(
            f"features_in must have shape ({kernel_map.num_in}, C_in) for this kernel map, "
            f"got {tuple(features_in.shape)}"
        )
    expected = (kernel_map.kernel_volume, features_in.shape[1])
    if weight.ndim != 3 or tuple(weight.shape[:2]) != expected:
        raise ValueError(f"weight must have shape ({expected[0]}, {expected[1]}, C_out), got {tuple(weight.shape)}")
    output: torch.Tensor = _KernelMapConvolution.apply(features_in, weight, kernel_map)
    return output


class _KernelMapConvolution(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, features_in: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
        ctx.kernel_map = kernel_map
        ctx.save_for_backward(features_in, weight)
        return _convolve(features_in, weight, kernel_map)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None, None]:
        features_in, weight = ctx.saved_tensors
        need_input_grad, need_weight_grad = ctx.needs_input_grad[:2]
        grad_in, grad_weight = _backward(
            features_in, weight, grad_out.contiguous(), ctx.kernel_map, need_input_grad, need_weight_grad
        )
        return grad_in, grad_weight, None


def _uses_dense_gather(num_channels_in: int, kernel_map: KernelMap) -> bool:
    return num_channels_in * kernel_map.kernel_volume <= DENSE_GATHER_MAX_COLUMNS


def _chunks(kernel_map: KernelMap, *widths: int) -> list[tuple[int, int, list[tuple[int, int, int]]]]:
    return kernel_map.pair_chunks(max(1, CHUNK_ELEMENTS // max(widths)))


def _gather_neighbours(features_in: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """(N_out, K * C_in): each output row's input neighbours side by side, zeros where missing."""
    padded = torch.cat([features_in, features_in.new_zeros(1, features_in.shape[1])])
    table = kernel_map.neighbour_table  # (N_out, K)
    return padded.index_select(0, table.reshape(-1)).reshape(kernel_map.num_out, -1)


def _identity_term(features_in: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """(N_out, C_out): the contribution of the implied identity offset, zeros without one."""
    if kernel_map.identity_offset is None:
        return features_in.new_zeros(kernel_map.num_out, weight.shape[2])
    return features_in @ weight[kernel_map.identity_offset]


def _scratch(like: torch.Tensor, num_rows: int, width: int) -> torch.Tensor:
    """A (num_rows, width) buffer that every chunk of a call reuses."""
    return like.new_empty(num_rows, width)


def _multiply_pieces(
    rows: torch.Tensor, weights: Sequence[torch.Tensor], pieces: list[tuple[int, int, int]], out: torch.Tensor
) -> None:
    """out[a:b] = rows[a:b] @ weights[k] for every piece (k, a, b) of a chunk."""
    for offset, piece_start, piece_stop in pieces:
        torch.mm(rows[piece_start:piece_stop], weights[offset], out=out[piece_start:piece_stop])


def _convolve(features_in: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """out (N_out, C_out) with out[o] = sum over pairs (i, o, k) of features_in[i] @ weight[k]."""
    num_channels_in, num_channels_out = weight.shape[1:]
    if _uses_dense_gather(num_channels_in, kernel_map):
        return _gather_neighbours(features_in, kernel_map) @ weight.reshape(-1, num_channels_out)
    out = _identity_term(features_in, weight, kernel_map)
    chunks = _chunks(kernel_map, num_channels_in, num_channels_out)
    if not chunks:
        return out
    rows_buffer = _scratch(features_in, _longest(chunks), num_channels_in)
    products_buffer = _scratch(features_in, _longest(chunks), num_channels_out)
    weights = weight.unbind(0)
    for start, stop, pieces in chunks:
        rows = torch.index_select(features_in, 0, kernel_map.in_index[start:stop], out=rows_buffer[: stop - start])
        products = products_buffer[: stop - start]  # (R, C_out)
        _multiply_pieces(rows, weights, pieces, products)
        _add_rows(out, kernel_map.out_index[start:stop], products, pieces)
    return out


def _longest(chunks: list[tuple[int, int, list[tuple[int, int, int]]]]) -> int:
    return max(stop - start for start, stop, _ in chunks)


def _backward(
    features_in: torch.Tensor,
    weight: torch.Tensor,
    grad_out: torch.Tensor,
    kernel_map: KernelMap,
    need_input_grad: bool,
    need_weight_grad: bool,
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Gradients (N_in, C_in) and (K, C_in, C_out), each None when not needed; one gather of grad_out per chunk."""
    num_channels_in, num_channels_out = weight.shape[1:]
    weight_t = weight.transpose(1, 2)  # (K, C_out, C_in)
    grad_in = _identity_term(grad_out, weight_t, kernel_map.transposed) if need_input_grad else None
    grad_weight: torch.Tensor | None = None
    grad_weights: Sequence[torch.Tensor] = ()  # per-offset views of grad_weight, filled chunk by chunk
    if need_weight_grad and _uses_dense_gather(num_channels_in, kernel_map):
        neighbours = _gather_neighbours(features_in, kernel_map)  # (N_out, K * C_in)
        grad_weight = (neighbours.t() @ grad_out).reshape(kernel_map.kernel_volume, num_channels_in, -1)
    elif need_weight_grad:
        grad_weight = grad_out.new_zeros(weight.shape)
        grad_weights = grad_weight.unbind(0)
        if kernel_map.identity_offset is not None:
            torch.mm(features_in.t(), grad_out, out=grad_weights[kernel_map.identity_offset])
    chunks = _chunks(kernel_map, num_channels_in, num_channels_out)
    if not chunks or (grad_in is None and not grad_weights):
        return grad_in, grad_weight
    # scratch: gathered grad_out rows, their products with W^T, gathered input rows
    longest = _longest(chunks)
    grad_rows_buffer = _scratch(grad_out, longest, num_channels_out)
    products_buffer = _scratch(grad_out, longest if grad_in is not None else 0, num_channels_in)
    rows_buffer = _scratch(grad_out, longest if grad_weights else 0, num_channels_in)
    weights_t = weight_t.unbind(0)
    for start, stop, pieces in chunks:
        length = stop - start
        grad_rows = torch.index_select(grad_out, 0, kernel_map.out_index[start:stop], out=grad_rows_buffer[:length])
        if grad_in is not None:
            _multiply_pieces(grad_rows, weights_t, pieces, products_buffer[:length])
            _add_rows(grad_in, kernel_map.in_index[start:stop], products_buffer[:length], pieces)
        if grad_weights:
            rows = torch.index_select(features_in, 0, kernel_map.in_index[start:stop], out=rows_buffer[:length])
            for offset, piece_start, piece_stop in pieces:
                grad_weights[offset].addmm_(rows[piece_start:piece_stop].t(), grad_rows[piece_start:piece_stop])
    return grad_in, grad_weight


def _add_rows(out: torch.Tensor, index: torch.Tensor, rows: torch.Tensor, pieces: list[tuple[int, int, int]]) -> None:
    """out[index[r]] += rows[r] for the rows (R, C) of one chunk, whose ``pieces`` (offset, start, stop) each hold
    one offset's pairs: numba on the CPU, index_add_ elsewhere."""
    numba_types = out.dtype == rows.dtype and out.dtype in (torch.float32, torch.float64)  # numpy has no bfloat16
    if out.device.type != "cpu" or not numba_types or not (out.is_contiguous() and rows.is_contiguous()):
        out.index_add_(0, index, rows)
        return
    bounds = np.array([pieces[0][1], *(stop for _, _, stop in pieces)], dtype=np.int64)
    _add_rows_by_piece(out.numpy(), index.contiguous().numpy(), rows.numpy(), bounds)


@Kernel
def _add_rows_by_piece(out, index, rows, bounds):
    """out[index[r]] += rows[r] for r in bounds[0]..bounds[-1]: piece after piece (rows bounds[p]..bounds[p+1]-1),
    the rows of a piece in parallel, since a piece's index holds no row twice."""
    for piece in range(len(bounds) - 1):
        for r in prange(bounds[piece], bounds[piece + 1]):
            target, source = out[index[r]], rows[r]
            for c in range(source.shape[0]):
                target[c] += source[c]
