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
from pipeline.pairs import pairs_of_archive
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
    """The job's pairs in a deterministic order: sequences sorted, each in ``pairs_of_archive`` order.

    Pairs repeated by the protocol (the same frames in two distance bins) are kept once, the first time.
    """
    selection = spec.pairs
    if selection.sequences:
        present = set(archive.sequences())
        missing = [s for s in selection.sequences if s not in present]
        if missing:
            raise ValueError(f"sequences {missing} are not in the archive; present: {sorted(present)}")
        sequences = sorted(selection.sequences)
    else:
        sequences = sorted(archive.sequences(selection.split if archive.has_splits else None))
    if not sequences:
        raise ValueError(f"no sequences to label in {spec.archive_root} (split {selection.split!r})")
    pairs = pairs_of_archive(archive, sequences, selection.protocol, selection.seed, selection.i_max, selection.sampler)
    unique: dict[str, ScanPair] = {}
    for pair in pairs:
        unique.setdefault(pair.pair_id, pair)
    chosen = list(unique.values())
    if selection.max_pairs is not None:
        chosen = chosen[: selection.max_pairs]
    if not chosen:
        raise ValueError(f"the pair selection {selection.model_dump()} gives no pairs in {spec.archive_root}")
    return chosen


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
    canonical = json.dumps(content, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.blake2b(canonical.encode(), digest_size=16).hexdigest()


def plan_job(spec: JobSpec, archive: Archive | None = None) -> JobPlan:
    """Open the archive (unless given), select the pairs and cut them into shards."""
    archive = archive if archive is not None else open_archive(spec.dataset, spec.archive_root)
    pairs = tuple(select_pairs(spec, archive))
    return JobPlan(spec, pairs, plan_shards(pairs, spec.shard_size), plan_fingerprint(spec, pairs))
