"""Top-k selection of similarity blocks as numba kernels; ``knn`` calls them for CPU tensors, torch elsewhere.

``torch.topk`` makes several passes over a (rows, keys) block; here each row is read once: the maxima of groups of
``GROUP`` keys (a vectorised pass), then only the groups whose maximum beats the row's current k-th value are
scanned, inserting into a sorted list of k: about 0.5 ns per entry against ``torch.topk``'s 1.6-2.1 (k = 5,
11.5k keys, one thread on this project's machine), about a third of the matmul that makes the block.

Order: descending similarity, ties by ascending index (the first key of equal similarities first). The
similarities are the blocks' own values (torch's matmul), so they equal ``torch.topk``'s exactly.
"""

from __future__ import annotations

from functools import partial

import numpy as np
import torch
from numba import prange

from pipeline.labeler.kernels import Kernel

GROUP = 16  # keys per group maximum: one AVX-512 register of float32
# fast-math flags that let LLVM vectorise the maxima but keep infinities (the empty list's threshold)
_FAST = {"nsz", "reassoc", "arcp", "contract"}


@partial(Kernel, fastmath=_FAST)
def _top_rows(block, k, values, indices):
    """values, indices (R, k): the top k of every row of block (R, B) float32, B >= k."""
    rows, width = block.shape
    groups = width // GROUP
    for r in prange(rows):
        row, best, where = block[r], values[r], indices[r]
        maxima = np.empty(groups, dtype=np.float32)
        for g in range(groups):  # vectorised: no branch inside
            m = row[g * GROUP]
            for c in range(1, GROUP):
                x = row[g * GROUP + c]
                m = x if x > m else m
            maxima[g] = m
        for j in range(k):
            best[j] = -np.inf
            where[j] = -1
        threshold = np.float32(-np.inf)
        filled = 0
        for g in range(groups + 1):
            if g < groups and maxima[g] <= threshold and filled == k:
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
                    where[p] = c
                    filled = min(filled + 1, k)
                    threshold = best[k - 1]


def top_rows_cpu(block: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(values (R, k) float32 descending, indices (R, k) int64) of a CPU float32 block (R, B), B >= k."""
    array = block.contiguous().numpy()
    values = np.empty((len(array), k), dtype=np.float32)
    indices = np.empty((len(array), k), dtype=np.int64)
    _top_rows(array, k, values, indices)
    return torch.from_numpy(values), torch.from_numpy(indices)
