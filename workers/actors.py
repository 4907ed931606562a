"""The labeler actor: loads the teacher, segmenter and labeler once, then labels and commits shard after shard.

``ShardLabeler`` is a plain class (tests and the benchmark use it without Ray); ``labeler_actor_class`` wraps
it with ``ray.remote`` and the resources of the job's device. A call labels one shard with
``PairLabelingRunner`` (a corrupt scan becomes a failed row, never an exception), adds the ground-truth inlier
ratio for monitoring, and writes + commits the rows through the store. A shard that is already committed is
returned as it is, without labeling: retries and duplicate deliveries are no-ops.
"""

from __future__ import annotations

import functools
import os
import socket
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.archives import Archive, open_archive
from pipeline.labeler.base import labeler_config, make_labeler
from pipeline.labeler.runner import LabeledPair, PairLabelingRunner, build_teacher
from pipeline.metrics import inlier_ratio
from pipeline.scan_cache import DEFAULT_SALIENCY_NEIGHBOURS, CacheCounters, ScanCache, segmenter_hash
from pipeline.segmentation.base import Segmenter, make_segmenter
from schemas.jobs import JobSpec
from schemas.label_store import GT_INLIER_THRESHOLD_M, CommitRecord, rows_to_table
from schemas.scan import Scan, ScanPair, SequenceIndex
from workers.store import LabelStore, open_store


@dataclass(frozen=True)
class ShardTask:
    """One call of an actor: label ``pairs`` as shard ``shard`` of the job's epoch, attempt ``attempt``."""

    job_id: str
    shard: int
    attempt: int
    pairs: tuple[ScanPair, ...]


@dataclass(frozen=True)
class ShardResult:
    shard: int
    attempt: int
    record: CommitRecord  # the record that counts for the shard
    labeled: bool  # False when the shard was already committed and nothing was labeled
    won: bool  # whether this attempt's file is the committed one
    seconds: float  # time inside the actor for this call
    worker: str
    cache: CacheCounters = field(default_factory=CacheCounters)  # the scan cache's lookups of this call


class ShardLabeler:
    """Owns the models of one job; ``label_shard(task)`` labels and commits one shard."""

    def __init__(
        self, spec: JobSpec, device: str | None = None, torch_threads: int | None = 1, archive: Archive | None = None
    ) -> None:
        """``archive``: the driver's, with the sequence indices it built while planning (none are rebuilt here);
        without one, the spec's archive is opened on the first shard (see ``store``)."""
        import torch

        if torch_threads is not None:
            torch.set_num_threads(torch_threads)  # actors share the node's cores; no oversubscription
        self.spec = spec
        self.device = device or ("cuda" if spec.device.startswith("cuda") else "cpu")  # Ray maps the GPU to 0
        teacher = build_teacher(spec.teacher.checkpoint, spec.teacher.random_seed, spec.teacher.small, self.device)
        segmenter = None
        if spec.segmenter is not None:
            seg = spec.segmenter
            segmenter = make_segmenter(seg.name, checkpoint=seg.checkpoint, device=self.device, **seg.options)
        labeler = make_labeler(spec.labeler, spec.labeler_options)
        self.cache = job_cache(spec, segmenter, teacher.config.voxel_size) if labeler.needs_semantics else None
        self.runner = PairLabelingRunner(teacher, labeler, segmenter, self.device, cache=self.cache)
        if archive is not None:
            self.archive = archive  # fills the cached property below
        self.worker = f"{socket.gethostname()}:{os.getpid()}"

    @functools.cached_property
    def archive(self) -> Archive:
        """The spec's archive, opened on the first shard when the driver passed none: a bucket that is away then
        fails that shard, which the driver retries, instead of the actor's start."""
        return open_archive(self.spec.dataset, self.spec.archive_root, **self.spec.archive_options.given())

    @functools.cached_property
    def store(self) -> LabelStore:
        """The job's store, opened on the first shard (and again on the next while opening fails): an object store
        that is away then fails that shard, which the driver retries with backoff, instead of the actor's start,
        which would fail the job."""
        return open_store(self.spec.store, create=True)

    def ready(self) -> str:
        """Returns once the models are loaded (the driver waits on it before sending work)."""
        return self.worker

    def label_shard(self, task: ShardTask) -> ShardResult:
        start = time.perf_counter()
        spec = self.spec
        existing = self.store.commit_record(spec.epoch, task.shard)
        if existing is not None:
            return ShardResult(
                task.shard, task.attempt, existing, False, False, time.perf_counter() - start, self.worker
            )
        self.store.record_attempt(spec.epoch, task.shard, task.attempt, task.job_id, self.worker)
        table, cache_counts = self.label_rows(task)
        outcome = self.store.write_shard(
            table,
            spec.epoch,
            spec.teacher.version,
            task.shard,
            task.attempt,
            task.job_id,
            worker=self.worker,
            labeling_seconds=time.perf_counter() - start,
        )
        seconds = time.perf_counter() - start
        record, won = outcome.record, outcome.won
        return ShardResult(task.shard, task.attempt, record, True, won, seconds, self.worker, cache_counts)

    def label_rows(self, task: ShardTask) -> tuple[pa.Table, CacheCounters]:
        """The shard's store rows (ground-truth inlier ratios added) and the scan cache's lookups for them."""
        archive = RecordingArchive(self.archive)
        cache_before = self.cache.counters.copy() if self.cache is not None else CacheCounters()
        labeled = self.runner.label(archive, task.pairs)
        cache_counts = self.cache.counters.minus(cache_before) if self.cache is not None else CacheCounters()
        ratios = [gt_inlier_ratio(lp, archive.points) for lp in labeled]
        archive.points.clear()
        return rows_to_table(labeled, self.spec.teacher.version, self.spec.epoch, ratios), cache_counts


