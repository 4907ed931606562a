"""Kernel maps: for every kernel offset, the (input row, output row) pairs it connects.

Definition (MinkowskiEngine's convention, coordinates in finest-voxel units, multiples of the tensor stride):
a convolution with kernel size k from tensor stride s to tensor stride S (S = s for a submanifold conv, S = s f
for a stride-f conv) connects output voxel o to input voxel i with offset d when ``i = o + s d``, for
d in {lo, ..., lo + k - 1}^3 and lo = -((k - 1) // 2) (k = 3: -1..1, k = 5: -2..2, k = 2: 0..1).
On a dense grid of stride-s cells whose origin is a multiple of S this is ``conv3d(stride=f, padding=-lo)``.
Offsets are enumerated x slowest, z fastest, so weight row ``(dx - lo) k^2 + (dy - lo) k + (dz - lo)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import torch

from pipeline.sparse.kernel_map_cpu import kernel_map_pairs
from pipeline.sparse.keys import KEY_MARGIN, offset_keys


def kernel_offsets(kernel_size: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """Grid offsets (k^3, 3) int64 of a cubic kernel, x slowest and z fastest."""
    if kernel_size < 1 or kernel_size >= 2 * KEY_MARGIN:
        raise ValueError(f"kernel_size must be in [1, {2 * KEY_MARGIN}), got {kernel_size}")
    low = -((kernel_size - 1) // 2)
    axis = torch.arange(low, low + kernel_size, device=device)
    dx, dy, dz = torch.meshgrid(axis, axis, axis, indexing="ij")
    return torch.stack([dx.reshape(-1), dy.reshape(-1), dz.reshape(-1)], dim=1)


@dataclass(frozen=True, eq=False)
class KernelMap:
    """Input/output row pairs of a sparse convolution, grouped by kernel offset.

    in_index, out_index: (P,) int64; the pairs of offset k are the slice given by ``offset_counts``; within an
    offset, output rows ascend. identity_offset: an offset whose pairs are exactly (r, r) for every row (the centre
    of a submanifold conv); its pairs are implied and not stored. num_in, num_out: rows of the two tensors.
    """

    in_index: torch.Tensor
    out_index: torch.Tensor
    offset_counts: tuple[int, ...]
    identity_offset: int | None
    num_in: int
    num_out: int
    _chunks: dict[int, list[tuple[int, int, list[tuple[int, int, int]]]]] = field(
        default_factory=dict, init=False, repr=False
    )

    @property
    def kernel_volume(self) -> int:
        return len(self.offset_counts)

    def offset_slices(self) -> list[tuple[int, int, int]]:
        """(offset, start, stop) of every offset with stored pairs."""
        slices, start = [], 0
        for offset, count in enumerate(self.offset_counts):
            if count:
                slices.append((offset, start, start + count))
            start += count
        return slices

    def pair_chunks(self, rows_per_chunk: int) -> list[tuple[int, int, list[tuple[int, int, int]]]]:
        """Stored pairs cut into runs of at most ``rows_per_chunk``: (start, stop, pieces), each piece
        (offset, start, stop) relative to the chunk start; an offset may span two chunks. Cached per size."""
        if rows_per_chunk in self._chunks:
            return self._chunks[rows_per_chunk]
        chunks: list[tuple[int, int, list[tuple[int, int, int]]]] = []
        pieces: list[tuple[int, int, int]] = []
        chunk_start = 0
        for offset, start, stop in self.offset_slices():
            while start < stop:
                end = min(stop, chunk_start + rows_per_chunk)
                pieces.append((offset, start - chunk_start, end - chunk_start))
                start = end
                if end == chunk_start + rows_per_chunk:
                    chunks.append((chunk_start, end, pieces))
                    pieces, chunk_start = [], end
        if pieces:
            chunks.append((chunk_start, len(self.in_index), pieces))
        self._chunks[rows_per_chunk] = chunks
        return chunks

    @cached_property
    def transposed(self) -> KernelMap:
        """The same pairs with input and output swapped (a transposed conv, or the input gradient); cached."""
        return KernelMap(
            self.out_index, self.in_index, self.offset_counts, self.identity_offset, self.num_out, self.num_in
        )

    @cached_property
    def neighbour_table(self) -> torch.Tensor:
        """(num_out, K) int64: the input row of each (output, offset), ``num_in`` where there is none; cached."""
        device, kernel_volume = self.in_index.device, self.kernel_volume
        table = torch.full((self.num_out * kernel_volume,), self.num_in, dtype=torch.int64, device=device)
        counts = torch.tensor(self.offset_counts, device=device)
        offset_of_pair = torch.repeat_interleave(torch.arange(kernel_volume, device=device), counts)
        table[self.out_index * kernel_volume + offset_of_pair] = self.in_index
        if self.identity_offset is not None:
            table[self.identity_offset :: kernel_volume] = torch.arange(self.num_out, device=device)
        return table.view(self.num_out, kernel_volume)


def build_kernel_map(
    sorted_keys_in: torch.Tensor,
    order_in: torch.Tensor,
    base_keys_out: torch.Tensor,
    kernel_size: int,
    skip_identity: bool,
    order_out: torch.Tensor | None = None,
) -> KernelMap:
    """Kernel map of a k^3 kernel by sort + search.

    sorted_keys_in (N_in,): ascending keys of the input voxels in input-stride grid units; order_in (N_in,): their
    input rows. base_keys_out (N_out,): keys of the output voxels in the same units; order_out (N_out,): the
    output rows by ascending key, where the caller has them (the CPU search is faster in that order; the map is the
    same). skip_identity: the zero offset pairs every row with itself (a submanifold conv), so it is implied
    rather than searched. Keys along z are consecutive integers, so for each (dx, dy) column of the kernel one
    search finds the first input at or after (dx, dy, lo), and the inputs at dz = lo..lo+k-1 can only be the next
    k sorted keys. On the CPU a numba loop does the search (``kernel_map_cpu``), elsewhere torch.
    """
    device = base_keys_out.device
    offsets = kernel_offsets(kernel_size, device)  # (K, 3), z fastest
    num_in, num_out = len(sorted_keys_in), len(base_keys_out)
    low = -((kernel_size - 1) // 2)
    identity_offset = -low * (kernel_size**2 + kernel_size + 1) if skip_identity else None
    column_keys = offset_keys(offsets[::kernel_size])  # (k^2,) keys of (dx, dy, lo)
    if device.type != "cpu":
        return _build_by_columns(sorted_keys_in, order_in, base_keys_out, kernel_size, column_keys, identity_offset)
    rows_out = order_out if order_out is not None else torch.arange(num_out)
    pairs = kernel_map_pairs(
        sorted_keys_in, order_in, base_keys_out, rows_out, column_keys, kernel_size, identity_offset
    )
    return KernelMap(*pairs, identity_offset, num_in, num_out)


def _build_by_columns(
    sorted_keys_in: torch.Tensor,
    order_in: torch.Tensor,
    base_keys_out: torch.Tensor,
    kernel_size: int,
    column_keys: torch.Tensor,
    identity_offset: int | None,
) -> KernelMap:
    """``build_kernel_map`` in torch: one searchsorted of every output per (dx, dy) column."""
    device = base_keys_out.device
    num_in, num_out = len(sorted_keys_in), len(base_keys_out)
    in_parts, out_parts, counts = [], [], []
    window = torch.arange(kernel_size, device=device)
    for column, column_key in enumerate(column_keys.tolist()):
        # column_table[dz * N_out + o]: input row at (dx, dy, lo + dz) of output o, num_in where there is none
        column_table = torch.full((kernel_size * num_out,), num_in, dtype=torch.int64, device=device)
        if num_in > 0:
            starts = base_keys_out + column_key  # (N_out,) keys at (dx, dy, lo)
            positions = torch.searchsorted(sorted_keys_in, starts)[:, None] + window  # (N_out, k) candidates
            in_range = positions < num_in
            positions.clamp_(max=num_in - 1)
            dz = sorted_keys_in[positions] - starts[:, None]  # (N_out, k): z offset - lo of each candidate, >= 0
            out_rows, candidates = (in_range & (dz < kernel_size)).nonzero(as_tuple=True)
            column_table[dz[out_rows, candidates] * num_out + out_rows] = order_in[positions[out_rows, candidates]]
        if identity_offset is not None and identity_offset // kernel_size == column:
            identity_dz = identity_offset % kernel_size
            column_table[identity_dz * num_out : (identity_dz + 1) * num_out] = num_in
        found = (column_table < num_in).nonzero().squeeze(1)  # ascending: grouped by dz, outputs ascending
        dz_of_pair = found // num_out
        in_parts.append(column_table[found])
        out_parts.append(found - dz_of_pair * num_out)
        counts.append(torch.bincount(dz_of_pair, minlength=kernel_size))
    offset_counts = tuple(torch.cat(counts).tolist())
    return KernelMap(torch.cat(in_parts), torch.cat(out_parts), offset_counts, identity_offset, num_in, num_out)


def restrict_kernel_map(kernel_map: KernelMap, out_rows: torch.Tensor, in_rows: torch.Tensor) -> KernelMap:
    """The pairs of ``kernel_map`` whose output is one of ``out_rows``, re-indexed to the given row subsets.

    out_rows (R,) int64 distinct output rows, in_rows (S,) int64 distinct input rows that must hold every input
    neighbour of out_rows (``neighbour_rows`` gives them). Output row j of the result is out_rows[j], input row i is
    in_rows[i]: convolving features_in[in_rows] over the result equals rows out_rows of the full convolution. The
    identity offset is stored explicitly (its pairs are no longer (r, r)).
    """
    table = kernel_map.neighbour_table[out_rows]  # (R, K) full input rows, num_in where missing
    position = torch.full((kernel_map.num_in + 1,), -1, dtype=torch.int64, device=table.device)
    position[in_rows] = torch.arange(len(in_rows), device=table.device)
    by_offset = table.T  # (K, R): grouped by offset, outputs ascending within each
    found = by_offset < kernel_map.num_in
    in_index = position[by_offset[found]]
    if bool((in_index < 0).any()):
        raise ValueError("in_rows must hold every input neighbour of out_rows")
    out_index = torch.arange(len(out_rows), device=table.device).expand_as(by_offset)[found]
    offset_counts = tuple(found.sum(dim=1).tolist())
    return KernelMap(in_index, out_index, offset_counts, None, len(in_rows), len(out_rows))


def neighbour_rows(kernel_map: KernelMap, out_rows: torch.Tensor) -> torch.Tensor:
    """(S,) int64 ascending: every input row that some output row of ``out_rows`` reads."""
    table = kernel_map.neighbour_table[out_rows]
    return torch.unique(table[table < kernel_map.num_in])


RowMaps = tuple[torch.Tensor, KernelMap, KernelMap]  # (input rows, first conv's map, second conv's map)


def two_conv_maps(kernel_map: KernelMap, rows: torch.Tensor) -> RowMaps:
    """What two stacked submanifold convs over ``kernel_map`` need for their outputs at ``rows`` only.

    Returns (rows_in, first, second): the first conv maps features at ``rows_in`` (S,) to the rows the second
    reads, and the second maps those to ``rows`` (R,) (``restrict_kernel_map``).
    """
    rows_mid = neighbour_rows(kernel_map, rows)
    rows_in = neighbour_rows(kernel_map, rows_mid)
    return rows_in, restrict_kernel_map(kernel_map, rows_mid, rows_in), restrict_kernel_map(kernel_map, rows, rows_mid)
