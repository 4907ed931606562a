"""The service with archives and stores in buckets: allowed prefixes on whole path segments, 422s naming the field
and the cause, and the stats route over a store in the test S3 server."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from pipeline.labeler.runner import LabeledPair
from schemas.label_store import rows_to_table
from schemas.labels import PairLabels
from schemas.scan import ScanPair
from service.app import create_app
from service.settings import Settings, SettingsError, under_bucket_prefix
from tests import s3_server
from tests.service.test_app import AUTH, FakeDriver, job_body
from workers.store import open_store


@pytest.fixture(scope="module")
def bucket(s3_endpoint: str, tmp_path_factory: pytest.TempPathFactory) -> str:
    """A bucket with a tiny KITTI archive under lidar/kitti and a copy under lidar/kitti-private."""
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    out = tmp_path_factory.mktemp("bucket_synth")
    config = SynthConfig(
        seed=2, layouts=("kitti",), kitti_lidar="hdl32e", sequences=(SynthSequence(name="08", split="test", frames=4),)
    )
    synthesize(out, config)
    name = s3_server.new_bucket("service")
    s3_server.upload_tree(out / "kitti", name, "lidar/kitti")
    s3_server.upload_tree(out / "kitti", name, "lidar/kitti-private")
    return name


@pytest.fixture
def client(bucket: str, tmp_path: Path) -> Iterator[TestClient]:
    (tmp_path / "data").mkdir()
    (tmp_path / "stores").mkdir()
    settings = Settings(
        data_roots=(tmp_path / "data",),
        store_roots=(tmp_path / "stores",),
        data_buckets=(f"s3://{bucket}/lidar/kitti", "s3://no-such-bucket-z/lidar"),
        store_buckets=(f"s3://{bucket}/labels",),
        job_db=tmp_path / "jobs.duckdb",
        token=AUTH["Authorization"].removeprefix("Bearer "),
        progress_interval_s=0.0,
    )
    driver = FakeDriver()
    with TestClient(create_app(settings, run_job=driver), headers=AUTH) as test_client:
        yield test_client
    driver.release.set()


def test_bucket_prefixes_from_the_environment(tmp_path: Path) -> None:
    env = {
        "CAESAR_DATA_ROOTS": f"{tmp_path}:s3://lidar/kitti,s3://lidar/nuscenes/",
        "CAESAR_STORE_ROOTS": f"{tmp_path},s3://labels",
        "CAESAR_JOB_DB": str(tmp_path / "jobs.duckdb"),
        "CAESAR_NO_AUTH": "1",
    }
    settings = Settings.from_env(env)
    assert settings.data_roots == (tmp_path,) and settings.data_buckets == ("s3://lidar/kitti", "s3://lidar/nuscenes")
    assert settings.store_buckets == ("s3://labels",)
    assert under_bucket_prefix("s3://lidar/kitti/sequences", settings.data_buckets)
    assert not under_bucket_prefix("s3://lidar/kitti-private", settings.data_buckets)  # whole segments only
    assert not under_bucket_prefix("s3://lidar/kitti/../secret", settings.data_buckets)
    with pytest.raises(SettingsError, match=r"CAESAR_STORE_ROOTS: .*'s3://' is not a bucket prefix"):
        Settings.from_env(env | {"CAESAR_STORE_ROOTS": f"{tmp_path},s3://"})


def test_a_job_on_bucket_uris_is_accepted(client: TestClient, bucket: str) -> None:
    body = job_body(archive_root=f"s3://{bucket}/lidar/kitti/", store=f"s3://{bucket}/labels/run1")
    response = client.post("/jobs", json=body)
    assert response.status_code == 201, response.text
    spec = response.json()["spec"]
    assert spec["archive_root"] == f"s3://{bucket}/lidar/kitti" and spec["store"] == f"s3://{bucket}/labels/run1"
    assert "testing" not in response.text  # no credentials in what the API returns


def refusal(client: TestClient, **change: Any) -> tuple[list[str], str]:
    response = client.post("/jobs", json=job_body(**change))
    assert response.status_code == 422, response.text
    (error,) = response.json()["detail"]
    return error["loc"], error["msg"]


def test_bucket_uris_outside_the_prefixes_or_unreadable_are_422(client: TestClient, bucket: str) -> None:
    loc, msg = refusal(client, archive_root=f"s3://{bucket}/lidar/kitti-private", store=f"s3://{bucket}/labels/r")
    assert loc == ["body", "archive_root"] and "not under a bucket prefix this service serves" in msg
    loc, msg = refusal(client, archive_root=f"s3://{bucket}/lidar/kitti", store=f"s3://{bucket}/elsewhere/r")
    assert loc == ["body", "store"] and f"s3://{bucket}/elsewhere/r" in msg
    assert f"s3://{bucket}/labels" not in msg and f"s3://{bucket}/lidar" not in msg  # the allowed prefixes: log only
    loc, msg = refusal(client, archive_root=f"s3://{bucket}/lidar/kitti", store=f"s3://{bucket}/labels")
    assert loc == ["body", "store"] and "prefix itself" in msg
    loc, msg = refusal(client, archive_root="s3://no-such-bucket-z/lidar/kitti", store=f"s3://{bucket}/labels/r")
    assert loc == ["body", "archive_root"] and "s3://no-such-bucket-z/lidar/kitti" in msg and "bucket" in msg


def test_stats_of_a_store_in_a_bucket(client: TestClient, bucket: str) -> None:
    uri = f"s3://{bucket}/labels/stats-run"
    store = open_store(uri, create=True)
    store.claim_epoch(0, "t0", "plan", "job-1")
    pair = ScanPair("08", 0, 2, np.eye(4), 7.5)
    rows = [LabeledPair(pair, "hs", "ht", PairLabels.failed("unreadable scan: truncated"))]
    store.write_shard(rows_to_table(rows, "t0", 0, [None]), 0, "t0", 0, 0, "job-1")
    store.write_manifest(0, shards_planned=1)
    response = client.get(f"/stores/{uri}/epochs/0/stats")
    assert response.status_code == 200, response.text
    stats = response.json()
    assert stats["pairs"] == 1 and stats["by_status"] == {"failed": 1}
    assert stats["failed_pairs"][0]["error"] == "unreadable scan: truncated"
    outside = client.get(f"/stores/s3://{bucket}/other/epochs/0/stats")
    assert outside.status_code == 404 and "not under a bucket prefix this service serves" in outside.text
