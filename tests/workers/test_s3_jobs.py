"""Jobs on buckets end to end: `caesar label --local` from an archive in the test S3 server into a store there,
`caesar store stats s3://...`, and the student's dataset reading store epoch and scans from the bucket."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipeline.archives import open_archive
from pipeline.student.dataset import LabelStoreDataset
from schemas.jobs import PairSelection
from service.cli import app
from tests import s3_server
from tests.workers.conftest import make_spec
from workers.shards import plan_job
from workers.store import open_store


@pytest.fixture(scope="module")
def kitti_bucket(s3_endpoint: str, small_kitti: Path) -> str:
    """The small KITTI archive in a bucket: s3://BUCKET/lidar/kitti."""
    bucket = s3_server.new_bucket("jobs")
    return s3_server.upload_tree(small_kitti, bucket, "lidar/kitti")


def test_cli_labels_a_bucket_archive_into_a_bucket_store(kitti_bucket: str, small_kitti: Path) -> None:
    store_uri = kitti_bucket.replace("/lidar/kitti", "/labels/run1")
    command = [str(Path(sys.executable).with_name("caesar")), "label", "--local", "--archive-root", kitti_bucket]
    command += ["--store", store_uri, "--teacher-version", "t0", "--small", "--labeler", "nn", "--split", "test"]
    command += ["--max-pairs", "6", "--shard-size", "2", "--workers", "2"]
    env = os.environ | {"CAESAR_RAY_NUM_CPUS": "2"}
    result = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "testing" not in result.stdout + result.stderr  # the (dummy) credentials are never printed

    stats = CliRunner().invoke(app, ["store", "stats", store_uri, "--epoch", "0", "--json"])
    assert stats.exit_code == 0, stats.output
    local_spec = make_spec(small_kitti, store_uri, pairs=PairSelection(split="test", max_pairs=6))
    planned = {p.pair_id for p in plan_job(local_spec).pairs}  # the same pairs as the archive on disk gives
    assert json.loads(stats.output)["pairs"] == len(planned) > 0

    store = open_store(store_uri)
    epoch = store.epoch(0)
    rows = epoch.read(columns=["pair_id", "sequence", "source", "source_hash", "status"]).to_pylist()
    assert sorted(r["pair_id"] for r in rows) == sorted(planned)  # every pair exactly once
    local = open_archive("kitti", small_kitti)
    assert all(r["source_hash"] == local.load(r["sequence"], r["source"]).content_hash for r in rows)

    # the student's dataset: units and scans both from the bucket, checked against the stored hashes
    dataset = LabelStoreDataset(epoch.units(), epoch.read_unit, open_archive("kitti", kitti_bucket), epoch=0)
    pairs = list(dataset)
    assert sorted(p.pair_id for p in pairs) == sorted(planned)


def test_store_stats_names_a_missing_bucket(s3_endpoint: str) -> None:
    args = ["store", "stats", "s3://no-such-bucket-y/labels", "--epoch", "0"]
    result = CliRunner().invoke(app, args, env={"COLUMNS": "400"})
    message = " ".join(result.output.replace("│", " ").split())
    assert result.exit_code == 2
    assert "s3://no-such-bucket-y/labels" in message and "bucket does not exist" in message, message
