"""Labeling jobs as typed values: what a client submits, and the progress the driver reports.

A job labels the pairs of one archive with one teacher (checkpoint + version name) and one segmenter into one
store epoch. The spec is validated here (pydantic, no heavy imports) so that the CLI, the REST service and the
Ray driver all refuse the same bad input with the same field names.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator
from pydantic.config import JsonDict

JobState = Literal["queued", "running", "succeeded", "failed", "cancelling", "cancelled"]
TERMINAL_STATES: frozenset[str] = frozenset({"succeeded", "failed", "cancelled"})
DATASETS = ("kitti", "nuscenes", "folder")
LABELERS = ("nn", "eyoc", "caesar")


class PairSelection(BaseModel):
    """Which pairs of the archive to label."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    protocol: Literal["train", "eval"] = Field("train", description="training pairs (I ~ U{1..i_max}) or eval bins")
    sampler: Literal["eyoc", "dense"] = Field(
        "eyoc", description="eval pairs: EYOC's test pairs (the protocol) or the dense sampler (short archives)"
    )
    split: str | None = Field("train", description="archive split whose sequences are used (None: all)")
    sequences: tuple[str, ...] = Field((), description="explicit sequences; overrides split when non-empty")
    i_max: int = Field(1, ge=1, le=1000, description="largest frame interval of training pairs")
    seed: int = Field(0, ge=0, description="seed of the pair sampling")
    max_pairs: int | None = Field(None, ge=1, description="cap on the number of pairs (the first ones kept)")


class TeacherSpec(BaseModel):
    """The teacher network: a checkpoint, or a random initialisation of a named size (epoch 0 of the loop)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    version: str = Field(..., min_length=1, max_length=128, pattern=r"^[A-Za-z0-9._-]+$")
    checkpoint: str | None = Field(None, description="path of an FCGF checkpoint; None = random init")
    random_seed: int = Field(0, ge=0, description="seed of the random init when checkpoint is None")
    small: bool = Field(False, description="random init of the small FCGF variant (demo / tests)")


class SegmenterSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field("unet", min_length=1)
    checkpoint: str | None = None
    options: dict[str, Any] = Field(default_factory=dict)


# The caesar labeler's rule in the JSON schema too (what OpenAPI clients and fuzzers read): segmenter required.
_CAESAR_NEEDS_A_SEGMENTER: JsonDict = {
    "if": {"properties": {"labeler": {"const": "caesar"}}},
    "then": {"required": ["segmenter"], "properties": {"segmenter": {"type": "object"}}},
}


class JobSpec(BaseModel):
    """One labeling job: (archive, pairs, teacher, segmenter, labeler config, store, epoch)."""

    model_config = ConfigDict(extra="forbid", frozen=True, json_schema_extra=_CAESAR_NEEDS_A_SEGMENTER)
    dataset: Literal["kitti", "nuscenes", "folder"] = "kitti"
    archive_root: str = Field(..., min_length=1, description="root of the archive (under a configured data root)")
    pairs: PairSelection = PairSelection()
    teacher: TeacherSpec
    labeler: Literal["nn", "eyoc", "caesar"] = "caesar"  # before segmenter: its validator reads the labeler
    segmenter: SegmenterSpec | None = Field(
        None, validate_default=True, description="F_sem; required by the caesar labeler"
    )
    labeler_options: dict[str, Any] = Field(default_factory=dict, description="LabelerConfig fields to override")
    store: str = Field(..., min_length=1, description="label store path or URI")
    cache: str | None = Field(
        None, min_length=1, description="scan cache root (F_sem and saliency per scan, shared by every epoch)"
    )
    cache_precision: Literal["float16", "float32"] = Field(
        "float16", description="how the cache stores F_sem: float16 (half the bytes) or float32 (exact)"
    )
    min_confidence: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="count the ok pairs whose label confidence is below this when the epoch is published (the "
        "job's pairs_below_confidence; nothing is dropped, `caesar train --min-confidence` does that); 0: off",
    )
    epoch: int = Field(0, ge=0, le=100_000)
    shard_size: int = Field(8, ge=1, le=10_000, description="pairs per shard (one Ray task)")
    max_retries: int = Field(3, ge=0, le=20, description="retries of a shard after a transient failure")
    device: str = Field(
        "cpu", pattern=r"^(cpu|cuda(:[0-9]+)?)$", description="torch device of the labeler actors ('cpu', 'cuda:0')"
    )

    @field_validator("segmenter")
    @classmethod
    def _segmenter(cls, value: SegmenterSpec | None, info: ValidationInfo) -> SegmenterSpec | None:
        if value is None and info.data.get("labeler") == "caesar":
            raise ValueError("the caesar labeler needs a segmenter (F_sem); give segmenter.name")
        return value

    def spec_hash(self) -> str:
        """Stable hash of the spec: the idempotency key when the client gives none."""
        canonical = json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
        return hashlib.blake2b(canonical.encode(), digest_size=16).hexdigest()


class ShardCounts(BaseModel):
    model_config = ConfigDict(extra="forbid")
    pending: int = 0
    running: int = 0
    committed: int = 0
    failed: int = 0

    @property
    def total(self) -> int:
        return self.pending + self.running + self.committed + self.failed


class JobProgress(BaseModel):
    """What the driver reports while a job runs (and at its end)."""

    model_config = ConfigDict(extra="forbid")
    state: JobState = "queued"
    shards: ShardCounts = ShardCounts()
    pairs_total: int = 0
    pairs_done: int = 0  # pairs in committed shards (ok + failed rows)
    pairs_failed: int = 0  # failed rows (deterministic per-pair failures) in committed shards
    pairs_per_second: float = 0.0
    eta_seconds: float | None = None
    cache_hits: int = 0  # scan-cache lookups of this run that found a valid entry
    cache_misses: int = 0  # ... that found none (computed and written)
    cache_replaced: int = 0  # ... that found a bad entry (recomputed and replaced)
    pairs_below_confidence: int | None = None  # published ok pairs below the spec's min_confidence; None: not counted
    error: str = ""  # why the job failed, when it did
