"""A PyTorch IterableDataset over one label-store epoch: (file, row group) units -> training pairs.

Order: the units are permuted by (seed, epoch), split by rank and then by DataLoader worker; the rows of a
unit are shuffled in memory (the shuffle buffer is one row group, a few dozen rows) by (seed, epoch, unit).
Both orders are deterministic, so progress is exact: ``{unit: rows consumed}``; a resumed epoch skips
consumed units and the consumed rows of a partly consumed unit, repeating and skipping nothing.
Scans are re-read from the archive and checked against the stored content hashes.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from torch.utils.data import IterableDataset, get_worker_info

from pipeline.archives.base import Archive
from schemas.scan import Scan

Unit = tuple[str, int]  # (file path or URI, row-group index)
READ_COLUMNS = (
    "pair_id",
    "sequence",
    "source",
    "target",
    "source_hash",
    "target_hash",
    "status",
    "T_target_source",
    "source_index",
    "target_index",
    "weights",
    "spd_source_index",
    "spd_target_index",
    "spd_weights",
)


class ContentHashMismatch(RuntimeError):
    """A scan's bytes differ from those the labels were computed on: the labels do not belong to it."""


@dataclass(frozen=True)
class LabeledScanPair:
    """One label-store row joined with its two raw scans."""

    unit: Unit
    row: int  # position of this pair in the unit's shuffled order
    pair_id: str
    source: Scan | None  # the raw scans (None for a row without labels, which is only counted)
    target: Scan | None
    T_target_source: np.ndarray  # (4, 4) float64, the labeler's estimate (NaN when it estimated none)
    source_index: np.ndarray  # (M,) int64 raw source points of the labels
    target_index: np.ndarray  # (M,) int64
    weights: np.ndarray  # (M,) float32
    spd_source_index: np.ndarray  # (S,) int64
    spd_target_index: np.ndarray  # (S,) int64
    spd_weights: np.ndarray  # (S,) float32
    below_confidence: bool = False  # skipped: its label confidence is below the trainer's min_confidence


def unit_order(units: Sequence[Unit], seed: int, epoch: int) -> list[Unit]:
    """The epoch's unit order (a permutation seeded by seed and epoch)."""
    ordered = sorted(units)
    permutation = np.random.default_rng([seed, epoch]).permutation(len(ordered))
    return [ordered[i] for i in permutation]


def _unit_seed(unit: Unit) -> int:
    return zlib.crc32(f"{unit[0]}#{unit[1]}".encode())


class LabelStoreDataset(IterableDataset[LabeledScanPair]):
    """Pairs of a store epoch with their scans; only ``status == 'ok'`` rows with labels are yielded."""

    def __init__(
        self,
        units: Sequence[Unit],
        read_unit: Callable[..., Any],
        archive: Archive,
        epoch: int,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        consumed: Mapping[Unit, int] | None = None,
        min_confidence: float = 0.0,
    ) -> None:
        """``read_unit(unit)`` returns a pyarrow Table with READ_COLUMNS; ``consumed`` resumes an epoch.

        Rows whose ``confidence`` is below ``min_confidence`` are skipped (rows of version-1 stores, which have
        no confidence, count as 0).
        """
        if not 0 <= rank < world_size:
            raise ValueError(f"rank must be in [0, {world_size}), got {rank}")
        self.units, self.read_unit, self.archive = list(units), read_unit, archive
        self.epoch, self.seed, self.rank, self.world_size = epoch, seed, rank, world_size
        self.consumed = dict(consumed or {})
        self.min_confidence = min_confidence

    def my_units(self) -> list[Unit]:
        """This rank's and this DataLoader worker's units, in order."""
        mine = unit_order(self.units, self.seed, self.epoch)[self.rank :: self.world_size]
        info = get_worker_info()
        if info is not None:
            mine = mine[info.id :: info.num_workers]
        return mine

    def rows_of(self, unit: Unit) -> list[dict[str, Any]]:
        """The unit's rows in this epoch's shuffled order (all statuses; positions count every row)."""
        table = self.read_unit(unit)
        rows = table.select([c for c in (*READ_COLUMNS, "confidence") if c in table.column_names]).to_pylist()
        order = np.random.default_rng([self.seed, self.epoch, _unit_seed(unit)]).permutation(len(rows))
        return [rows[i] for i in order]

    def __iter__(self) -> Iterator[LabeledScanPair]:
        for unit in self.my_units():
            rows = self.rows_of(unit)
            for position in range(self.consumed.get(unit, 0), len(rows)):
                row = rows[position]
                if row["status"] != "ok" or not row["source_index"]:
                    yield self._skipped(unit, position, row)
                    continue
                if self.min_confidence > 0 and (row.get("confidence") or 0.0) < self.min_confidence:
                    yield self._skipped(unit, position, row, below_confidence=True)
                    continue
                yield self._join(unit, position, row)

    def _skipped(
        self, unit: Unit, position: int, row: dict[str, Any], below_confidence: bool = False
    ) -> LabeledScanPair:
        """A placeholder for a row that is not trained on, so that progress still counts it."""
        empty_i, empty_f = np.zeros(0, np.int64), np.zeros(0, np.float32)
        return LabeledScanPair(
            unit, position, row["pair_id"], None, None, np.full((4, 4), np.nan),
            empty_i, empty_i, empty_f, empty_i, empty_i, empty_f, below_confidence,
        )  # fmt: skip

    def _join(self, unit: Unit, position: int, row: dict[str, Any]) -> LabeledScanPair:
        sequence = row["sequence"]
        scans = [self.archive.load(sequence, int(row[k])) for k in ("source", "target")]
        for scan, expected in zip(scans, (row["source_hash"], row["target_hash"]), strict=True):
            if scan.content_hash != expected:
                raise ContentHashMismatch(
                    f"{scan.path or scan.scan_id}: content hash {scan.content_hash} differs from {expected} stored "
                    f"with pair {row['pair_id']}; the archive changed after labeling, relabel this epoch"
                )
        T = np.asarray(row["T_target_source"], dtype=np.float64).reshape(4, 4)
        return LabeledScanPair(
            unit=unit,
            row=position,
            pair_id=row["pair_id"],
            source=scans[0],
            target=scans[1],
            T_target_source=T,
            source_index=np.asarray(row["source_index"], dtype=np.int64),
            target_index=np.asarray(row["target_index"], dtype=np.int64),
            weights=np.asarray(row["weights"], dtype=np.float32),
            spd_source_index=np.asarray(row["spd_source_index"], dtype=np.int64),
            spd_target_index=np.asarray(row["spd_target_index"], dtype=np.int64),
            spd_weights=np.asarray(row["spd_weights"], dtype=np.float32),
        )


def collate_pairs(items: list[LabeledScanPair]) -> list[LabeledScanPair]:
    """DataLoader collate: keep the pairs as a list (clouds differ in size)."""
    return items
