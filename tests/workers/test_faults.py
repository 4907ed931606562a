"""Fault injection on a real multi-node Ray cluster: a lost node, a killed actor, a killed driver, and with the
archive and store in a bucket, a lost node and the S3 endpoint going away mid-job.

The cluster (head + two 1-CPU workers) lives in a harness subprocess for the module (one Ray connection per
process; the session's local Ray stays untouched). It reaches the test S3 server through an ``EndpointProxy``
that a test can stop and start (same data behind it). After each fault the job must finish with every pair
exactly once, and shards committed before the fault must not be labeled again (their attempt markers and
commit records are unchanged).
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from pipeline import objstore
from schemas.jobs import JobSpec, PairSelection
from tests import s3_server
from tests.workers import fault_harness
from tests.workers.conftest import make_spec
from workers.store import open_store

REPLY_TIMEOUT_S = 300.0
N_PAIRS = 8


class Harness:
    def __init__(self, log_path: Path, env: dict[str, str]) -> None:
        self.log = open(log_path, "w")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "tests.workers.fault_harness"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self.log,
            text=True,
            cwd=Path(__file__).resolve().parents[2],
            env=env,
        )
        self.replies: queue.Queue[dict[str, Any]] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.ready = self.reply()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            if line.startswith("HARNESS "):
                self.replies.put(json.loads(line[len("HARNESS ") :]))
        self.replies.put({"error": f"harness exited with {self.process.wait()}"})

    def reply(self) -> dict[str, Any]:
        try:
            return self.replies.get(timeout=REPLY_TIMEOUT_S)
        except queue.Empty:
            raise TimeoutError(f"no reply from the fault harness within {REPLY_TIMEOUT_S} s") from None

    def run(self, scenario: str, spec: JobSpec, job_id: str) -> dict[str, Any]:
        assert self.process.stdin is not None
        command = {"scenario": scenario, "spec": spec.model_dump(mode="json"), "job_id": job_id}
        self.process.stdin.write(json.dumps(command) + "\n")
        self.process.stdin.flush()
        answer = self.reply()
        assert "error" not in answer, answer["error"]
        return answer

    def close(self) -> None:
        try:
            if self.process.poll() is None and self.process.stdin is not None:
                self.process.stdin.write(json.dumps({"quit": True}) + "\n")
                self.process.stdin.close()
            self.process.wait(timeout=60)
        except (subprocess.TimeoutExpired, BrokenPipeError):
            self.process.kill()
            self.process.wait()
        self.log.close()


@pytest.fixture(scope="module")
def s3_proxy(s3_endpoint: str) -> Iterator[s3_server.EndpointProxy]:
    """The cluster's way to the test S3 server, which a test can take away and bring back."""
    proxy = s3_server.EndpointProxy(s3_server.free_port(), int(os.environ[s3_server.PORT_ENV]))
    proxy.start()
    yield proxy
    proxy.stop()


