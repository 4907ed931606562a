"""Feature-space nearest neighbours by chunked matmul + top-k (faster than tree search at d = 32 on the CPU).

On the CPU the top k of each float32 similarity block is selected by ``knn_cpu``'s kernel (one read of the block,
not ``torch.topk``'s several passes); elsewhere, and for other dtypes, by torch. ``feature_topk_both`` searches
both directions between two clouds.
"""

from __future__ import annotations

import torch

from pipeline.labeler.knn_cpu import RunningTop

# query rows per matmul, and keys per block on the CPU. Each 2048 x 512 float32 block (4 MB) is still in cache when
# the selection reads what the matmul wrote. On an AMD EPYC with AVX2 (two threads), MKL's product over d = 32 ran
# at 143-150 GFLOP/s on blocks of 1024-2048 rows against 113 on 256 x 4096, and a sampled E-step's search took
# 1.1-1.9x less than with 256 x 4096 blocks. On an Intel Xeon with AVX-512 the product ran as fast at 512 keys as at
# 1024 and the selection faster: a search of every voxel of a KITTI-size pair took 1.2x less (this kernel, runs
# interleaved); 768 keys and more were slower. Off the CPU a chunk's similarities to every key are one
# (2048, keys) matrix
DEFAULT_CHUNK = 2048
KEY_BLOCK = 512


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
    width = min(KEY_BLOCK, len(keys))
    buffer = queries.new_empty(min(chunk, len(queries)) * width) if on_cpu else None  # every block's similarities
    sims, idx = [], []
    for first in range(0, len(queries), chunk):
        rows = queries[first : first + chunk]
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
    rows (R,) int64 (default every row).

    One pass over features_a @ features_b.T merged by row for one direction and by column for the other was
    dropped: on an Intel Xeon with AVX-512 its column selection took about 1.5 ns per entry, so the one pass took
    1.3x as long as the two searches at two full directions (1.12 against 0.88 s over three KITTI-size pairs).
    """
    a_to_b = feature_topk(features_a if rows_a is None else features_a[rows_a], features_b, k, chunk)
    return a_to_b, feature_topk(features_b if rows_b is None else features_b[rows_b], features_a, k, chunk)


def _top_cpu(rows: torch.Tensor, keys: torch.Tensor, k: int, buffer: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The top k of rows @ keys.T (float32, CPU), ``KEY_BLOCK`` keys at a time, each block written into ``buffer``
    (at least len(rows) x KEY_BLOCK entries)."""
    width = min(KEY_BLOCK, len(keys))
    top = RunningTop(len(rows), k)
    for first in range(0, len(keys), width):
        part = keys[first : first + width]
        block = buffer[: len(rows) * len(part)].view(len(rows), len(part))  # contiguous for the last, narrower one
        top.merge(torch.mm(rows, part.T, out=block), first)
    return top.result()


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
