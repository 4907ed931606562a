"""SC2-PCR's heavy CPU stages as numba kernels; ``sc2pcr`` calls them for CPU tensors, torch elsewhere.

- ``compatibility_cpu``: the first-order compatibility as one fused pass over the N x N pairs. The torch path
  makes about twenty passes over each block (distances coordinate by coordinate, the length difference, the
  outputs); here each pair (i, j) is computed once, branch-free over contiguous x / y / z rows (so that it
  vectorises), with the same float32 arithmetic (no fused multiply-add, no fast math). Both paths agree to float32
  rounding of the distances (a few ulp; an entry within that of a threshold may fall on the other side).
- ``second_order_sparse_cpu``: SC2 = popcount(tight_r AND tight_j) on bit-packed rows, only where hard[r, j];
  exact integer counts like the dense int8 product; cheaper than that below about a quarter of hard entries where
  the CPU has VNNI, and at any density where it has not (``sc2pcr.fast_int8_products``).
- ``PositiveEntries``: SC's positive entries by row (CSR), for the power iteration of its leading eigenvector where
  most entries are zero.
- ``consensus_counts_cpu``: inliers per hypothesis from the residuals themselves (float64), one pass.

Threads: torch's; one thread runs the loops' serial builds (``pipeline.kernels``).
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit, prange

from pipeline.kernels import Kernel, ScratchMemory


@Kernel
def _fill(sx, sy, sz, tx, ty, tz, d, near_radius, sc, hard, tight, near_count, positive_count):
    """sc, hard, tight (N, N), near_count and positive_count (N,) (sc's positive entries per row) of float32
    source / target coordinates (N,) each, in place."""
    n = sx.shape[0]
    d32, half, radius = np.float32(d), np.float32(d / 2), np.float32(near_radius)
    scale, one, zero = np.float32(-1.0 / (d * d)), np.float32(1.0), np.float32(0.0)
    for i in prange(n):
        count, positive = 0, 0
        px, py, pz, qx, qy, qz = sx[i], sy[i], sz[i], tx[i], ty[i], tz[i]
        for j in range(n):  # branch-free over contiguous coordinates, so that it vectorises
            a, b, c = px - sx[j], py - sy[j], pz - sz[j]
            source_length = np.sqrt(a * a + b * b + c * c)
            a, b, c = qx - tx[j], qy - ty[j], qz - tz[j]
            difference = abs(source_length - np.sqrt(a * a + b * b + c * c))
            hard[i, j] = difference < d32
            tight[i, j] = difference < half
            value = max(one + scale * difference * difference, zero)
            sc[i, j] = value
            positive += value > zero
            count += source_length < radius
        near_count[i] = count - (radius > zero)  # row i itself is within any positive radius
        positive_count[i] = positive


NEAR_ROWS = 64  # rows of _near_pairs per thread's share, which reuse one scratch row


@Kernel
def _near_pairs(sx, sy, sz, near_radius, near_count, offsets, out):
    """out[offsets[i] : offsets[i] + near_count[i]] = (i, j) for the j != i within near_radius of row i.

    Per row, a branch-free (vectorised) pass marks the rows within the radius, then only the marked 8-byte words
    are read: 7x faster than one branching pass where most rows have a near one (CAESAR's correspondences repeat
    their source voxels, both directions being in them).
    """
    n = sx.shape[0]
    radius = np.float32(near_radius)
    words = (n + 7) // 8
    for part in prange((n + NEAR_ROWS - 1) // NEAR_ROWS):
        within = np.zeros(words * 8, dtype=np.bool_)  # (the padding past n stays False)
        packed = within.view(np.uint64)
        for i in range(part * NEAR_ROWS, min((part + 1) * NEAR_ROWS, n)):
            if near_count[i] == 0:
                continue
            px, py, pz = sx[i], sy[i], sz[i]
            for j in range(n):
                a, b, c = px - sx[j], py - sy[j], pz - sz[j]
                within[j] = np.sqrt(a * a + b * b + c * c) < radius
            within[i] = False
            k = offsets[i]
            for w in range(words):
                if packed[w] == 0:
                    continue
                for j in range(w * 8, w * 8 + 8):
                    if within[j]:
                        out[k, 0] = i
                        out[k, 1] = j
                        k += 1


@njit(inline="always")
def _popcount(word: np.uint64) -> np.uint64:
    """Set bits of a 64-bit word (the SWAR form, which LLVM turns into the popcnt instruction)."""
    word = word - ((word >> np.uint64(1)) & np.uint64(0x5555555555555555))
    word = (word & np.uint64(0x3333333333333333)) + ((word >> np.uint64(2)) & np.uint64(0x3333333333333333))
    word = (word + (word >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return (word * np.uint64(0x0101010101010101)) >> np.uint64(56)


@Kernel
def _second_order_sparse(hard, packed, rows, out):
    """out[s, j] = popcount(packed[rows[s]] & packed[j]) where hard[rows[s], j], else 0; out (S, N) float32."""
    n, words = hard.shape[1], packed.shape[1]
    for s in prange(rows.shape[0]):
        r = rows[s]
        for j in range(n):
            count = np.uint64(0)
            if hard[r, j]:
                for w in range(words):
                    count += _popcount(packed[r, w] & packed[j, w])
            out[s, j] = np.float32(count)


@Kernel
def _positive_entries(matrix, bits, offsets, columns, values):
    """columns, values[offsets[i] : offsets[i + 1]] = the positive entries of row i of matrix (N, N) float32 >= 0,
    in column order; bits is matrix viewed as uint32 (zero exactly where the entry is +0.0)."""
    n = matrix.shape[1]
    zero = np.float32(0.0)
    for i in prange(matrix.shape[0]):
        k, end = offsets[i], offsets[i + 1]
        for first in range(0, n, 8):
            if k == end:
                break
            stop = min(first + 8, n)
            if stop - first == 8:  # skip eight zeros at once (most of a sparse row)
                word = bits[i, first] | bits[i, first + 1] | bits[i, first + 2] | bits[i, first + 3]
                word |= bits[i, first + 4] | bits[i, first + 5] | bits[i, first + 6] | bits[i, first + 7]
                if word == 0:
                    continue
            for j in range(first, stop):  # every column fills the next slot, which only a positive entry keeps
                if k < end:
                    columns[k] = j
                    values[k] = matrix[i, j]
                k += matrix[i, j] > zero


@Kernel
def _sparse_product(offsets, columns, values, x, y):
    """y = M x for M given by its CSR rows, each row summed in float64 in column order; x, y (N,) float32."""
    for i in prange(offsets.shape[0] - 1):
        total = 0.0
        for k in range(offsets[i], offsets[i + 1]):
            total += np.float64(values[k]) * np.float64(x[columns[k]])
        y[i] = np.float32(total)


HYPOTHESIS_PART = 64  # hypotheses per vectorised pass of _consensus_counts (a constant trip count for LLVM)


@Kernel
def _consensus_counts(pose, px, py, pz, qx, qy, qz, threshold_sq, weights, counts, weighted):
    """counts[h] = #{i : ||R_h p_i + t_h - q_i||^2 < threshold_sq}, weighted[h] = the sum of their weights[i] in
    ascending i, for pose (12, H) float64 (the rows of [R_h | t_h] by column h, H a multiple of HYPOTHESIS_PART)
    and coordinates (N,) float64.

    Vectorised across a part of hypotheses, each of them still summing its weights one correspondence after the
    other: the same arithmetic as a loop per hypothesis, 3-4x faster (1600 hypotheses x 29k correspondences).
    """
    n = px.shape[0]
    for part in prange(pose.shape[1] // HYPOTHESIS_PART):
        h = slice(part * HYPOTHESIS_PART, (part + 1) * HYPOTHESIS_PART)
        r00, r01, r02, t0 = pose[0, h], pose[1, h], pose[2, h], pose[3, h]
        r10, r11, r12, t1 = pose[4, h], pose[5, h], pose[6, h], pose[7, h]
        r20, r21, r22, t2 = pose[8, h], pose[9, h], pose[10, h], pose[11, h]
        count = np.zeros(HYPOTHESIS_PART, dtype=np.int64)
        total = np.zeros(HYPOTHESIS_PART, dtype=np.float64)
        for i in range(n):
            a, b, c, w = px[i], py[i], pz[i], weights[i]
            for j in range(HYPOTHESIS_PART):  # vectorised: the hypotheses are independent
                x = r00[j] * a + r01[j] * b + r02[j] * c + t0[j] - qx[i]
                y = r10[j] * a + r11[j] * b + r12[j] * c + t1[j] - qy[i]
                z = r20[j] * a + r21[j] * b + r22[j] * c + t2[j] - qz[i]
                inlier = x * x + y * y + z * z < threshold_sq
                count[j] += inlier
                total[j] += w * inlier
        counts[h] = count
        weighted[h] = total


def _axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The x, y, z columns of points (N, 3) as contiguous rows (so that the kernels' loads vectorise)."""
    x, y, z = (np.ascontiguousarray(axis) for axis in points.T)
    return x, y, z


def second_order_sparse_cpu(
    hard: torch.Tensor, hard_tight: torch.Tensor, rows: torch.Tensor, buffers: ScratchMemory | None = None
) -> torch.Tensor:
    """SC2[rows] = (hard_tight[rows] @ hard_tight) * hard[rows], (S, N) float32, of CPU bool (N, N) matrices: a
    fresh array, or a view of ``buffers`` (valid until their next use)."""
    tight = hard_tight.numpy()
    bits = np.packbits(tight, axis=1, bitorder="little")  # (N, ceil(N / 8)) uint8, zero-padded
    words = np.zeros((len(tight), -(-bits.shape[1] // 8) * 8), dtype=np.uint8)
    words[:, : bits.shape[1]] = bits
    memory = buffers if buffers is not None else ScratchMemory()  # a fresh one hands out fresh arrays
    out = memory.array("sc2", (len(rows), hard.shape[1]), np.float32)
    _second_order_sparse(hard.numpy(), words.view(np.uint64), rows.numpy(), out)
    return torch.from_numpy(out)


class PositiveEntries:
    """The positive entries of a non-negative (N, N) float32 CPU matrix, row by row (CSR), for products with a
    vector that read only them: SC2-PCR's first-order SC, where most entries are zero.

    ``counts`` (N,) are the positive entries of every row (the fused pass counts them). The entries are fresh
    arrays, or views of ``buffers`` (valid until their next use). A product sums each row in float64 in column
    order, so it is exact to the float32 rounding of its result and the same at any thread count.
    """

    def __init__(self, matrix: torch.Tensor, counts: torch.Tensor, buffers: ScratchMemory | None = None) -> None:
        dense = matrix.numpy()
        self.offsets = np.zeros(len(dense) + 1, dtype=np.int64)
        np.cumsum(counts.numpy(), out=self.offsets[1:])
        total = int(self.offsets[-1])
        memory = buffers if buffers is not None else ScratchMemory()  # a fresh one hands out fresh arrays
        self.columns = memory.array("sc_columns", (total,), np.int32)
        self.values = memory.array("sc_values", (total,), np.float32)
        _positive_entries(dense, dense.view(np.uint32), self.offsets, self.columns, self.values)

    def __matmul__(self, x: torch.Tensor) -> torch.Tensor:
        """M x, (N,) float32."""
        y = np.empty(len(self.offsets) - 1, dtype=np.float32)
        _sparse_product(self.offsets, self.columns, self.values, x.contiguous().numpy(), y)
        return torch.from_numpy(y)


def consensus_counts_cpu(
    T_target_source: torch.Tensor, src: torch.Tensor, tgt: torch.Tensor, threshold_m: float, weights: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(H,) int64 inlier counts of T (H, 4, 4) on CPU correspondences src[i] <-> tgt[i] (N, 3), and (H,) float64
    sums of the inliers' ``weights`` (N,); residuals in float64."""
    num = len(T_target_source)
    padded = -(-num // HYPOTHESIS_PART) * HYPOTHESIS_PART  # the last part filled with zero poses, dropped
    pose = np.zeros((12, padded), dtype=np.float64)
    pose[:, :num] = T_target_source.double()[:, :3, :].reshape(num, 12).numpy().T
    counts = np.empty(padded, dtype=np.int64)
    weighted = np.empty(padded, dtype=np.float64)
    (px, py, pz), (qx, qy, qz) = _axes(src.double().numpy()), _axes(tgt.double().numpy())
    w = weights.double().contiguous().numpy()
    _consensus_counts(pose, px, py, pz, qx, qy, qz, float(threshold_m) ** 2, w, counts, weighted)
    return torch.from_numpy(counts[:num]), torch.from_numpy(weighted[:num])


def compatibility_cpu(
    src32: torch.Tensor, tgt32: torch.Tensor, d: float, near_radius_m: float, buffers: ScratchMemory | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(sc (N, N) float32, hard (N, N) bool, hard_tight (N, N) bool, source_near (E, 2) int64, sc_positive (N,)
    int64) of centred float32 CPU coordinates src32, tgt32 (N, 3); source_near lists (i, j), i != j, in row-major
    order; sc_positive counts each row's positive SC entries. The (N, N) outputs are fresh arrays, or views of
    ``buffers`` (valid until their next use).
    """
    sx, sy, sz = _axes(src32.numpy())
    tx, ty, tz = _axes(tgt32.numpy())
    n = len(src32)
    memory = buffers if buffers is not None else ScratchMemory()  # a fresh one hands out fresh arrays
    names = (("sc", np.float32), ("hard", np.bool_), ("hard_tight", np.bool_))
    sc, hard, tight = (memory.array(name, (n, n), dtype) for name, dtype in names)
    near_count = np.zeros(n, dtype=np.int64)
    positive_count = np.zeros(n, dtype=np.int64)
    _fill(sx, sy, sz, tx, ty, tz, float(d), float(near_radius_m), sc, hard, tight, near_count, positive_count)
    offsets = np.concatenate([[0], np.cumsum(near_count)[:-1]]).astype(np.int64)
    near = np.empty((int(near_count.sum()), 2), dtype=np.int64)
    if len(near):
        _near_pairs(sx, sy, sz, float(near_radius_m), near_count, offsets, near)
    return (
        torch.from_numpy(sc),
        torch.from_numpy(hard),
        torch.from_numpy(tight),
        torch.from_numpy(near),
        torch.from_numpy(positive_count),
    )
