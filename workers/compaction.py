"""Compaction of a committed epoch: its many small shard files rewritten as a few large ones, for fast readers.

A job writes one Parquet file per shard; a million pairs in shards of a thousand is a thousand files, and
DuckDB pays per file on every connect and scan. ``compact_epoch`` rewrites an epoch's rows, in shard order and
with the store's row-group size, into files of at most ``max_file_bytes`` (and ``max_file_rows``) under
``teacher=<v>/epoch=E/compacted-<token>/``, then replaces the manifest with one that lists the new files. The
manifest is the only thing readers list and its replacement is atomic (tmp + replace on a local store, one PUT
on a bucket), so a reader sees the old files or the new ones, never both and never neither.

The replaced shard files stay on disk, listed as the manifest's ``retired_files``, so that a reader that
listed the old manifest just before (a DuckDB view, a trainer's units) can finish; ``remove_retired`` deletes
them once ``grace_s`` has passed since the compaction. The commit records keep naming the shard files: a job
rerun on the epoch finds every shard committed and keeps the compacted manifest (``LabelStore.write_manifest``).
"""

from __future__ import annotations

import logging
import time
import uuid
from dataclasses import dataclass
from datetime import datetime

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import objstore
from schemas.label_store import (
    COMPRESSION,
    DATA_DIR,
    MANIFEST_FILE,
    ROW_GROUP_SIZE,
    ManifestFile,
    utc_now,
)
from workers.store import LabelStore, StoreError, _dump

log = logging.getLogger(__name__)

MAX_FILE_BYTES = 256 * 2**20  # a compacted file is cut once its shards' bytes reach this
MAX_FILE_ROWS = 1_000_000
DEFAULT_GRACE_S = 3600.0  # retired shard files are kept this long after compaction


@dataclass(frozen=True)
class CompactionResult:
    epoch: int
    files_before: int
    files_after: int
    rows: int
    bytes_after: int
    seconds: float


def compact_epoch(
    store: LabelStore, epoch: int, max_file_bytes: int = MAX_FILE_BYTES, max_file_rows: int = MAX_FILE_ROWS
) -> CompactionResult:
    """Rewrite a committed, complete epoch's files into few large ones and publish them in a new manifest.

    An epoch that is already compacted into one file per size limit is left as it is. Refuses an epoch that
    is incomplete (a rerun of its job would add shards) with StoreError.
    """
    start = time.perf_counter()
    manifest = store.epoch(epoch).manifest
    if not manifest.complete:
        raise StoreError(
            f"{store.uri}: epoch {epoch} is not complete ({len(manifest.failed_shards)} failed shards): "
            "rerun its job before compacting it"
        )
    groups = _groups(manifest.files, max_file_bytes, max_file_rows)
    if len(groups) >= len(manifest.files):
        return CompactionResult(epoch, len(manifest.files), len(manifest.files), manifest.rows, manifest.bytes, 0.0)
    folder = f"{DATA_DIR.format(teacher=manifest.teacher_version, epoch=epoch)}/compacted-{uuid.uuid4().hex[:12]}"
    files = tuple(_write_group(store, f"{folder}/part-{k:05d}.parquet", group) for k, group in enumerate(groups))
    compacted = manifest.model_copy(
        update={
            "files": files,
            "bytes": sum(f.bytes for f in files),
            "compacted_at": utc_now(),
            "retired_files": tuple(sorted({*manifest.retired_files, *(f.path for f in manifest.files)})),
        }
    )
    store._write_file(MANIFEST_FILE.format(epoch=epoch), _dump(compacted))  # the switch: atomic
    seconds = time.perf_counter() - start
    log.info("store %s epoch %d: %d files compacted into %d", store.uri, epoch, len(manifest.files), len(files))
    return CompactionResult(epoch, len(manifest.files), len(files), compacted.rows, compacted.bytes, seconds)


def remove_retired(store: LabelStore, epoch: int, grace_s: float = DEFAULT_GRACE_S) -> list[str]:
    """Delete the epoch's retired shard files once ``grace_s`` has passed since its compaction; the files removed."""
    manifest = store.epoch(epoch).manifest
    if not manifest.retired_files or manifest.compacted_at is None:
        return []
    age_s = (datetime.fromisoformat(utc_now()) - datetime.fromisoformat(manifest.compacted_at)).total_seconds()
    if age_s < grace_s:
        return []
    listed = {f.path for f in manifest.files}
    removed = [rel for rel in manifest.retired_files if rel not in listed]
    for rel in removed:
        try:
            objstore.delete(store.location(rel))
        except FileNotFoundError:
            pass
    store._write_file(MANIFEST_FILE.format(epoch=epoch), _dump(manifest.model_copy(update={"retired_files": ()})))
    return removed


def _groups(files: tuple[ManifestFile, ...], max_file_bytes: int, max_file_rows: int) -> list[list[ManifestFile]]:
    """Consecutive runs of the manifest's files, each within the size limits (a file over them alone)."""
    groups: list[list[ManifestFile]] = []
    size = rows = 0
    for f in files:
        if groups and size + f.bytes <= max_file_bytes and rows + f.rows <= max_file_rows:
            groups[-1].append(f)
            size, rows = size + f.bytes, rows + f.rows
        else:
            groups.append([f])
            size, rows = f.bytes, f.rows
    return groups


def _write_group(store: LabelStore, rel: str, group: list[ManifestFile]) -> ManifestFile:
    """One compacted file of a run of shard files (their rows in order, row groups of ROW_GROUP_SIZE rows)."""
    tables = [pq.read_table(pa.BufferReader(objstore.read_bytes(store.location(f.path)))) for f in group]
    table = pa.concat_tables(tables, promote_options="default")
    buffer = pa.BufferOutputStream()
    pq.write_table(table, buffer, row_group_size=ROW_GROUP_SIZE, compression=COMPRESSION)
    data = buffer.getvalue().to_pybytes()
    store._write_file(rel, data)
    shards = tuple(s for f in group for s in (f.shards or (f.shard,)))
    return ManifestFile(
        path=rel,
        shard=shards[0],
        rows=sum(f.rows for f in group),
        row_groups=pq.ParquetFile(pa.BufferReader(data)).metadata.num_row_groups,
        n_ok=sum(f.n_ok for f in group),
        n_failed=sum(f.n_failed for f in group),
        n_labels=sum(f.n_labels for f in group),
        bytes=len(data),
        shards=shards,
    )


__all__ = ["CompactionResult", "compact_epoch", "remove_retired"]
