"""The kernel map's neighbour search as a numba loop; ``kernel_map.build_kernel_map`` calls it for CPU tensors.

The torch path makes, for each (dx, dy) column of the kernel, a binary search of every output's key, a gather of
the next k sorted input keys and several masks over them. Here each output walks one pointer per column through
the sorted input keys: outputs taken in ascending key order need start keys that only grow, so the pointer moves
forward a step or two instead of searching again (a binary search where it would have to move back, so any
order gives the same table). 4-5x faster for a submanifold k = 3 map of 28.7k voxels at two threads (3-4x at
k = 5); the maps are the same pair for pair.

Threads: torch's; one thread runs the loop's serial build (``pipeline.kernels``).
"""

from __future__ import annotations

import numpy as np
import torch
from numba import prange

from pipeline.kernels import Kernel, thread_scratch

PARTS = 16  # runs of outputs walked independently, each from its own binary searches (any thread count)


def kernel_map_pairs(
    sorted_keys_in: torch.Tensor,
    order_in: torch.Tensor,
    base_keys_out: torch.Tensor,
    order_out: torch.Tensor,
    column_keys: torch.Tensor,
    kernel_size: int,
    identity_offset: int | None,
) -> tuple[torch.Tensor, torch.Tensor, tuple[int, ...]]:
    """(in_index, out_index, offset_counts) of ``kernel_map.KernelMap``: pairs grouped by offset, outputs ascending
    within each, none at the identity offset (implied). ``order_out`` (N_out,): the outputs by ascending key (for
    speed only); ``column_keys`` (k^2,): the key increments of the (dx, dy, lo) offsets, in offset order."""
    num_in, num_out = len(sorted_keys_in), len(base_keys_out)
    # (K, N_out), num_in where there is none; a temporary, in this thread's reused memory
    table = thread_scratch().array("kernel_map_table", (len(column_keys) * kernel_size, num_out), np.int64)
    identity = -1 if identity_offset is None else identity_offset
    keys = (sorted_keys_in, order_in, base_keys_out, order_out, column_keys)
    _walk_columns(*(t.contiguous().numpy() for t in keys), kernel_size, identity, table)
    counts = np.empty(len(table), dtype=np.int64)
    _count_found(table, num_in, counts)
    starts = np.concatenate([[0], np.cumsum(counts)])
    in_index, out_index = np.empty(starts[-1], dtype=np.int64), np.empty(starts[-1], dtype=np.int64)
    _collect_found(table, num_in, starts, in_index, out_index)
    return torch.from_numpy(in_index), torch.from_numpy(out_index), tuple(counts.tolist())


@Kernel
def _walk_columns(sorted_keys, order_in, base_keys, order_out, column_keys, k, identity, table):
    """table[c k + dz, o] = the input row whose key is base_keys[o] + column_keys[c] + dz, else len(sorted_keys)."""
    num_in, num_out, num_columns = len(sorted_keys), len(base_keys), len(column_keys)
    for part in prange(PARTS):
        first, stop = num_out * part // PARTS, num_out * (part + 1) // PARTS
        pointers = np.zeros(num_columns, dtype=np.int64)  # per column: the first input key >= the last start
        for q in range(first, stop):
            o = order_out[q]
            for c in range(num_columns):
                start = base_keys[o] + column_keys[c]  # the key at (dx, dy, lo)
                p = pointers[c]
                if q == first or (p > 0 and sorted_keys[p - 1] >= start):  # a run's first, or past the start
                    low, high = 0, num_in
                    while low < high:
                        middle = (low + high) >> 1
                        if sorted_keys[middle] < start:
                            low = middle + 1
                        else:
                            high = middle
                    p = low
                while p < num_in and sorted_keys[p] < start:
                    p += 1
                pointers[c] = p
                for dz in range(k):
                    table[c * k + dz, o] = num_in
                # keys along z are consecutive: dz = 0..k-1 can only be the next k sorted keys
                for w in range(min(k, num_in - p)):
                    dz = sorted_keys[p + w] - start
                    if dz >= k:
                        break
                    table[c * k + dz, o] = order_in[p + w]
            if identity >= 0:
                table[identity, o] = num_in


@Kernel
def _count_found(table, num_in, counts):
    """counts[k] = the entries of table[k] below num_in (the offset's pairs)."""
    for offset in prange(table.shape[0]):
        found = 0
        for i in table[offset]:
            found += i < num_in
        counts[offset] = found


@Kernel
def _collect_found(table, num_in, starts, in_index, out_index):
    """The pairs of table (K, N_out), offset k's at starts[k].., outputs ascending."""
    for offset in prange(table.shape[0]):
        p = starts[offset]
        for o in range(table.shape[1]):
            if table[offset, o] < num_in:
                in_index[p] = table[offset, o]
                out_index[p] = o
                p += 1
