"""The label store's on-disk contract: the Arrow schema of a pair row, the layout, and the control records.

One row per scan pair (never one per correspondence): identifiers, quality scalars, the estimated pose as a
``list<float64>`` of 16 (row-major; not a fixed-size list, which is about 3x slower to read in Arrow), and the
correspondences and SPD targets as list columns of raw-point indices (int32) and weights (float32). Every reader
and writer imports the names below; ``LABEL_STORE_VERSION`` is written into the store metadata, every control
record and every Parquet file; readers accept ``READABLE_VERSIONS`` and refuse any other. Version 2 added the
pair's label confidence (``confidence``, its components ``confidence_<name>``, ``n_consensus``); version-1
files read as confidence 0 with no components.

Layout under the store root (``{...}`` are the format fields of the constants)::

    _store.json                                             StoreMetadata (format, schema version)
    _epochs/epoch=3/claim.json                              EpochClaim: teacher version + plan of the epoch's job
    _epochs/epoch=3/attempts/shard=00012/attempt=0.json     one per labeling attempt of a shard (audit)
    _epochs/epoch=3/commits/shard=00012.json                CommitRecord, create-if-absent: first writer wins
    _epochs/epoch=3/manifest.json                           EpochManifest, written last (tmp + replace)
    teacher=t0/epoch=3/shard=00012/part-00012-0.parquet     immutable data file of attempt 0 of shard 12
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime, timezone
from typing import Any, Protocol

import numpy as np
import pyarrow as pa
from pydantic import BaseModel, ConfigDict, Field

from schemas.labels import CONFIDENCE_COMPONENTS, STAGES, PairLabels
from schemas.scan import ScanPair

LABEL_STORE_VERSION = 2
READABLE_VERSIONS = (1, 2)  # version 1: before the confidence columns
STORE_FORMAT = "caesar-label-store"
VERSION_METADATA_KEY = b"caesar.label_store_version"  # Parquet/Arrow schema metadata of every data file

ROW_GROUP_SIZE = 64  # rows per Parquet row group: list-heavy rows (~5k labels each) make ~2-3 MB groups
COMPRESSION = "zstd"
GT_INLIER_THRESHOLD_M = 0.6  # a label is a ground-truth inlier when |T_gt p_src - p_tgt| < this (SC2-PCR, KITTI)

STORE_METADATA_FILE = "_store.json"
EPOCHS_DIR = "_epochs"
EPOCH_DIR = EPOCHS_DIR + "/epoch={epoch}"
CLAIM_FILE = EPOCH_DIR + "/claim.json"
COMMITS_DIR = EPOCH_DIR + "/commits"
COMMIT_FILE = COMMITS_DIR + "/shard={shard:05d}.json"
ATTEMPTS_DIR = EPOCH_DIR + "/attempts"
ATTEMPT_FILE = ATTEMPTS_DIR + "/shard={shard:05d}/attempt={attempt}.json"
MANIFEST_FILE = EPOCH_DIR + "/manifest.json"
DATA_DIR = "teacher={teacher}/epoch={epoch}"
DATA_FILE = DATA_DIR + "/shard={shard:05d}/part-{shard:05d}-{attempt}.parquet"

TIMING_COLUMNS = tuple(f"seconds_{stage}" for stage in STAGES)  # seconds per labeler stage; null when not run
CONFIDENCE_COLUMNS = tuple(f"confidence_{name}" for name in CONFIDENCE_COMPONENTS)  # null when not computed

LABEL_STORE_SCHEMA = pa.schema(
    [
        pa.field("pair_id", pa.string(), nullable=False),  # "<sequence>/<source:06d>-<target:06d>"
        pa.field("sequence", pa.string(), nullable=False),
        pa.field("source", pa.int64(), nullable=False),  # frame number of the source scan
        pa.field("target", pa.int64(), nullable=False),  # frame number of the target scan
        pa.field("source_scan_id", pa.string(), nullable=False),  # "<sequence>/<frame:06d>"
        pa.field("target_scan_id", pa.string(), nullable=False),
        pa.field("source_hash", pa.string(), nullable=False),  # blake2b-128 of the raw point file; "" if unread
        pa.field("target_hash", pa.string(), nullable=False),
        pa.field("teacher_version", pa.string(), nullable=False),
        pa.field("epoch", pa.int32(), nullable=False),
        pa.field("interval", pa.int32(), nullable=False),  # target - source frame number (I)
        pa.field("distance_m", pa.float64()),  # between the two sensor positions; null without poses
        pa.field("status", pa.string(), nullable=False),  # "ok" | "failed"
        pa.field("error", pa.string(), nullable=False),  # why labeling failed; "" when ok
        pa.field("n_labels", pa.int32(), nullable=False),
        pa.field("n_proposals", pa.int32(), nullable=False),
        pa.field("T_target_source", pa.list_(pa.float64()), nullable=False),  # 16 values, row-major 4x4
        pa.field("pose_score", pa.float64(), nullable=False),  # NaN when no pose was estimated
        pa.field("ar_before", pa.float64(), nullable=False),
        pa.field("ar_after", pa.float64(), nullable=False),
        pa.field("satr_iterations", pa.int32(), nullable=False),
        pa.field("gt_inlier_ratio", pa.float64()),  # monitoring only; null without ground truth or labels
        pa.field("confidence", pa.float64(), nullable=False),  # in [0, 1]; 0 when not computable (error says why)
        *(pa.field(name, pa.float64()) for name in CONFIDENCE_COLUMNS),
        pa.field("n_consensus", pa.int32(), nullable=False),
        pa.field("pose_margin", pa.float64()),  # null when no hypotheses were compared
        pa.field("source_index", pa.list_(pa.int32()), nullable=False),  # (M,) raw source point indices
        pa.field("target_index", pa.list_(pa.int32()), nullable=False),  # (M,) raw target point indices
        pa.field("weights", pa.list_(pa.float32()), nullable=False),  # (M,) label confidence
        pa.field("spd_source_index", pa.list_(pa.int32()), nullable=False),  # (S,) SPD targets
        pa.field("spd_target_index", pa.list_(pa.int32()), nullable=False),
        pa.field("spd_weights", pa.list_(pa.float32()), nullable=False),
        *(pa.field(name, pa.float64()) for name in TIMING_COLUMNS),
        pa.field("labeled_at", pa.timestamp("ms", tz="UTC"), nullable=False),
    ],
    metadata={VERSION_METADATA_KEY: str(LABEL_STORE_VERSION).encode()},
)


_CONFIDENCE_FIELDS = {"confidence", *CONFIDENCE_COLUMNS, "n_consensus", "pose_margin"}
LABEL_STORE_SCHEMA_V1 = pa.schema(
    [f for f in LABEL_STORE_SCHEMA if f.name not in _CONFIDENCE_FIELDS], metadata={VERSION_METADATA_KEY: b"1"}
)  # what version-1 files hold


class LabeledPairLike(Protocol):
    """What ``rows_to_table`` reads: ``pipeline.labeler.runner.LabeledPair`` (kept structural: no torch here)."""

    @property
    def pair(self) -> ScanPair: ...
    @property
    def source_hash(self) -> str: ...
    @property
    def target_hash(self) -> str: ...
    @property
    def labels(self) -> PairLabels: ...


def rows_to_table(
    labeled_pairs: Sequence[LabeledPairLike],
    teacher_version: str,
    epoch: int,
    gt_inlier_ratios: Sequence[float | None] | None = None,
    labeled_at: datetime | None = None,
) -> pa.Table:
    """One row per labeled pair, in order, as a table of ``LABEL_STORE_SCHEMA``.

    ``gt_inlier_ratios`` aligns with ``labeled_pairs`` (None entries are nulls; all null when not given).
    """
    n = len(labeled_pairs)
    if gt_inlier_ratios is not None and len(gt_inlier_ratios) != n:
        raise ValueError(f"gt_inlier_ratios has {len(gt_inlier_ratios)} entries for {n} pairs")
    stamp = labeled_at or datetime.now(timezone.utc)
    pairs = [lp.pair for lp in labeled_pairs]
    labels = [lp.labels for lp in labeled_pairs]
    columns: dict[str, Any] = {
        "pair_id": [p.pair_id for p in pairs],
        "sequence": [p.sequence for p in pairs],
        "source": [p.source for p in pairs],
        "target": [p.target for p in pairs],
        "source_scan_id": [f"{p.sequence}/{p.source:06d}" for p in pairs],
        "target_scan_id": [f"{p.sequence}/{p.target:06d}" for p in pairs],
        "source_hash": [lp.source_hash for lp in labeled_pairs],
        "target_hash": [lp.target_hash for lp in labeled_pairs],
        "teacher_version": [teacher_version] * n,
        "epoch": [epoch] * n,
        "interval": [p.target - p.source for p in pairs],
        "distance_m": [p.distance_m for p in pairs],
        "status": [lab.status for lab in labels],
        "error": [lab.error for lab in labels],
        "n_labels": [lab.num_labels for lab in labels],
        "n_proposals": [lab.n_proposals for lab in labels],
        "T_target_source": _list_column([np.asarray(lab.T_target_source, np.float64).ravel() for lab in labels]),
        "pose_score": [lab.pose_score for lab in labels],
        "ar_before": [lab.ar_before for lab in labels],
        "ar_after": [lab.ar_after for lab in labels],
        "satr_iterations": [lab.satr_iterations for lab in labels],
        "gt_inlier_ratio": list(gt_inlier_ratios) if gt_inlier_ratios is not None else [None] * n,
        "confidence": [lab.confidence for lab in labels],
        **{
            column: [lab.component(name) for lab in labels]
            for column, name in zip(CONFIDENCE_COLUMNS, CONFIDENCE_COMPONENTS, strict=True)
        },
        "n_consensus": [lab.n_consensus for lab in labels],
        "pose_margin": [lab.pose_margin if np.isfinite(lab.pose_margin) else None for lab in labels],
        "source_index": _list_column([lab.source_index for lab in labels], np.int32),
        "target_index": _list_column([lab.target_index for lab in labels], np.int32),
        "weights": _list_column([lab.weights for lab in labels], np.float32),
        "spd_source_index": _list_column([lab.spd_source_index for lab in labels], np.int32),
        "spd_target_index": _list_column([lab.spd_target_index for lab in labels], np.int32),
        "spd_weights": _list_column([lab.spd_weights for lab in labels], np.float32),
        **{
            column: [_stage_seconds(lab, stage) for lab in labels]
            for column, stage in zip(TIMING_COLUMNS, STAGES, strict=True)
        },
        "labeled_at": [stamp] * n,
    }
    arrays = [
        col if isinstance(col, pa.Array) else pa.array(col, type=field.type)
        for field, col in ((f, columns[f.name]) for f in LABEL_STORE_SCHEMA)
    ]
    return pa.Table.from_arrays(arrays, schema=LABEL_STORE_SCHEMA)


def table_to_pair_labels(table: pa.Table) -> list[PairLabels]:
    """The rows of a store table as PairLabels, in row order (timings come back in ``STAGES`` order)."""
    version = check_table_version(table.schema)
    expected = LABEL_STORE_SCHEMA if version == LABEL_STORE_VERSION else LABEL_STORE_SCHEMA_V1
    missing = [f.name for f in expected if f.name not in table.column_names]
    if missing:
        raise ValueError(f"not a label-store table: missing columns {missing}")
    data = {name: table.column(name) for name in table.column_names}
    confidence = _confidence_columns(data, table.num_rows)

    def lists(name: str, dtype: type) -> list[np.ndarray]:
        return [np.asarray(v if v is not None else [], dtype=dtype) for v in data[name].to_pylist()]

    status = data["status"].to_pylist()
    error = data["error"].to_pylist()
    poses = lists("T_target_source", np.float64)
    src, tgt, w = lists("source_index", np.int32), lists("target_index", np.int32), lists("weights", np.float32)
    spd_s, spd_t = lists("spd_source_index", np.int32), lists("spd_target_index", np.int32)
    spd_w = lists("spd_weights", np.float32)
    scalars = {k: data[k].to_pylist() for k in ("pose_score", "ar_before", "ar_after", "satr_iterations")}
    n_proposals = data["n_proposals"].to_pylist()
    seconds = {stage: data[col].to_pylist() for col, stage in zip(TIMING_COLUMNS, STAGES, strict=True)}
    out = []
    for i in range(table.num_rows):
        out.append(
            PairLabels(
                status=status[i],
                error=error[i],
                source_index=src[i],
                target_index=tgt[i],
                weights=w[i],
                T_target_source=poses[i].reshape(4, 4),
                pose_score=scalars["pose_score"][i],
                spd_source_index=spd_s[i],
                spd_target_index=spd_t[i],
                spd_weights=spd_w[i],
                n_proposals=n_proposals[i],
                ar_before=scalars["ar_before"][i],
                ar_after=scalars["ar_after"][i],
                satr_iterations=scalars["satr_iterations"][i],
                timings=tuple((stage, s[i]) for stage, s in seconds.items() if s[i] is not None),
                **confidence[i],
            )
        )
    return out


def _confidence_columns(data: dict[str, Any], n: int) -> list[dict[str, Any]]:
    """Per row, the PairLabels fields of the confidence columns (version 1: none, confidence 0)."""
    if "confidence" not in data:
        return [{} for _ in range(n)]
    values = data["confidence"].to_pylist()
    components = {
        name: data[col].to_pylist() for col, name in zip(CONFIDENCE_COLUMNS, CONFIDENCE_COMPONENTS, strict=True)
    }
    consensus, margin = data["n_consensus"].to_pylist(), data["pose_margin"].to_pylist()
    return [
        {
            "confidence": values[i],
            "confidence_components": tuple((k, v[i]) for k, v in components.items() if v[i] is not None),
            "n_consensus": consensus[i],
            "pose_margin": margin[i] if margin[i] is not None else float("nan"),
        }
        for i in range(n)
    ]


def check_table_version(schema: pa.Schema) -> int:
    """The label-store version of an Arrow schema; refuses one this code does not read (or none)."""
    version = (schema.metadata or {}).get(VERSION_METADATA_KEY)
    if version is None:
        raise StoreVersionError(f"not a label-store table: no {VERSION_METADATA_KEY.decode()} in its metadata")
    check_version(int(version), "table")
    return int(version)


def check_version(version: object, what: str) -> None:
    if version not in READABLE_VERSIONS:
        raise StoreVersionError(
            f"{what} has label-store schema version {version!r}; this code reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))} only (upgrade the package or migrate the store)"
        )


class StoreVersionError(ValueError):
    """A store, record or file of a schema version this code does not read."""


def _list_column(values: Sequence[np.ndarray], dtype: type = np.float64) -> pa.ListArray:
    """A list<dtype> column from per-row arrays without a Python loop over the elements."""
    lengths = np.fromiter((len(v) for v in values), dtype=np.int64, count=len(values))
    offsets = np.zeros(len(values) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    flat = np.concatenate([np.asarray(v, dtype) for v in values]) if values else np.zeros(0, dtype)
    return pa.ListArray.from_arrays(pa.array(offsets, pa.int32()), pa.array(flat.astype(dtype, copy=False)))


def _stage_seconds(labels: PairLabels, stage: str) -> float | None:
    return labels.seconds(stage) if any(name == stage for name, _ in labels.timings) else None


# Control records (JSON). Every one carries its schema version; readers check it before validating the rest.


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    schema_version: int = LABEL_STORE_VERSION


class StoreMetadata(_Record):
    format: str = STORE_FORMAT
    created_at: str = Field(default_factory=lambda: utc_now())


class EpochClaim(_Record):
    """Who owns a store epoch: created once by the first job on it; later jobs must match it."""

    epoch: int
    teacher_version: str
    plan_fingerprint: str  # hash of (dataset, pair ids, shard size, teacher, segmenter, labeler + options)
    job_id: str
    created_at: str = Field(default_factory=lambda: utc_now())


class CommitRecord(_Record):
    """A committed shard: the one data file that counts for it (first writer wins)."""

    epoch: int
    shard: int
    attempt: int
    file: str  # data file, relative to the store root
    rows: int
    row_groups: int
    n_ok: int
    n_failed: int
    n_labels: int
    bytes: int
    job_id: str
    worker: str = ""  # node / actor that wrote it
    labeling_seconds: float = 0.0  # time inside the actor: read, describe, label, write
    committed_at: str = Field(default_factory=lambda: utc_now())


class AttemptRecord(_Record):
    epoch: int
    shard: int
    attempt: int
    job_id: str
    worker: str = ""
    started_at: str = Field(default_factory=lambda: utc_now())


class ManifestFile(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    path: str  # relative to the store root
    shard: int
    rows: int
    row_groups: int
    n_ok: int
    n_failed: int
    n_labels: int
    bytes: int
    # the shards a compacted file holds (``workers.compaction``); empty for a shard's own file (``shard``)
    shards: tuple[int, ...] = ()


class EpochManifest(_Record):
    """The files that make up a store epoch; readers see an epoch only through this."""

    format: str = STORE_FORMAT
    epoch: int
    teacher_version: str
    job_id: str
    plan_fingerprint: str
    created_at: str = Field(default_factory=lambda: utc_now())
    complete: bool  # every planned shard committed (else ``failed_shards`` says which are missing and why)
    shards_planned: int
    files: tuple[ManifestFile, ...]
    failed_shards: dict[int, str] = Field(default_factory=dict)
    rows: int
    n_ok: int
    n_failed: int
    n_labels: int
    bytes: int
    row_group_size: int = ROW_GROUP_SIZE
    gt_inlier_threshold_m: float = GT_INLIER_THRESHOLD_M
    job_spec: dict[str, Any] = Field(default_factory=dict)  # the JobSpec that produced the epoch
    compacted_at: str | None = None  # when the shard files were compacted into ``files`` (None: never)
    retired_files: tuple[str, ...] = ()  # shard files replaced by compaction, removed after a grace period


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")
