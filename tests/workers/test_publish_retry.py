"""The driver's publish step and a labeler's start through an object-store outage: the publish step is retried
like a shard, or the job fails naming the store; a labeler starts without its store or its archive, so the outage
fails a shard (which the driver retries), never the job.

The store is a bucket on the test S3 server, reached through an ``EndpointProxy`` that is down when the step
starts (and, for publishing, comes back 1.5 s later); each request is tried once (``CAESAR_OBJECT_IO_DEADLINE_S=0``),
so only the driver's own retries can carry the step over the outage.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pytest

from pipeline import objstore
from pipeline.objstore import ObjectStoreUnavailableError
from tests import s3_server
from tests.workers.conftest import make_spec
from workers.actors import ShardLabeler, ShardTask
from workers.driver import _JobRun
from workers.shards import plan_job
from workers.store import open_store

OUTAGE_S = 1.5  # shorter than the driver's retry deadline, longer than its first backoff (at most 0.5 s)


def publish_during_outage(
    small_kitti: Path, bucket: str, retry_deadline_s: float, monkeypatch: pytest.MonkeyPatch
) -> tuple[str, float, s3_server.EndpointProxy]:
    """Claim an epoch of a bucket store, take the endpoint away, and publish; returns (store URI, seconds, proxy)."""
    spec = make_spec(small_kitti, f"s3://{bucket}/store", max_retries=0, retry_deadline_s=retry_deadline_s)
    plan = plan_job(spec)
    store = open_store(spec.store, create=True)
    store.claim_epoch(spec.epoch, spec.teacher.version, plan.fingerprint, "job-publish")
    run = _JobRun(spec, "job-publish", None, lambda: False, None)
    proxy = s3_server.EndpointProxy(s3_server.free_port(), int(os.environ[s3_server.PORT_ENV]))
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{proxy.port}")  # the proxy, not yet listening
    monkeypatch.setenv(objstore.DEADLINE_ENV, "0")
    restart = threading.Timer(OUTAGE_S, proxy.start)
    restart.start()
    start = time.monotonic()
    try:
        run.publish(store, plan)
        return spec.store, time.monotonic() - start, proxy
    finally:
        restart.join()
        proxy.stop()


def test_publishing_is_retried_through_an_outage(
    small_kitti: Path, s3_bucket: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    uri, seconds, proxy = publish_during_outage(small_kitti, s3_bucket, 60.0, monkeypatch)
    assert seconds >= OUTAGE_S and proxy.connections >= 1  # it waited for the endpoint and got through
    monkeypatch.undo()
    manifest = open_store(uri).epoch(0).manifest
    assert manifest.shards_planned == len(plan_job(make_spec(small_kitti, uri)).shards) and not manifest.complete


def test_an_outage_longer_than_the_retries_fails_the_step(
    small_kitti: Path, s3_bucket: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(ObjectStoreUnavailableError, match=f"s3://{s3_bucket}/store"):
        publish_during_outage(small_kitti, s3_bucket, 0.0, monkeypatch)  # no retry: the outage outlasts one try


@pytest.mark.parametrize("away", ["store", "archive"])
def test_a_labeler_starts_while_its_bucket_is_away_and_labels_once_it_is_back(
    away: str, small_kitti: Path, s3_bucket: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    archive = s3_server.upload_tree(small_kitti, s3_bucket, "archive-away/kitti") if away == "archive" else small_kitti
    store = f"s3://{s3_bucket}/store-away" if away == "store" else tmp_path / "store"
    spec = make_spec(archive, store)  # type: ignore[arg-type]
    plan = plan_job(spec)
    open_store(spec.store, create=True).claim_epoch(spec.epoch, spec.teacher.version, plan.fingerprint, "job-away")
    proxy = s3_server.EndpointProxy(s3_server.free_port(), int(os.environ[s3_server.PORT_ENV]))
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{proxy.port}")  # the proxy, not yet listening
    monkeypatch.setenv(objstore.DEADLINE_ENV, "0")
    labeler = ShardLabeler(spec)  # an actor's start, no archive from a driver: the models load, no bucket is read
    with pytest.raises(ObjectStoreUnavailableError, match=spec.store if away == "store" else spec.archive_root):
        labeler.label_shard(ShardTask("job-away", 0, 0, plan.shard(0).pairs))  # a failed shard: the driver retries it
    proxy.start()
    try:
        result = labeler.label_shard(ShardTask("job-away", 0, 1, plan.shard(0).pairs))
    finally:
        proxy.stop()
    assert result.labeled and result.won and result.record.attempt == 1
