"""Top-k selection of similarity blocks as numba kernels; ``knn`` calls them for CPU tensors, torch elsewhere.

``torch.topk`` makes several passes over a block; here each block is read once. By row (``RunningTop``): the
queries are the block's rows, the keys its columns. Each group of ``GROUP`` keys of a row is reduced to its maximum
and compared with the row's current k-th value in the same pass; only the groups that beat it are scanned,
inserting into a sorted list of k. About 0.5 ns per entry against ``torch.topk``'s 1.6-2.1 (k = 5, 11.5k keys, one
thread, an AMD EPYC with AVX2). The maxima were once a pass of their own, stored per row: on an Intel Xeon with
AVX-512 that took 2.7x as long per entry from 1024 keys per block on (0.67 against 0.24 ns per entry at two
threads, the same block read again), and about as long at 512.

Both directions (``RunningTopBoth``): the same read also serves the block's columns as queries of the other
direction, the rows being their keys. Each group is compared with the columns' own k-th values too (the largest of
its entries less them), and a group that beats any is scanned for those columns. The columns' lists belong to one
part of the rows each (one per thread, no shared writes) and are merged at the end.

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

GROUP = 16  # keys per group maximum: one AVX-512 register of float32 (``_group_max`` is written for 16)
# fast-math flags for the kernels' comparisons that keep infinities (the empty list's threshold, a skipped row's)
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


@njit(inline="always")
def _scan_row(row, start, stop, first_column, best, where, filled, threshold):
    """Insert the keys start .. stop - 1 of row (block columns; keys first_column + c) that beat the row's k-th value
    ``threshold`` into its list best, where (k,) with ``filled`` places taken; returns the places taken and the k-th
    value after it."""
    k = best.shape[0]
    for c in range(start, stop):
        if filled < k or row[c] > threshold:
            filled = _insert(best, where, filled, row[c], c + first_column)
            threshold = best[k - 1]
    return filled, threshold


@njit(inline="always")
def _group_max(row, start):
    """max(row[start : start + 16]) as a tree of pairwise maxima, four steps deep: LLVM compiled the loop it replaces
    into a chain of 15 scalar maxima, each waiting on the one before (AMD EPYC, AVX2: the selection by row 1.08x
    faster, a search 1.03x, the one pass both ways 1.08x)."""
    a0, a1 = max(row[start], row[start + 8]), max(row[start + 1], row[start + 9])
    a2, a3 = max(row[start + 2], row[start + 10]), max(row[start + 3], row[start + 11])
    a4, a5 = max(row[start + 4], row[start + 12]), max(row[start + 5], row[start + 13])
    a6, a7 = max(row[start + 6], row[start + 14]), max(row[start + 7], row[start + 15])
    return max(max(max(a0, a4), max(a2, a6)), max(max(a1, a5), max(a3, a7)))


@njit(inline="always")
def _group_lead(row, thresholds, start):
    """max(row[c] - thresholds[c]) over c in start .. start + 15, as ``_group_max``: positive when some entry
    beats its column's threshold."""
    a0 = max(row[start] - thresholds[start], row[start + 8] - thresholds[start + 8])
    a1 = max(row[start + 1] - thresholds[start + 1], row[start + 9] - thresholds[start + 9])
    a2 = max(row[start + 2] - thresholds[start + 2], row[start + 10] - thresholds[start + 10])
    a3 = max(row[start + 3] - thresholds[start + 3], row[start + 11] - thresholds[start + 11])
    a4 = max(row[start + 4] - thresholds[start + 4], row[start + 12] - thresholds[start + 12])
    a5 = max(row[start + 5] - thresholds[start + 5], row[start + 13] - thresholds[start + 13])
    a6 = max(row[start + 6] - thresholds[start + 6], row[start + 14] - thresholds[start + 14])
    a7 = max(row[start + 7] - thresholds[start + 7], row[start + 15] - thresholds[start + 15])
    return max(max(max(a0, a4), max(a2, a6)), max(max(a1, a5), max(a3, a7)))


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
            if g < groups and filled == k and _group_max(row, g * GROUP) <= threshold:
                continue
            stop = min((g + 1) * GROUP, width)
            filled, threshold = _scan_row(row, g * GROUP, stop, first_column, best, where, filled, threshold)


