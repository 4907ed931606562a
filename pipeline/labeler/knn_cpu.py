"""Top-k selection of similarity blocks as numba kernels; ``knn`` calls them for CPU tensors, torch elsewhere.

``torch.topk`` makes several passes over a (rows, keys) block; here each row is read once: the maxima of groups of
``GROUP`` keys (a vectorised pass), then only the groups whose maximum beats the row's current k-th value are
scanned, inserting into a sorted list of k: about 0.5 ns per entry against ``torch.topk``'s 1.6-2.1 (k = 5,
11.5k keys, one thread on this project's machine), about a third of the matmul that makes the block.

Order: descending similarity, ties by ascending index (the first key of equal similarities first). The
similarities are the blocks' own values (torch's matmul), so they equal ``torch.topk``'s exactly. A row's keys may
come in several blocks (``RunningTop``): the block that the matmul has just written is still in cache when the
selection reads it.
"""

from __future__ import annotations

from functools import partial

import numpy as np
import torch
from numba import prange

from pipeline.kernels import Kernel

GROUP = 16  # keys per group maximum: one AVX-512 register of float32
# fast-math flags that let LLVM vectorise the maxima but keep infinities (the empty list's threshold)
_FAST = {"nsz", "reassoc", "arcp", "contract"}


@partial(Kernel, fastmath=_FAST)
def _merge_top_rows(block, first_column, maxima, values, indices):
    """Merge block (R, W) float32, the keys first_column .. first_column + W - 1 of R rows, into their running
    top k values, indices (R, k) (empty places: -inf and -1); maxima (>= R, W // GROUP) is scratch."""
    rows, width = block.shape
    groups, k = width // GROUP, values.shape[1]
    for r in prange(rows):
        row, best, where, top = block[r], values[r], indices[r], maxima[r]
        for g in range(groups):  # vectorised: no branch inside
            m = row[g * GROUP]
            for c in range(1, GROUP):
                x = row[g * GROUP + c]
                m = x if x > m else m
            top[g] = m
        filled = 0
        for j in range(k):
            filled += where[j] >= 0
        threshold = best[k - 1]
        for g in range(groups + 1):
            if g < groups and top[g] <= threshold and filled == k:
                continue
            for c in range(g * GROUP, min((g + 1) * GROUP, width)):
                x = row[c]
                if filled < k or x > threshold:
                    p = min(filled, k - 1)
                    while p > 0 and best[p - 1] < x:  # strict: an equal earlier key stays first
                        best[p] = best[p - 1]
                        where[p] = where[p - 1]
                        p -= 1
                    best[p] = x
                    where[p] = c + first_column
                    filled = min(filled + 1, k)
                    threshold = best[k - 1]


class RunningTop:
    """The top k of R rows whose keys come block by block, in ascending key order (so ties still keep the first
    key): ``merge`` each block, then ``result``."""

    def __init__(self, rows: int, k: int, max_width: int) -> None:
        self.values = np.full((rows, k), -np.inf, dtype=np.float32)
        self.indices = np.full((rows, k), -1, dtype=np.int64)
        self._maxima = np.empty((rows, max(max_width // GROUP, 1)), dtype=np.float32)

    def merge(self, block: torch.Tensor, first_column: int) -> None:
        """block (R, W <= max_width) float32 CPU: the similarities of keys first_column .. first_column + W - 1."""
        _merge_top_rows(block.contiguous().numpy(), first_column, self._maxima, self.values, self.indices)

    def result(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(values (R, k) float32 descending, indices (R, k) int64)."""
        return torch.from_numpy(self.values), torch.from_numpy(self.indices)
