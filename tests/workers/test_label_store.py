"""The label store without Ray: schema round trip, versions, the commit protocol, manifests, DuckDB.

The store tests run twice: on a local folder and on a bucket of the test S3 server (moto, over HTTP).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline import objstore
from pipeline.labeler.runner import LabeledPair
from schemas.label_store import (
    CLAIM_FILE,
    COMMIT_FILE,
    LABEL_STORE_SCHEMA,
    LABEL_STORE_SCHEMA_V1,
    LABEL_STORE_VERSION,
    MANIFEST_FILE,
    ROW_GROUP_SIZE,
    STORE_METADATA_FILE,
    VERSION_METADATA_KEY,
    StoreVersionError,
    rows_to_table,
    table_to_pair_labels,
)
from schemas.labels import PairLabels
from schemas.scan import ScanPair
from workers.commit import ObjectCommitLog
from workers.store import (
    LabelStore,
    StoreConflictError,
    StoreError,
    StoreNotFoundError,
    open_store,
    store_bytes_per_correspondence,
)


def labeled_pair(rng: np.random.Generator, source: int, n: int = 50, failed: bool = False) -> LabeledPair:
    pair = ScanPair("08", source, source + 3, np.eye(4), 4.5)
    if failed:
        return LabeledPair(pair, "", "", PairLabels.failed("unreadable scan: truncated"))
    T = np.eye(4)
    T[:3, 3] = rng.normal(size=3)
    labels = PairLabels(
        status="ok",
        source_index=rng.integers(0, 10_000, n).astype(np.int32),
        target_index=rng.integers(0, 10_000, n).astype(np.int32),
        weights=rng.random(n).astype(np.float32),
        T_target_source=T,
        pose_score=0.7,
        spd_source_index=np.arange(5, dtype=np.int32),
        spd_target_index=np.arange(5, dtype=np.int32) + 1,
        spd_weights=np.full(5, 0.5, np.float32),
        n_proposals=n * 2,
        ar_before=3.0,
        ar_after=2.5,
        satr_iterations=4,
        timings=(("describe", 0.25), ("select", 0.125)),
    )
    return LabeledPair(pair, f"hs{source}", f"ht{source}", labels)


def shard_table(first: int, n_pairs: int = 3, epoch: int = 0, teacher: str = "t0") -> pa.Table:
    rng = np.random.default_rng(first)
    pairs = [labeled_pair(rng, first + i, failed=(i == n_pairs - 1)) for i in range(n_pairs)]
    return rows_to_table(pairs, teacher, epoch, [0.5] * (n_pairs - 1) + [None])


@pytest.fixture(params=["local", "s3"])
def root(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A folder for a store or commit log: a local path, or a prefix in a fresh bucket of the test S3 server."""
    if request.param == "local":
        return str(tmp_path)
    return f"s3://{request.getfixturevalue('s3_bucket')}/labels"


@pytest.fixture
def store(root: str) -> LabelStore:
    s = open_store(objstore.join(root, "store"), create=True)
    s.claim_epoch(0, "t0", "plan-a", "job-1")
    return s


def edit_json(uri: str, **changes: object) -> None:
    objstore.write_bytes(uri, json.dumps(json.loads(objstore.read_bytes(uri)) | changes).encode())


