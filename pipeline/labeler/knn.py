"""Feature-space nearest neighbours by chunked matmul + top-k (faster than tree search at d = 32 on the CPU).

On the CPU the top k of each float32 similarity block is selected by ``knn_cpu``'s kernels (one read of the
block, not ``torch.topk``'s several passes); elsewhere, and for other dtypes, by torch.
"""

from __future__ import annotations

import torch

from pipeline.labeler.knn_cpu import RunningTop

# query rows per matmul: 256 x 20k float32 similarities (20 MB) stay in cache for topk; 4096-row blocks (320 MB)
# made matmul + top-5 about 1.7x slower on this project's CPU machine (one thread, 20k x 20k, d = 32)
DEFAULT_CHUNK = 256
# keys per block on the CPU: a 256 x 4096 float32 block (4 MB) is still in cache when the selection reads what the
# matmul wrote; 1.4x faster at two threads (1.1-1.6x at one, noisy) than whole rows of 28.7k keys, same results
KEY_BLOCK = 4096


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


def _top_cpu(rows: torch.Tensor, keys: torch.Tensor, k: int, buffer: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The top k of rows @ keys.T (float32, CPU), ``KEY_BLOCK`` keys at a time, each block written into ``buffer``
    (at least len(rows) x KEY_BLOCK entries)."""
    width = min(KEY_BLOCK, len(keys))
    top = RunningTop(len(rows), k, width)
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
