"""Shard planning: a job spec -> its pairs -> shards with stable ids, and the plan's fingerprint.

Pure code (no Ray): the same spec over the same archive always gives the same shards, which is what lets a
rerun of a job find its commit records. The fingerprint is what a store epoch is claimed with: a second job
on the epoch must plan exactly the same pairs into the same shards with the same teacher, segmenter and
labeler config (device and retry settings may differ; the archive root may too, as mounts differ by machine).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

from pipeline.archives import Archive, open_archive
from pipeline.pairs import PairSelectionError, attach_ground_truth, check_listed_pairs, pairs_of_archive
from schemas.jobs import JobSpec
from schemas.scan import ScanPair


@dataclass(frozen=True)
class Shard:
    shard_id: int  # position of the shard in the plan: 0, 1, ...
    pairs: tuple[ScanPair, ...]


@dataclass(frozen=True)
class JobPlan:
    spec: JobSpec
    pairs: tuple[ScanPair, ...]
    shards: tuple[Shard, ...]
    fingerprint: str

    @property
    def num_pairs(self) -> int:
        return len(self.pairs)

    def shard(self, shard_id: int) -> Shard:
        return self.shards[shard_id]


def select_pairs(spec: JobSpec, archive: Archive) -> list[ScanPair]:
    """The job's pairs in a deterministic order: a listed selection in its order, else sequences sorted, each in
    ``pairs_of_archive`` order.

    Pairs repeated by the protocol or the list (the same frames in two distance bins) are kept once, the first
    time. Raises PairSelectionError naming what was searched when the selection gives no pairs.
    """
    selection = spec.pairs
    if selection.listed:
        listed = [ScanPair(p.sequence, p.source, p.target) for p in selection.listed]
        check_listed_pairs(archive, listed, "pairs.listed")
        return _first_pairs(attach_ground_truth(archive, listed), selection.max_pairs)
    if selection.sequences:
        present = set(archive.sequences())
        missing = [s for s in selection.sequences if s not in present]
        if missing:
            raise PairSelectionError(f"sequences {missing} are not in the archive; present: {sorted(present)}")
        sequences = sorted(selection.sequences)
    else:
        sequences = sorted(archive.sequences(selection.split if archive.has_splits else None))
    if not sequences:
        raise PairSelectionError(f"no sequences to label in {spec.archive_root} (split {selection.split!r})")
    pairs = pairs_of_archive(
        archive,
        sequences,
        selection.protocol,
        selection.seed,
        selection.i_max,
        stride=selection.stride,
        sampler=selection.sampler,
    )
    chosen = _first_pairs(pairs, selection.max_pairs)
    if not chosen:
        searched = selection.model_dump(exclude={"listed", "max_pairs"})
        raise PairSelectionError(
            f"no pairs in {spec.archive_root}: {selection.protocol} pairs of sequences {', '.join(sequences)} "
            f"(selection {searched}; frames per sequence: "
            + ", ".join(f"{s} {len(archive.index(s).frames)}" for s in sequences)
            + ")"
        )
    return chosen


def _first_pairs(pairs: list[ScanPair], max_pairs: int | None) -> list[ScanPair]:
    """Each pair id once (the first time), at most ``max_pairs`` of them."""
    unique: dict[str, ScanPair] = {}
    for pair in pairs:
        unique.setdefault(pair.pair_id, pair)
    chosen = list(unique.values())
    return chosen if max_pairs is None else chosen[:max_pairs]


def plan_shards(pairs: list[ScanPair] | tuple[ScanPair, ...], shard_size: int) -> tuple[Shard, ...]:
    """Consecutive runs of ``shard_size`` pairs; shard ids are positions, so they are stable for a spec."""
    if shard_size < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    return tuple(
        Shard(k, tuple(pairs[first : first + shard_size])) for k, first in enumerate(range(0, len(pairs), shard_size))
    )


def plan_fingerprint(spec: JobSpec, pairs: list[ScanPair] | tuple[ScanPair, ...]) -> str:
    """Hash of what decides the epoch's rows: dataset, pair ids, shard size, teacher, segmenter, labeler."""
    content = {
        "dataset": spec.dataset,
        "pairs": [p.pair_id for p in pairs],
        "shard_size": spec.shard_size,
        "teacher": spec.teacher.model_dump(mode="json"),
        "segmenter": spec.segmenter.model_dump(mode="json") if spec.segmenter else None,
        "labeler": spec.labeler,
        "labeler_options": spec.labeler_options,
    }
    if spec.archive_options.given():  # how scans are read changes the rows (absent: as plans were hashed before)
        content["archive_options"] = spec.archive_options.given()
    canonical = json.dumps(content, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.blake2b(canonical.encode(), digest_size=16).hexdigest()


def plan_job(spec: JobSpec, archive: Archive | None = None) -> JobPlan:
    """Open the archive (unless given), select the pairs and cut them into shards."""
    if archive is None:
        archive = open_archive(spec.dataset, spec.archive_root, **spec.archive_options.given())
    pairs = tuple(select_pairs(spec, archive))
    return JobPlan(spec, pairs, plan_shards(pairs, spec.shard_size), plan_fingerprint(spec, pairs))
