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


class ListedPair(BaseModel):
    """One pair of an explicit list: frame ids as the archive numbers them (a folder's file-stem numbers)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    sequence: str = Field(..., min_length=1)
    source: int = Field(..., ge=0, description="frame id of the source scan")
    target: int = Field(..., ge=0, description="frame id of the target scan")


class PairSelection(BaseModel):
    """Which pairs of the archive to label: an explicit list, or the pairs a protocol draws."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    listed: tuple[ListedPair, ...] = Field(
        (), max_length=1_000_000, description="label exactly these pairs; protocol, split and sequences then unused"
    )
    protocol: Literal["train", "eval"] = Field("train", description="training pairs (I ~ U{1..i_max}) or eval bins")
    sampler: Literal["eyoc", "dense"] = Field(
        "eyoc", description="eval pairs: EYOC's test pairs (the protocol) or the dense sampler (short archives)"
    )
    split: str | None = Field("train", description="archive split whose sequences are used (None: all)")
    sequences: tuple[str, ...] = Field((), description="explicit sequences; overrides split when non-empty")
    i_max: int = Field(1, ge=1, le=1000, description="largest frame interval of training pairs")
    stride: int | None = Field(
        None,
        ge=1,
        le=100_000,
        description="training pairs start every this many frames (None: the archive's, EYOC's 11 on KITTI and "
        "folders, 8 key frames on nuScenes)",
    )
    seed: int = Field(0, ge=0, description="seed of the pair sampling")
    max_pairs: int | None = Field(None, ge=1, description="cap on the number of pairs (the first ones kept)")


class TeacherSpec(BaseModel):
    """The teacher network: a checkpoint, or a random initialisation of a named size (epoch 0 of the loop)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    version: str = Field(..., min_length=1, max_length=128, pattern=r"^[A-Za-z0-9._-]+$")
    checkpoint: str | None = Field(None, description="path of an FCGF checkpoint; None = random init")
    random_seed: int = Field(0, ge=0, description="seed of the random init when checkpoint is None")
    small: bool = Field(
        False,
        description="random init of the narrow FCGF (16/32/64/96 channels, for CPU runs) instead of the paper's "
        "full-size one; a checkpoint brings its own size",
    )


class SegmenterSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field("unet", min_length=1)
    checkpoint: str | None = None
    options: dict[str, Any] = Field(default_factory=dict)


class ArchiveOptions(BaseModel):
    """How a folder archive is read (the defaults read KITTI-like folders; other layouts take none of these)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    poses: str | None = Field(
        None,
        min_length=1,
        description="pose file, relative to each sequence folder or absolute (None: poses.txt, "
        "else poses.tum, when present)",
    )
    poses_format: Literal["kitti", "tum"] | None = Field(
        None,
        description="kitti: 12 numbers per line (row-major 3x4 T_world_lidar); tum: timestamp tx ty tz qx qy "
        "qz qw; None: tum for a .tum file, else kitti",
    )
    bin_fields: int = Field(4, ge=3, le=64, description="float32 values per point in .bin files (x, y, z first)")
    frame_ids: Literal["stem", "index"] = Field(
        "stem",
        description="stem: file stem numbers where every stem is a number, else name-order indices; index: "
        "name-order indices always",
    )
    intensity_scale: float | None = Field(
        None, gt=0, description="intensity divisor; None: per scan, a maximum above 1 is 0-255, above 255 0-65535"
    )

    def given(self) -> dict[str, Any]:
        """The options that differ from the defaults (what the folder reader is opened with)."""
        return self.model_dump(exclude_defaults=True)


# The caesar labeler's rule in the JSON schema too (what OpenAPI clients and fuzzers read): segmenter required.
# ... and that only a folder archive takes archive options other than the defaults (an absent dataset is kitti).
_ARCHIVE_DEFAULTS_ONLY: JsonDict = {
    "poses": {"type": "null"},
    "poses_format": {"type": "null"},
    "bin_fields": {"const": 4},
    "intensity_scale": {"type": "null"},
    "frame_ids": {"const": "stem"},
}
_JOB_RULES: JsonDict = {
    "if": {"properties": {"labeler": {"const": "caesar"}}},
    "then": {"required": ["segmenter"], "properties": {"segmenter": {"type": "object"}}},
    "allOf": [
        {
            "if": {"not": {"required": ["dataset"], "properties": {"dataset": {"const": "folder"}}}},
            "then": {"properties": {"archive_options": {"properties": _ARCHIVE_DEFAULTS_ONLY}}},
        }
    ],
}


class JobSpec(BaseModel):
    """One labeling job: (archive, pairs, teacher, segmenter, labeler config, store, epoch)."""

    model_config = ConfigDict(extra="forbid", frozen=True, json_schema_extra=_JOB_RULES)
    dataset: Literal["kitti", "nuscenes", "folder"] = "kitti"
    archive_root: str = Field(..., min_length=1, description="root of the archive (under a configured data root)")
    archive_options: ArchiveOptions = Field(ArchiveOptions(), description="how a folder archive is read")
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
    max_retries: int = Field(
        3, ge=0, le=20, description="retries of a shard after a transient failure made however fast they fail"
    )
    retry_deadline_s: float = Field(
        120.0,
        ge=0.0,
        le=86_400.0,
        description="seconds a shard (and publishing) keeps being retried after its first transient failure, with "
        "exponential backoff and jitter; it gives up once this has passed and max_retries retries were made",
    )
    device: str = Field(
        "cpu", pattern=r"^(cpu|cuda(:[0-9]+)?)$", description="torch device of the labeler actors ('cpu', 'cuda:0')"
    )

    @field_validator("archive_options")
    @classmethod
    def _archive_options(cls, value: ArchiveOptions, info: ValidationInfo) -> ArchiveOptions:
        if value.given() and info.data.get("dataset") != "folder":
            raise ValueError(f"archive_options {sorted(value.given())} read folder archives only")
        return value

    @field_validator("segmenter")
    @classmethod
    def _segmenter(cls, value: SegmenterSpec | None, info: ValidationInfo) -> SegmenterSpec | None:
        if value is None and info.data.get("labeler") == "caesar":
            raise ValueError("the caesar labeler needs a segmenter (F_sem); give segmenter.name")
        return value

    def spec_hash(self) -> str:
        """Stable hash of the spec: the idempotency key when the client gives none."""
        fields = self.model_dump(mode="json")
        # fields at their defaults that older specs did not have are left out: such a spec hashes as it did
        if not self.archive_options.given():
            del fields["archive_options"]
        if fields["retry_deadline_s"] == JobSpec.model_fields["retry_deadline_s"].default:
            del fields["retry_deadline_s"]
        for name in ("listed", "stride"):
            if not fields["pairs"][name]:
                del fields["pairs"][name]
        canonical = json.dumps(fields, sort_keys=True, separators=(",", ":"))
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
