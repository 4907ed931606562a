"""SC2-PCR's first-order compatibility on the CPU as one fused numba pass over the N x N pairs.

The torch path (``sc2pcr.compatibility`` on other devices) makes about twenty passes over each block of the N x N
work (distances coordinate by coordinate, the length difference, the three outputs); here each pair (i, j) is
read once and its four outputs written at once, with the same float32 arithmetic (no fused multiply-add, no fast
math), so both paths agree to float32 rounding of the distances (a few ulp; an entry within that of a threshold
may fall on the other side). Threads: at most torch's, so that a process pinned to one thread stays on one.
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from numba import njit, prange

_MAX_THREADS = int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]


@njit(inline="always")
def _length(points: np.ndarray, i: int, j: int) -> np.float32:
    """||points_i - points_j|| in float32, summed x, y, z in this order."""
    a = points[i, 0] - points[j, 0]
    b = points[i, 1] - points[j, 1]
    c = points[i, 2] - points[j, 2]
    return np.sqrt(a * a + b * b + c * c)


@njit(parallel=True, cache=True)
def _fill(src, tgt, d, near_radius, sc, hard, tight, near_count):
    """sc, hard, tight (N, N) and near_count (N,) of float32 src, tgt (N, 3), in place."""
    n = src.shape[0]
    d32, half, radius = np.float32(d), np.float32(d / 2), np.float32(near_radius)
    scale, one, zero = np.float32(-1.0 / (d * d)), np.float32(1.0), np.float32(0.0)
    for i in prange(n):
        count = 0
        for j in range(n):
            source_length = _length(src, i, j)
            difference = abs(source_length - _length(tgt, i, j))
            hard[i, j] = difference < d32
            tight[i, j] = difference < half
            value = one + scale * difference * difference
            sc[i, j] = value if value > zero else zero
            if source_length < radius and j != i:
                count += 1
        near_count[i] = count


@njit(parallel=True, cache=True)
def _near_pairs(src, near_radius, near_count, offsets, out):
    """out[offsets[i] : offsets[i] + near_count[i]] = (i, j) for the j != i within near_radius of row i."""
    n = src.shape[0]
    radius = np.float32(near_radius)
    for i in prange(n):
        if near_count[i] == 0:
            continue
        k = offsets[i]
        for j in range(n):
            if j != i and _length(src, i, j) < radius:
                out[k, 0] = i
                out[k, 1] = j
                k += 1


def compatibility_cpu(
    src32: torch.Tensor, tgt32: torch.Tensor, d: float, near_radius_m: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(sc (N, N) float32, hard (N, N) bool, hard_tight (N, N) bool, source_near (E, 2) int64) of centred
    float32 CPU coordinates src32, tgt32 (N, 3); source_near lists (i, j), i != j, in row-major order.
    """
    src, tgt = src32.contiguous().numpy(), tgt32.contiguous().numpy()
    n = len(src)
    sc = np.empty((n, n), dtype=np.float32)
    hard = np.empty((n, n), dtype=np.bool_)
    tight = np.empty((n, n), dtype=np.bool_)
    near_count = np.zeros(n, dtype=np.int64)
    numba.set_num_threads(max(1, min(torch.get_num_threads(), _MAX_THREADS)))
    _fill(src, tgt, float(d), float(near_radius_m), sc, hard, tight, near_count)
    offsets = np.concatenate([[0], np.cumsum(near_count)[:-1]]).astype(np.int64)
    near = np.empty((int(near_count.sum()), 2), dtype=np.int64)
    if len(near):
        _near_pairs(src, float(near_radius_m), near_count, offsets, near)
    return torch.from_numpy(sc), torch.from_numpy(hard), torch.from_numpy(tight), torch.from_numpy(near)
