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
        device = self.in_index.device
        table = torch.full((self.kernel_volume, self.num_out), self.num_in, dtype=torch.int64, device=device)
        counts = torch.tensor(self.offset_counts, device=device)
        offset_of_pair = torch.repeat_interleave(torch.arange(self.kernel_volume, device=device), counts)
        table[offset_of_pair, self.out_index] = self.in_index
        if self.identity_offset is not None:
            table[self.identity_offset] = torch.arange(self.num_out, device=device)
        return table.t().contiguous()


def build_kernel_map(
    sorted_keys_in: torch.Tensor,
    order_in: torch.Tensor,
    base_keys_out: torch.Tensor,
    kernel_size: int,
    skip_identity: bool,
) -> KernelMap:
    """Kernel map of a k^3 kernel by sort + searchsorted.

    sorted_keys_in (N_in,): ascending keys of the input voxels in input-stride grid units; order_in (N_in,): their
    input rows. base_keys_out (N_out,): keys of the output voxels in the same units. skip_identity: the zero offset
    pairs every row with itself (a submanifold conv), so it is implied rather than searched.
    Keys along z are consecutive integers, so for each (dx, dy) column of the kernel one binary search finds the
    first input at or after (dx, dy, lo), and the inputs at dz = lo..lo+k-1 can only be the next k sorted keys.
    """
    offsets = kernel_offsets(kernel_size, base_keys_out.device)  # (K, 3), z fastest
    num_in, num_out, kernel_volume = len(sorted_keys_in), len(base_keys_out), len(offsets)
    low = -((kernel_size - 1) // 2)
    identity_offset = -low * (kernel_size**2 + kernel_size + 1) if skip_identity else None
    # table[k * N_out + o]: input row at offset k of output o, num_in where there is none
    table = torch.full((kernel_volume * num_out,), num_in, dtype=torch.int64, device=base_keys_out.device)
    if num_in > 0:
        window = torch.arange(kernel_size, device=base_keys_out.device)
        for column, column_key in enumerate(offset_keys(offsets[::kernel_size]).tolist()):
            starts = base_keys_out + column_key  # (N_out,) keys at (dx, dy, lo)
            positions = (torch.searchsorted(sorted_keys_in, starts)[:, None] + window).view(-1)  # (N_out * k,)
            in_range = positions < num_in
            positions.clamp_(max=num_in - 1)
            dz = sorted_keys_in[positions] - starts.repeat_interleave(kernel_size)  # z offset - lo, >= 0
            hits = (in_range & (dz < kernel_size)).nonzero().squeeze(1)
            out_rows = hits // kernel_size
            table[(column * kernel_size + dz[hits]) * num_out + out_rows] = order_in[positions[hits]]
    if identity_offset is not None:
        table[identity_offset * num_out : (identity_offset + 1) * num_out] = num_in
    # flat positions in row-major order: grouped by offset, outputs ascending
    found = (table < num_in).nonzero().squeeze(1)
    offset_row = found // num_out
    in_index, out_index = table[found], found - offset_row * num_out
    counts = tuple(torch.bincount(offset_row, minlength=kernel_volume).tolist())
    return KernelMap(in_index, out_index, counts, identity_offset, num_in, num_out)
