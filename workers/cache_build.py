"""Filling the scan cache for a whole archive as a Ray job: a fixed pool of actors over shards of scans.

Each actor loads the segmenter once (``CacheBuilder``) and fills the cache scan by scan through
``pipeline.scan_cache.ScanCache``, so the build is resumable for free: a valid entry is a hit and is only read
back (verified), a bad one is recomputed and replaced. A scan that cannot be read or segmented is reported
in the stats with its reason; it does not stop the build. ``CacheBuilder`` is a plain class (tests use it
without Ray); ``build_cache`` runs it on the connected Ray.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from schemas.jobs import ArchiveOptions, SegmenterSpec

ScanKey = tuple[str, int]  # (sequence, frame)
Outcome = Literal["hit", "computed", "replaced", "failed"]


class CacheBuildSpec(BaseModel):
    """Which scans, which segmenter, which cache key (voxel size, saliency k, precision)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    dataset: Literal["kitti", "nuscenes", "folder"] = "kitti"
    archive_root: str = Field(..., min_length=1)
    archive_options: ArchiveOptions = Field(ArchiveOptions(), description="how a folder archive is read")
    cache_root: str = Field(..., min_length=1)
    segmenter: SegmenterSpec
    voxel_size: float = Field(0.3, gt=0, description="the labeler's (teacher's) voxel edge in metres")
    saliency_neighbours: int = Field(48, ge=3, description="k of the saliency (DcrmConfig.saliency_neighbours)")
    precision: Literal["float16", "float32"] = "float16"
    shard_size: int = Field(16, ge=1, description="scans per actor call")
    device: str = Field("cpu", pattern=r"^(cpu|cuda(:[0-9]+)?)$")


@dataclass(frozen=True)
class ScanOutcome:
    scan_id: str
    outcome: Outcome
    bytes: int  # the entry's size (read or written); 0 when failed
    error: str = ""


@dataclass
class CacheBuildStats:
    scans: int = 0
    hits: int = 0  # valid entries already present
    computed: int = 0  # no entry: computed and written
    replaced: int = 0  # a bad entry: recomputed and replaced
    failed: list[tuple[str, str]] = field(default_factory=list)  # (scan id, reason)
    entry_bytes: int = 0  # sum of the entries' sizes over the scans that have one
    seconds: float = 0.0
    workers: int = 0

    @property
    def bytes_per_scan(self) -> float:
        cached = self.scans - len(self.failed)
        return self.entry_bytes / cached if cached else 0.0

    def add(self, outcomes: Sequence[ScanOutcome]) -> None:
        for o in outcomes:
            self.scans += 1
            self.entry_bytes += o.bytes
            if o.outcome == "failed":
                self.failed.append((o.scan_id, o.error))
            elif o.outcome == "hit":
                self.hits += 1
            elif o.outcome == "replaced":
                self.replaced += 1
            else:
                self.computed += 1


def plan_scans(archive: Any, sequences: Sequence[str]) -> list[ScanKey]:
    """Every frame on disk of ``sequences``, in order."""
    return [(sequence, int(frame)) for sequence in sequences for frame in archive.index(sequence).frames]


class CacheBuilder:
    """Owns one segmenter and the cache; ``build(keys)`` fills the entries of some scans."""

    def __init__(self, spec: CacheBuildSpec, torch_threads: int | None = 1) -> None:
        import torch

        from pipeline.archives import open_archive
        from pipeline.scan_cache import ScanCache, segmenter_hash
        from pipeline.segmentation.base import make_segmenter

        if torch_threads is not None:
            torch.set_num_threads(torch_threads)  # actors share the node's cores
        seg = spec.segmenter
        device = "cuda" if spec.device.startswith("cuda") else "cpu"  # Ray maps the actor's GPU to 0
        segmenter = make_segmenter(seg.name, checkpoint=seg.checkpoint, device=device, **seg.options)
        self.archive = open_archive(spec.dataset, spec.archive_root, **spec.archive_options.given())
        self.cache = ScanCache(
            spec.cache_root,
            segmenter,
            segmenter_hash(seg.name, seg.checkpoint, seg.options),
            spec.voxel_size,
            spec.saliency_neighbours,
            spec.precision,
        )

    def ready(self) -> bool:
        return True

    def build(self, keys: Sequence[ScanKey]) -> list[ScanOutcome]:
        from pipeline.archives.base import ArchiveError
        from pipeline.segmentation.base import SegmenterError

        outcomes = []
        for sequence, frame in keys:
            scan_id = f"{sequence}/{frame:06d}"
            before = self.cache.counters.copy()
            try:
                self.cache.cues(self.archive.load(sequence, frame))
            except (ArchiveError, SegmenterError, OSError, KeyError, ValueError) as error:
                outcomes.append(ScanOutcome(scan_id, "failed", 0, f"{type(error).__name__}: {error}"))
                continue
            delta = self.cache.counters.minus(before)
            outcome: Outcome = "hit" if delta.hits else "replaced" if delta.replaced else "computed"
            outcomes.append(ScanOutcome(scan_id, outcome, delta.bytes_read + delta.bytes_written))
        return outcomes


def build_cache(
    spec: CacheBuildSpec,
    scans: Sequence[ScanKey],
    num_workers: int | None = None,
    on_progress: Callable[[CacheBuildStats], None] | None = None,
) -> CacheBuildStats:
    """Fill the cache entries of ``scans`` on the connected Ray with a fixed pool of ``CacheBuilder`` actors."""
    import ray
    from ray.util import ActorPool

    from pipeline.scan_cache import check_writable

    if not ray.is_initialized():
        raise RuntimeError("Ray is not connected: call workers.cluster.connect(...) before building a cache")
    check_writable(spec.cache_root)  # fails before any actor starts, naming the root
    start = time.monotonic()
    shards = [list(scans[i : i + spec.shard_size]) for i in range(0, len(scans), spec.shard_size)]
    gpu = spec.device.startswith("cuda")
    if num_workers is None:
        num_workers = int(ray.cluster_resources().get("GPU" if gpu else "CPU", 1))
    stats = CacheBuildStats(workers=max(1, min(num_workers, len(shards))))
    if not shards:
        return stats
    resources: dict[str, Any] = {"num_cpus": 1, "num_gpus": 1} if gpu else {"num_cpus": 1}
    remote: Any = ray.remote(CacheBuilder).options(**resources, max_restarts=0)
    actors: list[Any] = [remote.remote(spec) for _ in range(stats.workers)]
    try:
        ray.get([a.ready.remote() for a in actors])
        for outcomes in ActorPool(actors).map_unordered(lambda actor, keys: actor.build.remote(keys), shards):
            stats.add(outcomes)
            stats.seconds = time.monotonic() - start
            if on_progress is not None:
                on_progress(stats)
    finally:
        for actor in actors:
            ray.kill(actor, no_restart=True)
    stats.seconds = time.monotonic() - start
    return stats
