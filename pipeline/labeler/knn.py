"""Feature-space nearest neighbours by chunked matmul + top-k (faster than tree search at d = 32 on the CPU).

On the CPU the top k of each float32 similarity block is selected by ``knn_cpu``'s kernels (one read of the block,
not ``torch.topk``'s several passes); elsewhere, and for other dtypes, by torch. ``feature_topk_both`` searches
both directions between two clouds, from one pass where they query most of both.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch

from pipeline.kernels import kernel_threads
from pipeline.labeler.knn_cpu import RunningTop, RunningTopBoth

# query rows per matmul, and keys per block on the CPU. Each 2048 x 512 float32 block (4 MB) is still in cache when
# the selection reads what the matmul wrote. On an AMD EPYC with AVX2 (two threads), MKL's product over d = 32 ran
# at 143-150 GFLOP/s on blocks of 1024-2048 rows against 113 on 256 x 4096, and a sampled E-step's search took
# 1.1-1.9x less than with 256 x 4096 blocks. On an Intel Xeon with AVX-512 the product ran as fast at 512 keys as at
# 1024 and the selection faster: a search of every voxel of a KITTI-size pair took 1.2x less (this kernel, runs
# interleaved); 768 keys and more were slower. Back on the AMD EPYC, 512 keys against 1024: 0.50 against 0.53 s
# for the top 5 of 28.7k queries among 28.9k keys. Off the CPU a chunk's similarities to every key are one
# (2048, keys) matrix
DEFAULT_CHUNK = 2048
KEY_BLOCK = 512
# both directions from one pass when their queries add up to this many passes. The one pass reads each block once
# for both (about 1.35x less than two searches at 2 passes) but costs about the same whatever share of the rows and
# keys it ranks: on 13k- and 28.7k-voxel clouds (AMD EPYC, AVX2, two threads) it was level with two searches at
# 1.4 passes, 1.1-1.25x faster at 1.72 and 1.15-1.35x slower at 1.2
SHARED_PASS_MIN = 1.5
# no block is narrower or shorter than this unless its cloud is: a last span of fewer keys or query rows joins the
# one before. MKL takes other kernels for products with a side of 1-11 (AMD EPYC, AVX2: 1-3 and 5-11 rows, 1-11
# keys), whose float32 sums differ in the last bit from those of larger blocks, so a pair's similarity would depend
# on where the block boundaries fall, and the one pass (blocks of a's rows x b's keys) would not give the two
# searches' values. From this side on every block gave the same values in either orientation at one and two threads
MIN_SIDE = 32


def feature_topk(
    queries: torch.Tensor, keys: torch.Tensor, k: int, chunk: int = DEFAULT_CHUNK
) -> tuple[torch.Tensor, torch.Tensor]:
    """The k most similar keys of every query by dot product (cosine for L2-normalised features).

    queries (A, d), keys (B, d) -> (similarities (A, k) descending, indices (A, k) int64 into keys); on the CPU in
    float32, ties by ascending index.
    """
    if k > len(keys):
        raise ValueError(f"top-{k} needs at least {k} keys, got {len(keys)}")
    if not len(queries):
        return queries.new_zeros((0, k)), torch.zeros((0, k), dtype=torch.int64, device=queries.device)
    on_cpu = queries.device.type == "cpu" and queries.dtype == keys.dtype == torch.float32
    # every block's similarities
    buffer = queries.new_empty(_widest(len(queries), chunk) * _widest(len(keys), KEY_BLOCK)) if on_cpu else None
    sims, idx = [], []
    for first, stop in spans(len(queries), chunk):
        rows = queries[first:stop]
        values, indices = _top(rows @ keys.T, k) if buffer is None else _top_cpu(rows, keys, k, buffer)  # (chunk, k)
        sims.append(values)
        idx.append(indices)
    return torch.cat(sims), torch.cat(idx)


def feature_topk_both(
    features_a: torch.Tensor,
    features_b: torch.Tensor,
    k: int,
    rows_a: torch.Tensor | None = None,
    rows_b: torch.Tensor | None = None,
    chunk: int = DEFAULT_CHUNK,
) -> tuple[tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
    """``feature_topk(features_a[rows_a], features_b, k)`` and ``feature_topk(features_b[rows_b], features_a, k)``,
    rows (R,) int64 (default every row): the same values and indices.

    On the CPU, when the two directions' queries add up to ``SHARED_PASS_MIN`` passes over features_a @
    features_b.T or more (len(rows_a) len(b) + len(rows_b) len(a) against len(a) len(b)), one pass gives both: each
    block is selected by row for the queries of a and by column for those of b (``knn_cpu.RunningTopBoth``). Its
    similarities are the separate searches' where the matmul's dot products are the same in either orientation
    (MKL's are, on blocks of ``MIN_SIDE`` and more each way; tests check). Otherwise, for clouds smaller than that and
    for features that are not all finite, the two searches run one after the other.
    """
    m, n = len(features_a), len(features_b)
    queries = (m if rows_a is None else len(rows_a)) * n + (n if rows_b is None else len(rows_b)) * m
    on_cpu = features_a.device.type == "cpu" and features_a.dtype == features_b.dtype == torch.float32
    if not (on_cpu and max(k, MIN_SIDE) <= min(m, n) and queries >= SHARED_PASS_MIN * m * n) or not (
        bool(torch.isfinite(features_a).all()) and bool(torch.isfinite(features_b).all())
    ):
        a_to_b = feature_topk(features_a if rows_a is None else features_a[rows_a], features_b, k, chunk)
        return a_to_b, feature_topk(features_b if rows_b is None else features_b[rows_b], features_a, k, chunk)
    queries_a, queries_b = (None if rows is None else rows.numpy() for rows in (rows_a, rows_b))
    both = RunningTopBoth(m, n, k, kernel_threads(), queries_a, queries_b)
    buffer = features_a.new_empty(_widest(m, chunk) * _widest(n, KEY_BLOCK))  # every block's similarities
    for first_row, stop_row in spans(m, chunk):
        for block, first in _key_blocks(features_a[first_row:stop_row], features_b, buffer):
            both.merge(block, first_row, first)
    a_to_b, b_to_a = both.result()
    if rows_a is not None:
        a_to_b = (a_to_b[0][rows_a], a_to_b[1][rows_a])
    if rows_b is not None:
        b_to_a = (b_to_a[0][rows_b], b_to_a[1][rows_b])
    return a_to_b, b_to_a


def spans(total: int, size: int) -> list[tuple[int, int]]:
    """(start, stop) of consecutive spans of ``size`` over 0 .. total, the last one longer by a remainder shorter
    than ``MIN_SIDE``."""
    if total == 0:
        return []
    starts = list(range(0, total, size))
    if len(starts) > 1 and total - starts[-1] < MIN_SIDE:
        starts.pop()
    return list(zip(starts, [*starts[1:], total], strict=True))


def _widest(total: int, size: int) -> int:
    """The longest of ``spans(total, size)``."""
    return max(stop - start for start, stop in spans(total, size))


def _top_cpu(rows: torch.Tensor, keys: torch.Tensor, k: int, buffer: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The top k of rows @ keys.T (float32, CPU), ``KEY_BLOCK`` keys at a time (``spans``), each block written into
    ``buffer`` (at least len(rows) x the widest span entries)."""
    top = RunningTop(len(rows), k)
    for block, first in _key_blocks(rows, keys, buffer):
        top.merge(block, first)
    return top.result()


def _key_blocks(rows: torch.Tensor, keys: torch.Tensor, buffer: torch.Tensor) -> Iterator[tuple[torch.Tensor, int]]:
    """(rows @ keys[first:stop].T, first) for each of ``spans(len(keys), KEY_BLOCK)``, every block written into
    ``buffer`` (at least len(rows) x the widest span entries)."""
    for first, stop in spans(len(keys), KEY_BLOCK):
        part = keys[first:stop]
        block = buffer[: len(rows) * len(part)].view(len(rows), len(part))  # contiguous for the last, narrower one
        yield torch.mm(rows, part.T, out=block), first


def _top(block: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(values, indices) of the top k of every row of block, descending (devices other than the CPU, dtypes other
    than float32)."""
    # the nearest neighbour alone by max: 1.6x faster than topk (20k x 28k here), the first of equal maxima
    top = torch.max(block, dim=1, keepdim=True) if k == 1 else torch.topk(block, k, dim=1)
    return top.values, top.indices


def mutual_mask(nn_src_to_tgt: torch.Tensor, nn_tgt_to_src: torch.Tensor) -> torch.Tensor:
    """(A,) bool: source row i is mutual when the target's nearest source of its nearest target is i."""
    rows = torch.arange(len(nn_src_to_tgt), device=nn_src_to_tgt.device)
    return nn_tgt_to_src[nn_src_to_tgt] == rows