def test_schema_round_trip() -> None:
    rng = np.random.default_rng(0)
    pairs = [labeled_pair(rng, 0), labeled_pair(rng, 10, n=0), labeled_pair(rng, 20, failed=True)]
    table = rows_to_table(pairs, "t0", 2, [0.75, None, None])
    assert table.schema.equals(LABEL_STORE_SCHEMA, check_metadata=True)
    assert table.column("T_target_source").type == pa.list_(pa.float64())  # not a fixed-size list
    assert table.column("interval").to_pylist() == [3, 3, 3]
    assert table.column("gt_inlier_ratio").to_pylist() == [0.75, None, None]
    assert table.column("seconds_segment").to_pylist() == [None, None, None]
    back = table_to_pair_labels(table)
    for original, restored in zip(pairs, back, strict=True):
        a, b = original.labels, restored
        assert (a.status, a.error, a.n_proposals, a.satr_iterations) == (
            b.status,
            b.error,
            b.n_proposals,
            b.satr_iterations,
        )
        for name in ("source_index", "target_index", "weights", "spd_source_index", "spd_target_index", "spd_weights"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
            assert getattr(a, name).dtype == getattr(b, name).dtype
        np.testing.assert_array_equal(a.T_target_source, b.T_target_source)
        assert (
            np.isnan(a.pose_score) and np.isnan(b.pose_score) if a.status == "failed" else a.pose_score == b.pose_score
        )
        assert dict(a.timings) == dict(b.timings)


def test_parquet_files_have_small_zstd_row_groups(store: LabelStore) -> None:
    table = pa.concat_tables([shard_table(i * 3) for i in range(50)])  # 150 rows -> 3 row groups of <= 64
    outcome = store.write_shard(table, 0, "t0", 0, 0, "job-1")
    meta = pq.ParquetFile(store.fs.open_input_file(store.path(outcome.record.file))).metadata
    assert meta.num_row_groups == outcome.record.row_groups == 3
    assert max(meta.row_group(i).num_rows for i in range(3)) == ROW_GROUP_SIZE
    assert meta.row_group(0).column(0).compression == "ZSTD"


def test_unknown_versions_are_refused(root: str, store: LabelStore) -> None:
    store.write_shard(shard_table(0), 0, "t0", 0, 0, "job-1")
    store.write_manifest(0, shards_planned=1)
    edit_json(store.location(MANIFEST_FILE.format(epoch=0)), schema_version=LABEL_STORE_VERSION + 1)
    with pytest.raises(StoreVersionError, match=f"schema version {LABEL_STORE_VERSION + 1}"):
        store.epoch(0)
    edit_json(store.location(STORE_METADATA_FILE), schema_version=99)
    with pytest.raises(StoreVersionError, match="99"):
        open_store(store.uri)
    with pytest.raises(StoreVersionError, match=r"no caesar\.label_store_version"):
        table_to_pair_labels(shard_table(0).replace_schema_metadata({}))
    with pytest.raises(StoreNotFoundError, match="not a label store"):
        open_store(objstore.join(root, "elsewhere"))


# the columns of a version-1 file, as that schema wrote them (before the confidence columns)
VERSION_1_COLUMNS = (
    "pair_id sequence source target source_scan_id target_scan_id source_hash target_hash teacher_version epoch "
    "interval distance_m status error n_labels n_proposals T_target_source pose_score ar_before ar_after "
    "satr_iterations gt_inlier_ratio source_index target_index weights spd_source_index spd_target_index "
    "spd_weights seconds_describe seconds_segment seconds_dcrm seconds_satr seconds_rls seconds_select labeled_at"
).split()


def test_a_version_1_store_is_still_readable(store: LabelStore) -> None:
    from service.stores import epoch_stats

    assert LABEL_STORE_SCHEMA_V1.names == VERSION_1_COLUMNS
    v2 = shard_table(0)
    v1 = pa.Table.from_arrays([v2.column(n) for n in VERSION_1_COLUMNS], schema=LABEL_STORE_SCHEMA_V1)
    assert v1.schema.metadata[VERSION_METADATA_KEY] == b"1"
    record = store.write_shard(v1, 0, "t0", 0, 0, "job-1").record
    store.write_manifest(0, shards_planned=1)
    for rel in (STORE_METADATA_FILE, CLAIM_FILE.format(epoch=0), COMMIT_FILE.format(epoch=0, shard=0),
                MANIFEST_FILE.format(epoch=0)):  # fmt: skip
        edit_json(store.location(rel), schema_version=1)
    old = open_store(store.uri)
    epoch = old.epoch(0)
    table = epoch.read_unit((record.file, 0))
    assert "confidence" not in table.column_names
    labels = table_to_pair_labels(table)
    assert [lab.confidence for lab in labels] == [0.0, 0.0, 0.0] and labels[0].confidence_components == ()
    np.testing.assert_array_equal(labels[0].weights, table_to_pair_labels(v2)[0].weights)
    assert old.connect().execute("SELECT count(confidence), count(*) FROM pairs").fetchone() == (0, 3)
    stats = epoch_stats(store.uri, "old", 0)
    assert stats.quantiles["confidence"] is None and stats.quantiles["gt_inlier_ratio"] is not None
    assert all(b.confidence_median is None and b.low_confidence == 0 for b in stats.by_distance)


def test_confidence_round_trips_and_is_never_nan_in_the_store(store: LabelStore) -> None:
    from dataclasses import replace

    from service.stores import epoch_stats

    rng = np.random.default_rng(5)
    pairs = []
    for k, confidence in enumerate((0.9, 0.3, 0.0)):
        lp = labeled_pair(rng, 10 * k)
        components = () if confidence == 0.0 else (("fit", 0.8), ("consensus", 0.4), ("support", 0.9), ("margin", 0.5))
        labels = replace(lp.labels, confidence=confidence, confidence_components=components, n_consensus=40 + k)
        pairs.append(replace(lp, pair=ScanPair("08", 10 * k, 10 * k + 3, np.eye(4), 12.0), labels=labels))
    table = rows_to_table(pairs, "t0", 0)
    assert table.column("confidence").to_pylist() == [0.9, 0.3, 0.0]
    assert table.column("confidence_fit").to_pylist() == [0.8, 0.8, None]
    assert table.column("pose_margin").null_count == 3  # NaN margins are stored as nulls
    back = table_to_pair_labels(table)
    assert [b.confidence for b in back] == [0.9, 0.3, 0.0] and back[0].component("margin") == 0.5
    assert back[2].confidence_components == () and [b.n_consensus for b in back] == [40, 41, 42]
    store.write_shard(table, 0, "t0", 0, 0, "job-1")
    store.write_manifest(0, shards_planned=1)
    stats = epoch_stats(store.uri, "new", 0)
    assert stats.quantiles["confidence"] is not None and stats.quantiles["confidence"][2] == pytest.approx(0.3)
    (ten_to_twenty,) = [b for b in stats.by_distance if b.bin == "10-20"]
    assert ten_to_twenty.confidence_median == pytest.approx(0.3) and ten_to_twenty.low_confidence == 2


def test_two_writers_of_a_shard_give_one_record_and_one_listed_file(store: LabelStore) -> None:
    first = store.write_shard(shard_table(0), 0, "t0", 4, 0, "job-1")
    retry = store.write_shard(shard_table(0), 0, "t0", 4, 1, "job-1")  # finds the record: a no-op
    assert first.won and not retry.won and retry.record == first.record
    # A writer that raced past the record check and lost the create: its file is removed.
    racing = LabelStore(store.uri, store.commit_log)
    racing.commit_record = lambda epoch, shard: None  # type: ignore[method-assign]
    lost = racing.write_shard(shard_table(0), 0, "t0", 4, 2, "job-1")
    assert not lost.won and lost.record.file == first.record.file
    assert list(store.commit_records(0)) == [4]
    assert objstore.list_files(objstore.parent(store.location(first.record.file))) == ["part-00004-0.parquet"]
    manifest = store.write_manifest(0, shards_planned=5)
    assert [f.path for f in manifest.files] == [first.record.file]


def test_create_if_absent_is_first_writer_wins(root: str) -> None:
    log = ObjectCommitLog(root)
    assert log.create("a/b.json", b"first")
    assert not log.create("a/b.json", b"second")
    assert log.read("a/b.json") == b"first"
    assert log.list("a") == ["a/b.json"]  # no temporaries left
    with pytest.raises(ValueError, match="relative"):
        log.create("../x", b"")


def test_a_crash_between_writing_and_committing_leaves_nothing_listed(store: LabelStore) -> None:
    real_create = store.commit_log.create

    def crash_on_commit(key: str, data: bytes) -> bool:
        if "/commits/" in key:
            raise OSError("worker died before its commit record")
        return real_create(key, data)

    store.commit_log.create = crash_on_commit  # type: ignore[method-assign]
    with pytest.raises(OSError, match="died before"):
        store.write_shard(shard_table(0), 0, "t0", 0, 0, "job-1")
    store.commit_log.create = real_create  # type: ignore[method-assign]
    assert store.commit_records(0) == {}
    manifest = store.write_manifest(0, shards_planned=1, failed_shards={0: "worker lost"})
    assert manifest.files == () and store.epoch(0).dataset().count_rows() == 0
    assert store.collect_garbage(0) == ["teacher=t0/epoch=0/shard=00000/part-00000-0.parquet"]


def test_manifest_lists_only_committed_files(store: LabelStore) -> None:
    committed = store.write_shard(shard_table(0), 0, "t0", 0, 0, "job-1").record
    stray = store.location("teacher=t0/epoch=0/shard=00001/part-00001-0.parquet")  # crashed before its commit
    buffer = pa.BufferOutputStream()
    pq.write_table(shard_table(3), buffer)
    objstore.write_bytes(stray, buffer.getvalue().to_pybytes())
    manifest = store.write_manifest(0, shards_planned=2, failed_shards={1: "gave up after 3 attempts"})
    assert [f.path for f in manifest.files] == [committed.file]
    assert not manifest.complete and manifest.failed_shards == {1: "gave up after 3 attempts"}
    epoch = store.epoch(0)
    assert epoch.dataset().count_rows() == 3
    assert epoch.units() == [(committed.file, 0)]
    assert epoch.read_unit(epoch.units()[0]).num_rows == 3
    con = store.connect()
    assert con.execute("SELECT count(*) FROM pairs WHERE epoch = 0 AND status = 'ok'").fetchone() == (2,)
    assert con.execute("SELECT count(*), min(complete) FROM epochs").fetchone() == (1, False)
    assert store.collect_garbage(0) == ["teacher=t0/epoch=0/shard=00001/part-00001-0.parquet"]


def test_readers_see_nothing_of_an_epoch_without_manifest(store: LabelStore) -> None:
    store.write_shard(shard_table(0), 0, "t0", 0, 0, "job-1")
    assert store.epochs() == []
    with pytest.raises(StoreError, match="no manifest"):
        store.epoch(0)
    assert store.connect().execute("SELECT count(*) FROM pairs").fetchone() == (0,)
    store.write_manifest(0, shards_planned=1)
    assert store.epochs() == [0]
    assert store.connect().execute("SELECT count(*) FROM pairs").fetchone() == (3,)


def test_an_epoch_keeps_its_teacher_and_plan(store: LabelStore) -> None:
    assert store.claim_epoch(0, "t0", "plan-a", "job-2").job_id == "job-1"  # the same job, rerun: joins
    with pytest.raises(StoreConflictError, match=r"teacher 't0'.*teacher is 't1'"):
        store.claim_epoch(0, "t1", "plan-a", "job-3")
    with pytest.raises(StoreConflictError, match="other pairs"):
        store.claim_epoch(0, "t0", "plan-b", "job-4")
    store.claim_epoch(1, "t1", "plan-b", "job-5")  # another epoch is free


def test_store_bytes_per_correspondence(store: LabelStore) -> None:
    for shard in range(3):
        store.write_shard(shard_table(shard * 3), 0, "t0", shard, 0, "job-1")
    manifest = store.write_manifest(0, shards_planned=3)
    assert manifest.n_labels == 3 * 2 * 50
    per_label = store_bytes_per_correspondence(store, 0)
    assert per_label == pytest.approx(manifest.bytes / manifest.n_labels)
    assert 0 < per_label < 200  # tiny shards: the footer dominates


def test_duckdb_view_spans_committed_epochs(store: LabelStore, tmp_path: Path) -> None:
    """Locally DuckDB reads the files itself; on a bucket it scans an Arrow dataset (no httpfs extension)."""
    store.write_shard(shard_table(0), 0, "t0", 0, 0, "job-1")
    store.write_manifest(0, shards_planned=1)
    store.claim_epoch(1, "t1", "plan-b", "job-2")
    store.write_shard(shard_table(0, n_pairs=4, epoch=1, teacher="t1"), 1, "t1", 0, 0, "job-2")
    store.write_manifest(1, shards_planned=1)
    con = store.connect(str(tmp_path / "stats.duckdb"))
    rows = con.execute("SELECT epoch, teacher_version, count(*) FROM pairs GROUP BY ALL ORDER BY 1").fetchall()
    assert rows == [(0, "t0", 3), (1, "t1", 4)]
    failed = con.execute("SELECT error FROM pairs WHERE status = 'failed' AND epoch = 1").fetchall()
    assert failed == [("unreadable scan: truncated",)]
