"""Top-k selection of similarity blocks as numba kernels; ``knn`` calls them for CPU tensors, torch elsewhere.

``torch.topk`` makes several passes over a block; here each block is read once. The queries are the block's rows,
the keys its columns (``RunningTop``). Each group of ``GROUP`` keys of a row is reduced to its maximum (vectorised)
and compared with the row's current k-th value in the same pass; only the groups that beat it are scanned,
inserting into a sorted list of k. About 0.5 ns per entry against ``torch.topk``'s 1.6-2.1 (k = 5, 11.5k keys, one
thread, an AMD EPYC with AVX2). The maxima were once a pass of their own, stored per row: on an Intel Xeon with
AVX-512 that took 2.7x as long per entry from 1024 keys per block on (0.67 against 0.24 ns per entry at two
threads, the same block read again), and about as long at 512.

Order: descending similarity, ties by ascending index (the first key of equal similarities first). The
similarities are the blocks' own values (torch's matmul), so they equal ``torch.topk``'s exactly. A query's keys
may come in several blocks: the block that the matmul has just written is still in cache when the selection reads
it.
"""

from __future__ import annotations

from functools import partial

import numpy as np
import torch
from numba import njit, prange

from pipeline.kernels import Kernel

GROUP = 16  # keys per group maximum: one AVX-512 register of float32
# fast-math flags that let LLVM vectorise the maxima but keep infinities (the empty list's threshold)
_FAST = {"nsz", "reassoc", "arcp", "contract"}


@njit(inline="always")
def _insert(best, where, filled, x, index):
    """Put key ``index`` of similarity x into the descending list best, where (k,), whose first ``filled`` places are
    taken, the last one dropped when all are; returns the places taken after it."""
    k = best.shape[0]
    p = min(filled, k - 1)
    while p > 0 and best[p - 1] < x:  # strict: an equal earlier key stays first
        best[p] = best[p - 1]
        where[p] = where[p - 1]
        p -= 1
    best[p] = x
    where[p] = index
    return min(filled + 1, k)


@partial(Kernel, fastmath=_FAST)
def _merge_top_rows(block, first_column, values, indices):
    """Merge block (R, W) float32, the keys first_column .. first_column + W - 1 of R rows, into their running
    top k values, indices (R, k) (empty places: -inf and -1)."""
    rows, width = block.shape
    groups, k = width // GROUP, values.shape[1]
    for r in prange(rows):
        row, best, where = block[r], values[r], indices[r]
        filled = 0
        for j in range(k):
            filled += where[j] >= 0
        threshold = best[k - 1]
        for g in range(groups + 1):  # the last group is the W % GROUP keys left, always scanned
            if g < groups and filled == k:
                m = row[g * GROUP]
                for c in range(1, GROUP):  # vectorised: no branch inside
                    x = row[g * GROUP + c]
                    m = x if x > m else m
                if m <= threshold:
                    continue
            for c in range(g * GROUP, min((g + 1) * GROUP, width)):
                x = row[c]
                if filled < k or x > threshold:
                    filled = _insert(best, where, filled, x, c + first_column)
                    threshold = best[k - 1]


class RunningTop:
    """The top k of R rows whose keys come block by block, in ascending key order (so ties still keep the first
    key): ``merge`` each block, then ``result``."""

    def __init__(self, rows: int, k: int) -> None:
        self.values = np.full((rows, k), -np.inf, dtype=np.float32)
        self.indices = np.full((rows, k), -1, dtype=np.int64)

    def merge(self, block: torch.Tensor, first_column: int) -> None:
        """block (R, W) float32 CPU: the similarities of keys first_column .. first_column + W - 1."""
        _merge_top_rows(block.contiguous().numpy(), first_column, self.values, self.indices)

    def result(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(values (R, k) float32 descending, indices (R, k) int64)."""
        return torch.from_numpy(self.values), torch.from_numpy(self.indices)
