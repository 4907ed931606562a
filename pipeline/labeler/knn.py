"""Feature-space nearest neighbours by chunked matmul + top-k (faster than tree search at d = 32 on the CPU).

On the CPU the top k of each float32 similarity block is selected by ``knn_cpu``'s kernels (one read of the
block, not ``torch.topk``'s several passes); elsewhere, and for other dtypes, by torch. ``feature_topk_both``
searches both directions between two clouds; on the CPU, when its queries cover most of both clouds, from one
matmul whose blocks are merged by row for one direction and by column for the other.
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.labeler.knn_cpu import RunningTop, RunningTopColumns

# query rows per matmul, and keys per block on the CPU: each 2048 x 1024 float32 block (8 MB) is still in cache when
# the selection reads what the matmul wrote. MKL's product over d = 32 ran at 143-150 GFLOP/s on blocks of 1024-2048
# rows against 113 on 256 x 4096 (two threads on this project's CPU machine), and a sampled E-step's search (4096
# queries per direction) took 1.1-1.9x less than with 256 x 4096 blocks, the shared pass 1.1-1.2x (real and
# synthetic KITTI-size pairs, teacher features, same results). Off the CPU a chunk's similarities to every key are
# one (2048, keys) matrix
DEFAULT_CHUNK = 2048
KEY_BLOCK = 1024
# both directions from one pass when their queries add up to this many passes: the column kernel reads every column
# of a block at about 1.3x the row kernel's cost per entry, so at 1.3-1.45 passes (SATR's final pass on 11-18k-voxel
# synthetic pairs) the one pass took as long as the two searches, and at 1.54-1.72 (the real scan's 28.7k voxels)
# 1.1-1.2x less; two full directions (2 passes) are the most it can save
SHARED_PASS_MIN = 1.4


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
    rows (R,) int64 (default every row): the same values and indices.

    On the CPU, when the two directions' queries add up to ``SHARED_PASS_MIN`` passes over features_a @
    features_b.T or more (len(rows_a) len(b) + len(rows_b) len(a) against len(a) len(b)), one pass gives both: each
    of its blocks is merged by row for the queries of a and by column for those of b. Its similarities are the
    separate searches' where the matmul's dot products are symmetric (MKL's are here; a test checks). Otherwise, and
    for features that are not all finite, the two searches run one after the other.
    """
    m, n = len(features_a), len(features_b)
    queries_a = torch.arange(m, device=features_a.device) if rows_a is None else rows_a
    queries_b = torch.arange(n, device=features_b.device) if rows_b is None else rows_b
    on_cpu = features_a.device.type == "cpu" and features_a.dtype == features_b.dtype == torch.float32
    shared = on_cpu and k <= min(m, n) and len(queries_a) * n + len(queries_b) * m >= SHARED_PASS_MIN * m * n
    if not shared or not (bool(torch.isfinite(features_a).all()) and bool(torch.isfinite(features_b).all())):
        a_to_b = feature_topk(features_a if rows_a is None else features_a[rows_a], features_b, k, chunk)
        return a_to_b, feature_topk(features_b if rows_b is None else features_b[rows_b], features_a, k, chunk)
    active_a = np.zeros(m, dtype=np.bool_)
    active_a[queries_a.numpy()] = True
    b_to_a = RunningTopColumns(n, k, queries_b.numpy())
    buffer = features_a.new_empty(min(chunk, m) * min(KEY_BLOCK, n))  # every block's similarities
    sims, idx = [], []
    for first in range(0, m, chunk):
        rows = slice(first, first + chunk)
        values, indices = _top_cpu(features_a[rows], features_b, k, buffer, active_a[rows], b_to_a, first)
        sims.append(values)
        idx.append(indices)
    return (torch.cat(sims)[queries_a], torch.cat(idx)[queries_a]), b_to_a.result()


def _top_cpu(
    rows: torch.Tensor,
    keys: torch.Tensor,
    k: int,
    buffer: torch.Tensor,
    active: np.ndarray | None = None,
    columns: RunningTopColumns | None = None,
    first_row: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The top k of rows @ keys.T (float32, CPU), ``KEY_BLOCK`` keys at a time, each block written into ``buffer``
    (at least len(rows) x KEY_BLOCK entries); only the rows with ``active`` True (default all) are ranked. With
    ``columns``, each block is merged by column too, the rows being its keys first_row .. first_row + len(rows) - 1
    (``feature_topk_both``)."""
    width = min(KEY_BLOCK, len(keys))
    top = RunningTop(len(rows), k, width)
    for first in range(0, len(keys), width):
        part = keys[first : first + width]
        block = buffer[: len(rows) * len(part)].view(len(rows), len(part))  # contiguous for the last, narrower one
        top.merge(torch.mm(rows, part.T, out=block), first, active)
        if columns is not None:
            columns.merge(block, first_row, first)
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
