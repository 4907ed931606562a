"""Fault injection on a real multi-node Ray cluster: a lost node, a killed actor, a killed driver.

The cluster (head + two 1-CPU workers) lives in a harness subprocess for the module (one Ray connection per
process; the session's local Ray stays untouched). After each fault the job must finish with every pair
exactly once, and shards committed before the fault must not be labeled again (their attempt markers and
commit records are unchanged).
"""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from schemas.jobs import JobSpec, PairSelection
from tests.workers.conftest import make_spec
from workers.store import open_store

REPLY_TIMEOUT_S = 300.0
N_PAIRS = 8


class Harness:
    def __init__(self, log_path: Path) -> None:
        self.log = open(log_path, "w")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "tests.workers.fault_harness"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self.log,
            text=True,
            cwd=Path(__file__).resolve().parents[2],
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
def harness(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Harness]:
    log_path = tmp_path_factory.mktemp("fault_harness") / "harness.log"
    h = Harness(log_path)
    if not h.ready.get("ready"):
        h.close()
        pytest.fail(f"fault harness did not start: {h.ready}; log: {log_path.read_text()[-3000:]}")
    yield h
    h.close()


def fault_spec(small_kitti: Path, store: Path) -> JobSpec:
    return make_spec(
        small_kitti, store, shard_size=1, pairs=PairSelection(protocol="eval", split="test", max_pairs=N_PAIRS)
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