def job_cache(spec: JobSpec, segmenter: Segmenter | None, voxel_size: float) -> ScanCache | None:
    """The job's scan cache (None without ``spec.cache``), keyed by the segmenter's checkpoint bytes."""
    if spec.cache is None or spec.segmenter is None or segmenter is None:
        return None
    seg = spec.segmenter
    dcrm = getattr(labeler_config(spec.labeler, spec.labeler_options), "dcrm", None)
    return ScanCache(
        spec.cache,
        segmenter,
        segmenter_hash(seg.name, seg.checkpoint, seg.options),
        voxel_size,
        getattr(dcrm, "saliency_neighbours", DEFAULT_SALIENCY_NEIGHBOURS),
        spec.cache_precision,
    )


def gt_inlier_ratio(
    labeled: LabeledPair, points: dict[tuple[str, int], np.ndarray], threshold_m: float = GT_INLIER_THRESHOLD_M
) -> float | None:
    """Share of a pair's labels that are inliers under the archive's ground-truth pose (monitoring only).

    None when the pair has no ground truth, no labels, or its scans were not read.
    """
    pair, labels = labeled.pair, labeled.labels
    if pair.T_target_source is None or labels.status != "ok" or labels.num_labels == 0:
        return None
    source, target = points.get((pair.sequence, pair.source)), points.get((pair.sequence, pair.target))
    if source is None or target is None:
        return None
    return inlier_ratio(source, target, labels.source_index, labels.target_index, pair.T_target_source, threshold_m)


class RecordingArchive:
    """An archive that keeps the points of the scans loaded through it (for the ground-truth check)."""

    def __init__(self, inner: Archive) -> None:
        self.inner = inner
        self.root = inner.root
        self.has_splits = inner.has_splits
        self.train_start_every = inner.train_start_every
        self.train_intervals_count_scans = inner.train_intervals_count_scans
        self.train_max_distance_m = inner.train_max_distance_m
        self.points: dict[tuple[str, int], np.ndarray] = {}

    def sequences(self, split: str | None = None) -> list[str]:
        return self.inner.sequences(split)

    def index(self, sequence: str) -> SequenceIndex:
        return self.inner.index(sequence)

    def load(self, sequence: str, frame: int) -> Scan:
        scan = self.inner.load(sequence, frame)
        self.points[(sequence, frame)] = scan.points
        return scan


def labeler_actor_class(
    spec: JobSpec, name: str | None = None, namespace: str | None = None, actor_class: type | None = None
) -> Any:
    """``ShardLabeler`` as a Ray actor class with the job's resources: one GPU per actor for CUDA, else one CPU.

    Actors are not restarted by Ray (``max_restarts=0``): the driver replaces a dead actor itself and retries
    its shards, so a shard's side effects are under the driver's control. ``actor_class``: a subclass of
    ``ShardLabeler`` to run instead (the scale benchmark's instant labeler).
    """
    import ray

    resources: dict[str, Any] = {"num_gpus": 1, "num_cpus": 1} if spec.device.startswith("cuda") else {"num_cpus": 1}
    options: dict[str, Any] = {**resources, "max_restarts": 0, "max_task_retries": 0}
    if name is not None:
        options["name"] = name
    if namespace is not None:
        options["namespace"] = namespace
    if actor_class is not None and actor_class is not ShardLabeler:
        return ray.remote(actor_class).options(**options)
    global _REMOTE_SHARD_LABELER
    if _REMOTE_SHARD_LABELER is None:
        _REMOTE_SHARD_LABELER = ray.remote(ShardLabeler)
    return _REMOTE_SHARD_LABELER.options(**options)


_REMOTE_SHARD_LABELER: Any = None  # ray.remote(ShardLabeler), made on first use (importing Ray is slow)