@partial(Kernel, fastmath=_FAST)
def _merge_top_both(block, first_row, first_column, values, indices, thresholds, column_values, column_indices):
    """Merge block (R, W) float32, the similarities of rows first_row .. first_row + R - 1 to keys first_column ..
    first_column + W - 1, both ways: into the rows' running top k values, indices (R, k) (empty places: -inf and -1;
    a row whose list holds +inf takes nothing), and into the columns' running top k among the rows of each part p
    of the block's rows: column_values, column_indices (P, C, k) over all C columns, and thresholds (P, C) what a
    row must beat to enter a list (its k-th value, -inf while the list is not full, +inf for a column that takes
    nothing)."""
    rows, width = block.shape
    parts, groups, k = thresholds.shape[0], width // GROUP, values.shape[1]
    for p in prange(parts):
        column_threshold = thresholds[p, first_column : first_column + width]
        best_column, where_column = column_values[p, first_column:], column_indices[p, first_column:]
        for r in range(p * rows // parts, (p + 1) * rows // parts):
            row, best, where = block[r], values[r], indices[r]
            filled = 0
            for j in range(k):
                filled += where[j] >= 0
            threshold = best[k - 1]
            ranked = threshold < np.inf  # a row that takes nothing skips its maxima
            for g in range(groups + 1):  # the last group is the W % GROUP keys left, always scanned
                start, stop = g * GROUP, min((g + 1) * GROUP, width)
                by_row, by_column = ranked, True
                if g < groups:
                    by_row = filled < k or (ranked and _group_max(row, start) > threshold)
                    by_column = _group_lead(row, column_threshold, start) > 0
                if by_row:
                    filled, threshold = _scan_row(row, start, stop, first_column, best, where, filled, threshold)
                if by_column:
                    for c in range(start, stop):
                        if row[c] > column_threshold[c]:  # the last place (-inf while not full) is dropped
                            _insert(best_column[c], where_column[c], k, row[c], first_row + r)
                            column_threshold[c] = best_column[c, k - 1]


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


Rows = np.ndarray | None  # (Q,) int64 query rows; None: all


class RunningTopBoth:
    """The top k both ways of the similarities of R rows to C keys that come block by block, rows ascending and,
    for each chunk of rows, keys ascending: of every row among the keys and of every key among the rows. Only the
    ``query_rows`` / ``query_columns`` (default all) are ranked. ``merge`` each block, then ``result``."""

    def __init__(self, rows: int, columns: int, k: int, parts: int, query_rows: Rows, query_columns: Rows) -> None:
        """parts: of the rows of each block, each with its own lists of the keys (one per thread)."""
        self._rows = RunningTop(rows, k)
        if query_rows is not None:  # a full list of +inf takes nothing
            skipped = np.ones(rows, dtype=np.bool_)
            skipped[query_rows] = False
            self._rows.values[skipped], self._rows.indices[skipped] = np.inf, 0
        self.thresholds = np.full((parts, columns), -np.inf if query_columns is None else np.inf, dtype=np.float32)
        if query_columns is not None:
            self.thresholds[:, query_columns] = -np.inf
        self.values = np.full((parts, columns, k), -np.inf, dtype=np.float32)
        self.indices = np.full((parts, columns, k), -1, dtype=np.int64)

    def merge(self, block: torch.Tensor, first_row: int, first_column: int) -> None:
        """block (R', W) float32 CPU: the similarities of rows first_row .. first_row + R' - 1 to keys
        first_column .. first_column + W - 1."""
        rows = slice(first_row, first_row + len(block))
        _merge_top_both(block.contiguous().numpy(), first_row, first_column, self._rows.values[rows],
                        self._rows.indices[rows], self.thresholds, self.values, self.indices)  # fmt: skip

    def result(self) -> tuple[tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
        """((values (R, k), indices (R, k)) of the rows, (values (C, k), indices (C, k)) of the keys); descending,
        ties by ascending index. Rows and keys that were not queried hold no meaning."""
        parts, columns, k = self.values.shape
        values = torch.from_numpy(self.values).permute(1, 0, 2).reshape(columns, parts * k)
        indices = torch.from_numpy(self.indices).permute(1, 0, 2).reshape(columns, parts * k)
        # the parts' lists merged: by index, then (stably) by value
        by_index = torch.sort(indices, dim=1, stable=True).indices
        values, indices = values.gather(1, by_index), indices.gather(1, by_index)
        best = torch.sort(values, dim=1, descending=True, stable=True).indices[:, :k]
        return self._rows.result(), (values.gather(1, best), indices.gather(1, best))
