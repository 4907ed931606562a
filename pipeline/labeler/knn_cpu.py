"""Top-k selection of similarity blocks as numba kernels; ``knn`` calls them for CPU tensors, torch elsewhere.

``torch.topk`` makes several passes over a block; here each block is read once, by one of two kernels:

- by row (``RunningTop``): the queries are the block's rows, the keys its columns. The maxima of groups of
  ``GROUP`` keys of a row (a vectorised pass), then only the groups whose maximum beats the row's current k-th value
  are scanned, inserting into a sorted list of k: about 0.5 ns per entry against ``torch.topk``'s 1.6-2.1 (k = 5,
  11.5k keys, one thread on this project's machine).
- by column (``RunningTopColumns``): the queries are the block's columns, the keys its rows, so that the block a
  search of a's rows among b's keys writes serves the other direction too (``knn.feature_topk_both``). For a tile of
  ``TILE_ROWS`` keys, each query's maximum over them less its k-th value (vectorised across the queries), then only
  the tiles that beat it are scanned: about 1.3x the row kernel's time per entry at two threads. The loop over
  queries has a fixed length (``COLUMN_PART``): with bounds known only at run time LLVM left it 3x slower.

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
TILE_ROWS = 8  # keys per tile of the column kernel: a query scans a tile about 5 / (keys seen / 8) of the time
COLUMN_PART = 128  # queries per thread's share of a block in the column kernel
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
def _merge_top_rows(block, first_column, active, maxima, values, indices):
    """Merge block (R, W) float32, the keys first_column .. first_column + W - 1 of R rows, into their running
    top k values, indices (R, k) (empty places: -inf and -1), for the rows with active (R,) True; maxima
    (>= R, W // GROUP) is scratch."""
    rows, width = block.shape
    groups, k = width // GROUP, values.shape[1]
    for r in prange(rows):
        if not active[r]:
            continue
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
                    filled = _insert(best, where, filled, x, c + first_column)
                    threshold = best[k - 1]


@partial(Kernel, fastmath=_FAST)
def _merge_top_columns(block, first_row, thresholds, leads, values, indices):
    """Merge block (R, W) float32, whose rows are the keys first_row .. first_row + R - 1 of W queries (its
    columns), into the queries' running top k values, indices (W, k) (empty places: -inf and -1).

    thresholds (W,): what a key must beat to enter a query's list, kept up to date: its k-th value, -inf while
    the list is not full, +inf for a query that takes nothing. leads (W,) is scratch.
    """
    rows, width = block.shape
    k = values.shape[1]
    for part in prange((width + COLUMN_PART - 1) // COLUMN_PART):
        start, stop = part * COLUMN_PART, min((part + 1) * COLUMN_PART, width)
        for first in range(0, rows, TILE_ROWS):
            last = min(first + TILE_ROWS, rows)
            if stop - start == COLUMN_PART and last - first == TILE_ROWS:
                for q in range(COLUMN_PART):  # vectorised across the queries: the tile's maximum less the threshold
                    c = start + q
                    m = block[first, c]
                    for r in range(1, TILE_ROWS):
                        x = block[first + r, c]
                        m = x if x > m else m
                    leads[c] = m - thresholds[c]
            else:
                leads[start:stop] = np.nan  # a narrower part or a shorter tile (the last ones): scanned
            lead = leads[start]
            for c in range(start + 1, stop):  # vectorised: does any query of the part scan the tile?
                lead = leads[c] if leads[c] > lead else lead
            if lead <= 0:
                continue
            for c in range(start, stop):
                if leads[c] <= 0:  # NaN (infinities) is scanned
                    continue
                best, where = values[c], indices[c]
                filled = 0
                for j in range(k):
                    filled += where[j] >= 0
                for r in range(first, last):  # ascending keys: an equal earlier key stays first
                    x = block[r, c]
                    if filled < k or x > thresholds[c]:
                        filled = _insert(best, where, filled, x, first_row + r)
                        if filled == k:
                            thresholds[c] = best[k - 1]


class RunningTop:
    """The top k of R rows whose keys come block by block, in ascending key order (so ties still keep the first
    key): ``merge`` each block, then ``result``."""

    def __init__(self, rows: int, k: int, max_width: int) -> None:
        self.values = np.full((rows, k), -np.inf, dtype=np.float32)
        self.indices = np.full((rows, k), -1, dtype=np.int64)
        self._maxima = np.empty((rows, max(max_width // GROUP, 1)), dtype=np.float32)
        self._active = np.ones(rows, dtype=np.bool_)

    def merge(self, block: torch.Tensor, first_column: int, active: np.ndarray | None = None) -> None:
        """block (R, W <= max_width) float32 CPU: the similarities of keys first_column .. first_column + W - 1;
        only the rows with ``active`` (R,) True (default all) take them."""
        rows = self._active if active is None else active
        _merge_top_rows(block.contiguous().numpy(), first_column, rows, self._maxima, self.values, self.indices)

    def result(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(values (R, k) float32 descending, indices (R, k) int64)."""
        return torch.from_numpy(self.values), torch.from_numpy(self.indices)


class RunningTopColumns:
    """The top k of the queries ``columns`` of a (keys, queries) similarity matrix whose keys come block of rows
    by block of rows, in ascending key order (so ties keep the first key): ``merge`` each block, then ``result``."""

    def __init__(self, num_columns: int, k: int, columns: np.ndarray | None = None) -> None:
        self.values = np.full((num_columns, k), -np.inf, dtype=np.float32)
        self.indices = np.full((num_columns, k), -1, dtype=np.int64)
        self._thresholds = np.full(num_columns, -np.inf if columns is None else np.inf, dtype=np.float32)
        if columns is not None:
            self._thresholds[columns] = -np.inf
        self._leads = np.empty(num_columns, dtype=np.float32)
        self._columns = columns

    def merge(self, block: torch.Tensor, first_row: int, first_column: int = 0) -> None:
        """block (R, W) float32 CPU: the similarities of keys first_row .. first_row + R - 1 (its rows) to the queries
        first_column .. first_column + W - 1 (its columns)."""
        part = slice(first_column, first_column + block.shape[1])
        _merge_top_columns(block.contiguous().numpy(), first_row, self._thresholds[part], self._leads[part],
                           self.values[part], self.indices[part])  # fmt: skip

    def result(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(values (C, k) float32 descending, indices (C, k) int64) of the queries ``columns`` (all by default), in
        their order."""
        if self._columns is None:
            return torch.from_numpy(self.values), torch.from_numpy(self.indices)
        return torch.from_numpy(self.values[self._columns]), torch.from_numpy(self.indices[self._columns])