@pytest.fixture(scope="module")
def harness(tmp_path_factory: pytest.TempPathFactory, s3_proxy: s3_server.EndpointProxy) -> Iterator[Harness]:
    log_path = tmp_path_factory.mktemp("fault_harness") / "harness.log"
    # a short retry deadline per request, so that an outage of seconds outlasts it and the driver retries whole
    # shards (under their own deadline in time)
    env = os.environ | {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{s3_proxy.port}", objstore.DEADLINE_ENV: "1"}
    h = Harness(log_path, env)
    if not h.ready.get("ready"):
        h.close()
        pytest.fail(f"fault harness did not start: {h.ready}; log: {log_path.read_text()[-3000:]}")
    yield h
    h.close()


def fault_spec(small_kitti: Path, store: Path) -> JobSpec:
    return make_spec(
        small_kitti,
        store,
        shard_size=1,
        pairs=PairSelection(protocol="eval", sampler="dense", split="test", max_pairs=N_PAIRS),
    )


def check_exactly_once_and_no_relabel(spec: JobSpec, answer: dict[str, Any]) -> None:
    assert answer["report"]["state"] == "succeeded", answer["report"]["error"]
    store = open_store(spec.store)
    assert store.epochs() == [0] and store.epoch(0).manifest.complete
    [(count, distinct)] = store.connect().execute("SELECT count(*), count(DISTINCT pair_id) FROM pairs").fetchall()
    assert count == distinct == N_PAIRS
    before, after = answer["before"], answer["after"]
    assert before["committed"], "the fault came before any commit"
    for shard, record in before["committed"].items():
        assert after["committed"][shard] == record  # the first commit still counts
        assert after["attempts"][shard] == before["attempts"][shard]  # and was never labeled again
    assert len(after["committed"]) == N_PAIRS


def test_losing_a_worker_node_mid_job(harness: Harness, small_kitti: Path, tmp_path: Path) -> None:
    spec = fault_spec(small_kitti, tmp_path / "store")
    answer = harness.run("remove_node", spec, "job-node")
    check_exactly_once_and_no_relabel(spec, answer)
    # the node went while shards were still to do; whether its actor held one then depends on timing (under load
    # the surviving actor can finish the rest before the driver ever calls the dead one), so that is not asserted
    assert len(answer["before"]["committed"]) < N_PAIRS


def test_killing_a_labeler_actor_mid_job(harness: Harness, small_kitti: Path, tmp_path: Path) -> None:
    spec = fault_spec(small_kitti, tmp_path / "store")
    answer = harness.run("kill_actor", spec, "job-actor")
    check_exactly_once_and_no_relabel(spec, answer)
    assert answer["report"]["replaced_actors"] >= 1
    assert answer["report"]["max_in_flight"] <= answer["report"]["in_flight_bound"]


def test_killing_the_driver_mid_job_and_rerunning_it(harness: Harness, small_kitti: Path, tmp_path: Path) -> None:
    spec = fault_spec(small_kitti, tmp_path / "store")
    answer = harness.run("kill_driver", spec, "job-driver")
    check_exactly_once_and_no_relabel(spec, answer)
    report = answer["report"]
    assert report["resumed_shards"] >= len(answer["before"]["committed"])
    assert set(report["attempts"]).isdisjoint(answer["before"]["committed"])  # resumed, not relabeled


@pytest.fixture(scope="module")
def bucket_archive(s3_endpoint: str, small_kitti: Path) -> str:
    """The small KITTI archive in a bucket; the workers get its URI only."""
    return s3_server.upload_tree(small_kitti, s3_server.new_bucket("faults"), "lidar/kitti")


def bucket_spec(bucket_archive: str, store: str, **overrides: Any) -> JobSpec:
    pairs = PairSelection(protocol="eval", sampler="dense", split="test", max_pairs=N_PAIRS)
    return make_spec(bucket_archive, store, shard_size=1, pairs=pairs, **overrides)  # type: ignore[arg-type]


def test_losing_a_worker_node_mid_job_with_archive_and_store_in_a_bucket(harness: Harness, bucket_archive: str) -> None:
    spec = bucket_spec(bucket_archive, bucket_archive.replace("/lidar/kitti", "/labels/node-loss"))
    answer = harness.run("remove_node", spec, "job-s3-node")
    check_exactly_once_and_no_relabel(spec, answer)
    assert len(answer["before"]["committed"]) < N_PAIRS


class Outage(threading.Thread):
    """Takes the endpoint away right after the job's first commit record has been written and answered (so the
    job is mid-way, whatever its pace), snapshots the store past the proxy (nothing commits while the endpoint
    is away), and brings the endpoint back ``seconds`` later. A job that ends without a commit record leaves no
    cut armed on the shared proxy for the next test."""

    def __init__(self, spec: JobSpec, proxy: s3_server.EndpointProxy, seconds: float) -> None:
        super().__init__(daemon=True)
        self.spec, self.proxy, self.seconds = spec, proxy, seconds
        self.gone = proxy.cut_after(b"/commits/")
        self.job_ended = threading.Event()
        self.before: dict[str, Any] = {}
        self.start()

    def run(self) -> None:
        deadline = time.monotonic() + fault_harness.COMMIT_WAIT_S
        while not self.gone.wait(timeout=0.1):
            if self.job_ended.is_set() or time.monotonic() > deadline:
                self.proxy.disarm()
                return
        self.before = fault_harness.snapshot(open_store(self.spec.store), self.spec.epoch)
        time.sleep(self.seconds)
        self.proxy.start()

    def result(self) -> dict[str, Any]:
        """Call once the job has ended: the store as it was while the endpoint was away."""
        self.job_ended.set()
        self.join()
        assert self.before, "the endpoint never went away: the job wrote no commit record"
        return self.before


@pytest.mark.slow
def test_the_s3_endpoint_going_away_mid_job_and_coming_back(
    harness: Harness, bucket_archive: str, s3_proxy: s3_server.EndpointProxy
) -> None:
    # the shards' retries end at a deadline in time, not after a count of retries: however slowly a loaded machine
    # fails each retry, a shard keeps being retried until well past the outage
    store = bucket_archive.replace("/lidar/kitti", "/labels/outage")
    spec = bucket_spec(bucket_archive, store, max_retries=0, retry_deadline_s=120.0)
    outage = Outage(spec, s3_proxy, seconds=4.0)
    answer = harness.run("none", spec, "job-s3-outage")
    check_exactly_once_and_no_relabel(spec, answer | {"before": outage.result()})


@pytest.mark.slow
def test_an_unreachable_endpoint_fails_the_job_and_a_rerun_resumes(
    harness: Harness, bucket_archive: str, s3_proxy: s3_server.EndpointProxy
) -> None:
    store = bucket_archive.replace("/lidar/kitti", "/labels/unreachable")
    spec = bucket_spec(bucket_archive, store, max_retries=0, retry_deadline_s=3.0)
    outage = Outage(spec, s3_proxy, seconds=40.0)  # longer than every retry deadline and its last backoff
    first = harness.run("none", spec, "job-s3-unreachable")
    before = outage.result()
    assert first["report"]["state"] == "failed"
    error = first["report"]["error"]
    bucket = bucket_archive.split("/")[2]
    assert "ObjectStoreUnavailableError" in error and "retry deadline 1 s" in error, error
    assert f"s3://{bucket}/" in error, error
    rerun = harness.run("none", spec, "job-s3-unreachable")  # the same job again, the endpoint back
    assert rerun["report"]["resumed_shards"] >= len(before["committed"])
    check_exactly_once_and_no_relabel(spec, rerun | {"before": before})
