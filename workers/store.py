"""The label store: immutable Parquet shards, create-if-absent commit records, one manifest per epoch.

Write path (an actor labeling shard S of epoch E, attempt A):

1. ``record_attempt``: an attempt marker (audit: how often a shard was labeled);
2. ``write_shard``: if S already has a commit record, do nothing; else write the Parquet file under a temporary
   name, move it to ``teacher=<v>/epoch=E/shard=S/part-S-A.parquet``, then create the commit record through
   the ``CommitLog``. The first record wins; a writer that loses removes its own file.

Read path: an epoch exists for readers once ``write_manifest`` has written its manifest (atomically, after
every shard committed or failed); readers list manifest files only, so stray files of crashed or losing
attempts are never read. The store lives at a local path, ``file://`` or a bucket URI (``s3://bucket/labels``):
files are written and read through ``pipeline.objstore`` (an atomic write is tmp + replace locally, one PUT on a
bucket, where no rename is needed), the commit step through a ``CommitLog`` (``os.link`` locally, a conditional
PUT ``If-None-Match: *`` on S3), and Parquet datasets and DuckDB scans through a pyarrow filesystem of the URI.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import PurePosixPath
from typing import Any, NamedTuple, TypeVar

import duckdb
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq
from pydantic import BaseModel, ValidationError

from pipeline import objstore
from schemas.label_store import (
    ATTEMPT_FILE,
    ATTEMPTS_DIR,
    CLAIM_FILE,
    COMMIT_FILE,
    COMMITS_DIR,
    COMPRESSION,
    DATA_DIR,
    DATA_FILE,
    EPOCHS_DIR,
    LABEL_STORE_SCHEMA,
    MANIFEST_FILE,
    ROW_GROUP_SIZE,
    STORE_FORMAT,
    STORE_METADATA_FILE,
    AttemptRecord,
    CommitRecord,
    EpochClaim,
    EpochManifest,
    ManifestFile,
    StoreMetadata,
    StoreVersionError,
    check_table_version,
    check_version,
)
from workers.commit import CommitLog, ObjectCommitLog

R = TypeVar("R", bound=BaseModel)


_DUCKDB_TYPES = {"double": "DOUBLE", "int32": "INTEGER"}  # of the columns version-1 files lack


class StoreError(ValueError):
    """A label store that cannot be opened, read or written as asked; the message says why."""


class StoreNotFoundError(StoreError):
    pass


class StoreConflictError(StoreError):
    """A second job on an epoch that belongs to another teacher or another plan."""


class StoreUnit(NamedTuple):
    """One unit of trainer work: a row group of a manifest-listed file (path relative to the store root)."""

    file: str
    row_group: int


@dataclass(frozen=True)
class CommitOutcome:
    record: CommitRecord  # the record that counts for the shard (this writer's, or the earlier winner's)
    won: bool  # whether this call's file is the committed one


def open_store(uri: str, create: bool = False, commit_log: CommitLog | None = None) -> LabelStore:
    """Open the label store at a path or URI (``/data/labels``, ``file:///...``, ``s3://bucket/labels``).

    ``create`` writes the store metadata when absent (writers); readers get StoreNotFoundError instead.
    ``commit_log`` defaults to ``ObjectCommitLog`` below the store's root.
    """
    try:
        uri = objstore.normalize(uri)
        store = LabelStore(uri, commit_log or ObjectCommitLog(uri))
        store._open(create)
    except (FileNotFoundError, objstore.ObjectIOError) as error:
        raise StoreError(f"cannot open label store {uri!r}: {error}") from None
    return store


class LabelStore:
    """A label store at ``uri``: epochs of pair rows, each visible once its manifest is written."""

    def __init__(self, uri: str, commit_log: CommitLog) -> None:
        self.uri, self.commit_log = uri, commit_log
        self.fs, self.root = objstore.arrow_filesystem(uri)  # for Parquet datasets and DuckDB scans
        self.metadata = StoreMetadata()

    # ---- reading -------------------------------------------------------------------------------------------

    def epochs(self) -> list[int]:
        """Epochs that have a manifest (the only ones readers see), ascending."""
        try:
            _, folders = objstore.list_dir(self.location(EPOCHS_DIR))
        except FileNotFoundError:
            return []
        found = []
        for name in folders:
            if name.startswith("epoch=") and name[6:].isdigit():
                epoch = int(name[6:])
                if objstore.exists(self.location(MANIFEST_FILE.format(epoch=epoch))):
                    found.append(epoch)
        return sorted(found)

    def epoch(self, epoch: int) -> StoreEpoch:
        """A committed epoch; StoreError when it has no manifest (not written, or still being labeled)."""
        manifest = self._read_record(MANIFEST_FILE.format(epoch=epoch), EpochManifest)
        if manifest is None:
            raise StoreError(
                f"{self.uri}: epoch {epoch} has no manifest (not committed yet); committed epochs: {self.epochs()}"
            )
        return StoreEpoch(self, manifest)

    def connect(self, duckdb_path: str | None = None) -> duckdb.DuckDBPyConnection:
        """A DuckDB connection with temporary views ``pairs`` (rows of every committed epoch) and ``epochs``.

        ``SELECT count(*) FROM pairs WHERE epoch = 3 AND status = 'ok'``. The views list manifest files only,
        as of this call: reconnect to see epochs committed later.
        """
        con = duckdb.connect(duckdb_path or ":memory:")
        epochs = [self.epoch(e) for e in self.epochs()]
        files = [self.path(f.path) for e in epochs for f in e.manifest.files]
        if files and not objstore.is_remote(self.uri):
            listed = ", ".join("'" + f.replace("'", "''") + "'" for f in files)
            files_sql = f"read_parquet([{listed}], union_by_name = true)"
            present = {row[0] for row in con.execute(f"DESCRIBE SELECT * FROM {files_sql}").fetchall()}
            # version-1 files lack the confidence columns: nulls, as the Arrow path below gives
            nulls = "".join(
                f", NULL::{_DUCKDB_TYPES[str(f.type)]} AS {f.name}" for f in LABEL_STORE_SCHEMA if f.name not in present
            )
            con.execute(f"CREATE OR REPLACE TEMP VIEW pairs AS SELECT *{nulls} FROM {files_sql}")
        else:  # other filesystems (and the empty store) through Arrow, scanned lazily by DuckDB
            con.register("_caesar_pairs", self._dataset(files))
            con.execute("CREATE OR REPLACE TEMP VIEW pairs AS SELECT * FROM _caesar_pairs")
        con.register("_caesar_epochs", _epoch_summary([e.manifest for e in epochs]))
        con.execute("CREATE OR REPLACE TEMP VIEW epochs AS SELECT * FROM _caesar_epochs")
        return con

    # ---- writing (actors and the driver) ------------------------------------------------------------------

    def claim_epoch(self, epoch: int, teacher_version: str, plan_fingerprint: str, job_id: str) -> EpochClaim:
        """Own ``epoch`` for this teacher and plan, or join the job that owns it with the same ones.

        Raises StoreConflictError when the epoch belongs to another teacher version or another plan.
        """
        claim = EpochClaim(
            epoch=epoch, teacher_version=teacher_version, plan_fingerprint=plan_fingerprint, job_id=job_id
        )
        key = CLAIM_FILE.format(epoch=epoch)
        if self.commit_log.create(key, _dump(claim)):
            return claim
        existing = self._read_record(key, EpochClaim)
        if existing is None:
            raise StoreError(f"{self.uri}: {key} exists but cannot be read")
        if existing.teacher_version != teacher_version:
            raise StoreConflictError(
                f"{self.uri}: epoch {epoch} is labeled by teacher {existing.teacher_version!r} (job "
                f"{existing.job_id}); this job's teacher is {teacher_version!r}: use another epoch or store"
            )
        if existing.plan_fingerprint != plan_fingerprint:
            raise StoreConflictError(
                f"{self.uri}: epoch {epoch} belongs to job {existing.job_id} with other pairs, shard size, labeler "
                f"or segmenter (plan {existing.plan_fingerprint}, this job's {plan_fingerprint}): use another epoch"
            )
        return existing

    def claim(self, epoch: int) -> EpochClaim | None:
        return self._read_record(CLAIM_FILE.format(epoch=epoch), EpochClaim)

    def record_attempt(self, epoch: int, shard: int, attempt: int, job_id: str, worker: str = "") -> bool:
        """Mark the start of labeling attempt ``attempt`` of a shard; False when that attempt was marked before."""
        record = AttemptRecord(epoch=epoch, shard=shard, attempt=attempt, job_id=job_id, worker=worker)
        return self.commit_log.create(ATTEMPT_FILE.format(epoch=epoch, shard=shard, attempt=attempt), _dump(record))

    def attempts(self, epoch: int) -> dict[int, list[int]]:
        """Attempt numbers marked per shard (every labeling call of the shard, in any run of the job)."""
        out: dict[int, list[int]] = {}
        for key in self.commit_log.list(ATTEMPTS_DIR.format(epoch=epoch)):
            parts = PurePosixPath(key).parts
            shard, attempt = int(parts[-2].removeprefix("shard=")), int(parts[-1][8:].removesuffix(".json"))
            out.setdefault(shard, []).append(attempt)
        return {s: sorted(a) for s, a in sorted(out.items())}

    def commit_record(self, epoch: int, shard: int) -> CommitRecord | None:
        return self._read_record(COMMIT_FILE.format(epoch=epoch, shard=shard), CommitRecord)

    def commit_records(self, epoch: int) -> dict[int, CommitRecord]:
        """The committed shards of an epoch (whether or not it has a manifest yet)."""
        records = {}
        for key in self.commit_log.list(COMMITS_DIR.format(epoch=epoch)):
            record = self._read_record(key, CommitRecord)
            if record is not None:
                records[record.shard] = record
        return dict(sorted(records.items()))

    def write_shard(
        self,
        table: pa.Table,
        epoch: int,
        teacher_version: str,
        shard: int,
        attempt: int,
        job_id: str,
        worker: str = "",
        labeling_seconds: float = 0.0,
    ) -> CommitOutcome:
        """Write one shard's rows and commit them; a shard that already has a record is left as it is."""
        existing = self.commit_record(epoch, shard)
        if existing is not None:
            return CommitOutcome(existing, won=False)
        check_table_version(table.schema)
        rel = DATA_FILE.format(teacher=teacher_version, epoch=epoch, shard=shard, attempt=attempt)
        buffer = pa.BufferOutputStream()
        pq.write_table(table, buffer, row_group_size=ROW_GROUP_SIZE, compression=COMPRESSION)
        data = buffer.getvalue().to_pybytes()
        self._write_file(rel, data)
        size = len(data)
        row_groups = pq.ParquetFile(pa.BufferReader(data)).metadata.num_row_groups
        status = table.column("status").to_pylist()
        record = CommitRecord(
            epoch=epoch,
            shard=shard,
            attempt=attempt,
            file=rel,
            rows=table.num_rows,
            row_groups=row_groups,
            n_ok=status.count("ok"),
            n_failed=status.count("failed"),
            n_labels=int(pc.sum(table.column("n_labels")).as_py() or 0),
            bytes=size,
            job_id=job_id,
            worker=worker,
            labeling_seconds=labeling_seconds,
        )
        key = COMMIT_FILE.format(epoch=epoch, shard=shard)
        if self.commit_log.create(key, _dump(record)):
            return CommitOutcome(record, won=True)
        winner = self._read_record(key, CommitRecord)
        if winner is None:
            raise StoreError(f"{self.uri}: commit record of epoch {epoch} shard {shard} exists but cannot be read")
        if winner.file != rel:
            objstore.delete(self.location(rel))  # lost the race: this file is never listed, remove it now
        return CommitOutcome(winner, won=False)

    def write_manifest(
        self,
        epoch: int,
        shards_planned: int,
        failed_shards: dict[int, str] | None = None,
        job_spec: dict[str, Any] | None = None,
    ) -> EpochManifest:
        """Publish the epoch: the committed shards' files (tmp + replace); call after every shard is settled."""
        claim = self.claim(epoch)
        if claim is None:
            raise StoreError(f"{self.uri}: epoch {epoch} was never claimed by a job; nothing to publish")
        records = self.commit_records(epoch)
        failed = {s: r for s, r in (failed_shards or {}).items() if s not in records}
        current = self._read_record(MANIFEST_FILE.format(epoch=epoch), EpochManifest)
        if current is not None and current.compacted_at is not None and not failed:
            covered = {s for f in current.files for s in (f.shards or (f.shard,))}
            if covered == set(records) and current.shards_planned == shards_planned:
                return current  # a compacted epoch whose shards are all still there: already published
        files = tuple(
            ManifestFile(
                path=r.file,
                shard=r.shard,
                rows=r.rows,
                row_groups=r.row_groups,
                n_ok=r.n_ok,
                n_failed=r.n_failed,
                n_labels=r.n_labels,
                bytes=r.bytes,
            )
            for r in records.values()
        )
        manifest = EpochManifest(
            epoch=epoch,
            teacher_version=claim.teacher_version,
            job_id=claim.job_id,
            plan_fingerprint=claim.plan_fingerprint,
            complete=len(records) == shards_planned and not failed,
            shards_planned=shards_planned,
            files=files,
            failed_shards=failed,
            rows=sum(f.rows for f in files),
            n_ok=sum(f.n_ok for f in files),
            n_failed=sum(f.n_failed for f in files),
            n_labels=sum(f.n_labels for f in files),
            bytes=sum(f.bytes for f in files),
            job_spec=job_spec or {},
        )
        self._write_file(MANIFEST_FILE.format(epoch=epoch), _dump(manifest))
        return manifest

    def collect_garbage(self, epoch: int) -> list[str]:
        """Remove data files of an epoch that no commit record names (crashed or losing attempts).

        Only safe when no writer of the epoch is running (the driver calls it after its actors are gone).
        """
        claim = self.claim(epoch)
        if claim is None:
            return []
        manifest = self._read_record(MANIFEST_FILE.format(epoch=epoch), EpochManifest)
        keep: set[str] = set()
        if manifest is not None:  # compacted files, and retired shard files until remove_retired
            keep = {f.path for f in manifest.files} | set(manifest.retired_files)
        if manifest is None or not manifest.complete:
            # a complete manifest lists every shard's committed file already (every shard has its one record)
            keep |= {r.file for r in self.commit_records(epoch).values()}
        data_dir = DATA_DIR.format(teacher=claim.teacher_version, epoch=epoch)
        removed = []
        for rel in (f"{data_dir}/{f}" for f in objstore.list_files(self.location(data_dir))):
            if rel not in keep:
                objstore.delete(self.location(rel))
                removed.append(rel)
        return removed

    # ---- helpers -------------------------------------------------------------------------------------------

    def path(self, rel: str) -> str:
        """The path of a store-relative path on ``self.fs`` (the pyarrow filesystem)."""
        return f"{self.root}/{rel}"

    def location(self, rel: str) -> str:
        """The local path or bucket URI of a store-relative path (for ``pipeline.objstore``)."""
        return objstore.join(self.uri, rel)

    def _dataset(self, files: list[str]) -> ds.Dataset:
        return ds.dataset(files, schema=LABEL_STORE_SCHEMA, format="parquet", filesystem=self.fs)

    def _open(self, create: bool) -> None:
        metadata = self._read_record(STORE_METADATA_FILE, StoreMetadata)
        if metadata is None:
            if not create:
                raise StoreNotFoundError(f"{self.uri}: not a label store (no {STORE_METADATA_FILE})")
            self.commit_log.create(STORE_METADATA_FILE, _dump(StoreMetadata()))
            metadata = self._read_record(STORE_METADATA_FILE, StoreMetadata)
            assert metadata is not None
        if metadata.format != STORE_FORMAT:
            raise StoreError(f"{self.uri}: {STORE_METADATA_FILE} says format {metadata.format!r}, not {STORE_FORMAT}")
        self.metadata = metadata

    def _write_file(self, rel: str, data: bytes) -> None:
        """Write a whole file atomically (tmp + replace locally, one PUT on a bucket)."""
        objstore.write_bytes(self.location(rel), data)

    def _read_record(self, rel: str, model: type[R]) -> R | None:
        """A JSON control record, version-checked; None when absent."""
        try:
            data = objstore.read_bytes(self.location(rel))
        except FileNotFoundError:
            return None
        try:
            raw = json.loads(data)
        except json.JSONDecodeError as error:
            raise StoreError(f"{self.uri}/{rel}: not valid JSON ({error})") from None
        check_version(raw.get("schema_version") if isinstance(raw, dict) else None, f"{self.uri}/{rel}")
        try:
            return model.model_validate(raw)
        except ValidationError as error:
            raise StoreError(f"{self.uri}/{rel}: not a valid {model.__name__}: {error}") from None


class StoreEpoch:
    """A committed epoch of a store: its manifest and its rows."""

    def __init__(self, store: LabelStore, manifest: EpochManifest) -> None:
        self.store, self.manifest = store, manifest

    @property
    def epoch(self) -> int:
        return self.manifest.epoch

    @property
    def files(self) -> list[str]:
        """Manifest-listed data files, relative to the store root, in shard order."""
        return [f.path for f in self.manifest.files]

    def dataset(self) -> ds.Dataset:
        """A pyarrow dataset over the manifest-listed files only."""
        return self.store._dataset([self.store.path(f) for f in self.files])

    def read(self, columns: list[str] | None = None) -> pa.Table:
        return self.dataset().to_table(columns=columns)

    def units(self) -> list[StoreUnit]:
        """(file, row group) units of the epoch in shard order: what a trainer permutes and splits."""
        return [StoreUnit(f.path, g) for f in self.manifest.files for g in range(f.row_groups)]

    def read_unit(self, unit: StoreUnit | tuple[str, int], columns: list[str] | None = None) -> pa.Table:
        """The rows of one unit (a StoreUnit or a plain (file, row group) pair, as a resumed trainer holds them);
        refuses a file of another schema version."""
        unit = StoreUnit(*unit)
        # retired files: the shard files a compaction replaced, still readable by a reader that listed them
        if unit.file not in {f.path for f in self.manifest.files} | set(self.manifest.retired_files):
            raise StoreError(f"{unit.file} is not listed in the manifest of epoch {self.epoch}")
        data = objstore.read_bytes(self.store.location(unit.file))  # shard files are small: one GET, retried
        parquet = pq.ParquetFile(pa.BufferReader(data))
        check_table_version(parquet.schema_arrow)
        return parquet.read_row_group(unit.row_group, columns=columns)


def store_bytes_per_correspondence(store: LabelStore, epoch: int | None = None) -> float:
    """Bytes on disk per label (correspondence) over one committed epoch, or all of them.

    All bytes of the data files count (identifiers, scalars, SPD targets too), divided by ``n_labels``.
    """
    epochs = [epoch] if epoch is not None else store.epochs()
    manifests = [store.epoch(e).manifest for e in epochs]
    labels = sum(m.n_labels for m in manifests)
    if labels == 0:
        raise StoreError(f"{store.uri}: no labels in epochs {epochs}")
    return sum(m.bytes for m in manifests) / labels


def _epoch_summary(manifests: list[EpochManifest]) -> pa.Table:
    """One row per committed epoch: the manifest's scalars, with the file and failed-shard counts."""
    rows = []
    for m in manifests:
        row = m.model_dump(exclude={"files", "failed_shards", "job_spec"})
        rows.append(row | {"n_files": len(m.files), "n_failed_shards": len(m.failed_shards)})
    return pa.Table.from_pylist(rows) if rows else pa.table({"epoch": pa.array([], pa.int64())})


def _dump(record: BaseModel) -> bytes:
    return json.dumps(record.model_dump(mode="json"), indent=1, sort_keys=True).encode()


__all__ = [
    "CommitLog",
    "CommitOutcome",
    "LabelStore",
    "ObjectCommitLog",
    "StoreConflictError",
    "StoreEpoch",
    "StoreError",
    "StoreNotFoundError",
    "StoreUnit",
    "StoreVersionError",
    "open_store",
    "store_bytes_per_correspondence",
]
