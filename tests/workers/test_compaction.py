"""Compaction of a committed epoch: the same answers from fewer files, the manifest switch, retired files.

Runs on a local folder and on a bucket of the test S3 server (the ``root`` fixture of test_label_store).
"""

from __future__ import annotations

from pathlib import Path

import duckdb
import pyarrow as pa
import pytest

from pipeline import objstore
from schemas.label_store import ROW_GROUP_SIZE
from service.stores import _compute
from tests.workers.test_label_store import root, shard_table, store  # noqa: F401 (fixtures)
from workers.compaction import compact_epoch, remove_retired
from workers.store import LabelStore, StoreError, open_store

SHARDS, PAIRS_PER_SHARD = 12, 23  # row groups end inside shards, so compaction re-cuts them


def fill(store: LabelStore, shards: int = SHARDS) -> None:  # noqa: F811
    for shard in range(shards):
        store.write_shard(shard_table(100 * shard, PAIRS_PER_SHARD), 0, "t0", shard, 0, "job-1")
    store.write_manifest(0, shards_planned=shards)


def answers(con: duckdb.DuckDBPyConnection) -> list[object]:
    queries = [
        "SELECT status, count(*) FROM pairs GROUP BY ALL ORDER BY ALL",
        "SELECT pair_id, n_labels, confidence, gt_inlier_ratio, error FROM pairs ORDER BY pair_id",
        "SELECT sum(list_sum(weights)), sum(n_labels) FROM pairs WHERE status = 'ok'",
        "SELECT epoch, rows, n_ok, n_failed, n_labels FROM epochs",
    ]
    return [con.execute(q).fetchall() for q in queries]


def unit_rows(store: LabelStore) -> list[tuple[str, int]]:  # noqa: F811
    epoch = store.epoch(0)
    tables = [epoch.read_unit(u, columns=["pair_id", "n_labels"]) for u in epoch.units()]
    table = pa.concat_tables(tables)
    return sorted(zip(table.column("pair_id").to_pylist(), table.column("n_labels").to_pylist(), strict=True))


def test_compaction_keeps_every_answer_with_fewer_files(store: LabelStore, tmp_path: Path) -> None:  # noqa: F811
    fill(store)
    db_file = str(tmp_path / "before.duckdb")  # a real DuckDB file, as a user's notebook would keep
    before, stats_before, units_before = answers(store.connect(db_file)), _compute(store, "s", 0, 100), unit_rows(store)
    old_files = store.epoch(0).files

    result = compact_epoch(store, 0, max_file_bytes=4 * store.epoch(0).manifest.bytes // SHARDS)
    manifest = store.epoch(0).manifest
    assert (result.files_before, result.files_after) == (SHARDS, len(manifest.files)) and 1 < result.files_after < 5
    assert sorted(s for f in manifest.files for s in f.shards) == list(range(SHARDS))
    assert manifest.rows == SHARDS * PAIRS_PER_SHARD == sum(f.rows for f in manifest.files)
    assert all(f.row_groups == -(-f.rows // ROW_GROUP_SIZE) for f in manifest.files)
    assert set(manifest.retired_files) == set(old_files) and not set(old_files) & set(store.epoch(0).files)

    assert answers(store.connect(str(tmp_path / "after.duckdb"))) == before
    assert _compute(store, "s", 0, 100) == stats_before.model_copy(update={"bytes": manifest.bytes})
    assert unit_rows(store) == units_before  # the trainer's reads: every row once, through the manifest


def test_a_reader_that_listed_the_old_files_finishes_until_they_are_retired(store: LabelStore) -> None:  # noqa: F811
    fill(store)
    early = store.connect()  # lists the shard files
    old_epoch = store.epoch(0)
    [(count,)] = early.execute("SELECT count(*) FROM pairs").fetchall()
    compact_epoch(store, 0)
    assert early.execute("SELECT count(*) FROM pairs").fetchall() == [(count,)]  # old files still there
    assert len(old_epoch.read_unit(old_epoch.units()[0])) > 0  # a trainer's unit of the old manifest

    assert remove_retired(store, 0, grace_s=3600) == []  # within the grace period: kept
    removed = remove_retired(store, 0, grace_s=0)
    assert sorted(removed) == sorted(old_epoch.files) and not store.epoch(0).manifest.retired_files
    assert not any(objstore.exists(store.location(f)) for f in old_epoch.files)
    assert store.connect().execute("SELECT count(*) FROM pairs").fetchall() == [(count,)]


def test_a_job_rerun_keeps_the_compacted_epoch(store: LabelStore) -> None:  # noqa: F811
    fill(store)
    compact_epoch(store, 0)
    compacted = store.epoch(0).manifest
    # what the driver does when a job reruns on a finished epoch: publish from the commit records, collect garbage
    assert store.write_manifest(0, shards_planned=SHARDS) == compacted
    stray = "teacher=t0/epoch=0/shard=00003/part-00003-7.parquet"  # a losing attempt's file
    objstore.write_bytes(store.location(stray), b"not listed anywhere")
    assert store.collect_garbage(0) == [stray]
    assert store.epoch(0).manifest == compacted
    assert all(objstore.exists(store.location(f)) for f in (*compacted.retired_files, *store.epoch(0).files))
    again = compact_epoch(store, 0)  # already compacted: nothing to do
    assert again.files_before == again.files_after and store.epoch(0).manifest == compacted


def test_an_incomplete_epoch_is_refused(store: LabelStore) -> None:  # noqa: F811
    for shard in range(3):
        store.write_shard(shard_table(100 * shard), 0, "t0", shard, 0, "job-1")
    store.write_manifest(0, shards_planned=4, failed_shards={3: "gave up"})
    with pytest.raises(StoreError, match="not complete"):
        compact_epoch(store, 0)
    assert len(store.epoch(0).files) == 3


def test_the_cli_compacts_and_later_removes_the_retired_files(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from service.cli import app

    labels = open_store(str(tmp_path / "labels"), create=True)
    labels.claim_epoch(0, "t0", "plan-a", "job-1")
    fill(labels, 4)
    runner = CliRunner()
    first = runner.invoke(app, ["store", "compact", str(tmp_path / "labels"), "--epoch", "0"])
    assert first.exit_code == 0, first.output
    assert "4 files -> 1" in first.output and "0 replaced shard files removed" in first.output
    second = runner.invoke(app, ["store", "compact", str(tmp_path / "labels"), "--epoch", "0", "--grace-s", "0"])
    assert second.exit_code == 0 and "4 replaced shard files removed" in second.output, second.output
    missing = runner.invoke(app, ["store", "compact", str(tmp_path / "labels"), "--epoch", "5"])
    assert missing.exit_code != 0 and "epoch 5" in missing.output
