"""The service end to end: a real uvicorn server, the real Ray driver and label store, the synthetic archive.

One local Ray per test session (2 CPUs) serves the in-process server; the kill-and-restart test runs the
service as a subprocess (its own local Ray), SIGKILLs its process group mid-job and starts it again on the
same job table. Every server and Ray started here is stopped here.
"""

from __future__ import annotations

import asyncio
import signal
import statistics
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

pytest.importorskip("workers.driver", reason="the Ray driver (workers/driver.py) is not there yet")
pytest.importorskip("workers.cluster", reason="workers/cluster.py is not there yet")

from tests.service.live_server import free_port, service_env, serving, start_service, stop_group, wait_healthy

TOKEN = "e2e-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
JOB_TIMEOUT_S = 420.0

pytestmark = pytest.mark.slow


@dataclass
class Server:
    url: str
    stores: Path
    job_db: Path


def job_body(store: str, max_pairs: int, teacher: str = "t0", **overrides: Any) -> dict[str, Any]:
    """A job over the synthetic test sequence's evaluation pairs (58 of them, across the distance bins)."""
    body: dict[str, Any] = {
        "dataset": "kitti",
        "archive_root": "kitti",
        "pairs": {"protocol": "eval", "sampler": "dense", "split": "test", "max_pairs": max_pairs},
        "teacher": {"version": teacher, "small": True},
        "labeler": "nn",
        "labeler_options": {"max_labels": 500},
        "store": store,
        "shard_size": 2,
        "max_retries": 2,
    }
    return body | overrides


def wait_for(client: httpx.Client, job_id: str, states: set[str], timeout_s: float = JOB_TIMEOUT_S) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        job = client.get(f"/jobs/{job_id}").json()
        if job["state"] in states:
            return job
        if job["state"] in ("failed", "cancelled", "succeeded"):
            pytest.fail(f"job {job_id} ended {job['state']}: {job['error']} {job['errors']}")
        assert time.monotonic() < deadline, f"job {job_id} still {job['state']} after {timeout_s} s: {job}"
        time.sleep(0.25)


def store_rows(path: Path, epoch: int = 0) -> tuple[int, int]:
    """(rows, distinct pair ids) of a committed epoch, read with DuckDB through the store."""
    from workers.store import open_store

    db = open_store(str(path)).connect()
    try:
        row = db.execute("SELECT count(*), count(DISTINCT pair_id) FROM pairs WHERE epoch = ?", [epoch]).fetchone()
    finally:
        db.close()
    assert row is not None
    return int(row[0]), int(row[1])


@pytest.fixture(scope="module")
def server(ray_local: None, synthetic_archive: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """The real app on uvicorn in a thread, on a free loopback port, driving jobs on the session's Ray."""
    from service.app import create_app
    from service.settings import Settings

    base = tmp_path_factory.mktemp("service")
    settings = Settings(
        data_roots=(synthetic_archive,),
        store_roots=(base / "stores",),
        job_db=base / "jobs.duckdb",
        token=TOKEN,
        ray_num_cpus=2,
        num_workers=1,
        max_concurrent_jobs=2,
        progress_interval_s=0.2,
    )
    (base / "stores").mkdir()
    with serving(create_app(settings)) as url:
        yield Server(url, base / "stores", base / "jobs.duckdb")


@pytest.fixture
def client(server: Server) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, headers=AUTH, timeout=30.0) as http:
        yield http


def test_a_job_labels_every_pair_once_and_the_stats_count_them(client: httpx.Client, server: Server) -> None:
    response = client.post("/jobs", json=job_body("e2e/a", max_pairs=6))
    assert response.status_code == 201, response.text
    job = wait_for(client, response.json()["id"], {"succeeded"})
    assert job["pairs_done"] == job["pairs_total"] == 6 and job["shards"]["committed"] == 3
    assert store_rows(server.stores / "e2e" / "a") == (6, 6)

    stores = client.get("/stores").json()["stores"]
    assert {"name": "e2e/a", "path": str(server.stores / "e2e" / "a"), "epochs": [0]} in stores
    stats = client.get("/stores/e2e/a/epochs/0/stats")
    assert stats.status_code == 200, stats.text
    body = stats.json()
    assert body["pairs"] == 6 and sum(body["by_status"].values()) == 6 and body["teacher_versions"] == ["t0"]
    assert sum(b["total"] for b in body["by_distance"]) == 6
    assert [b["bin"] for b in body["by_distance"]] == [
        "0-5",
        "5-10",
        "10-20",
        "20-30",
        "30-40",
        "40-50",
        "out_of_range",
    ]
    assert body["failed_total"] == len(body["failed_pairs"]) == 6 - body["by_status"].get("ok", 0)
    assert client.get("/stores/e2e/a/epochs/1/stats").status_code == 404

    kinds = [e["kind"] for e in client.get(f"/jobs/{job['id']}/events").json()["events"]]
    assert kinds[0] == "created" and kinds.count("state") >= 2
    metrics = client.get("/metrics").text
    assert "caesar_pairs_labeled_total" in metrics and 'caesar_jobs{state="succeeded"}' in metrics
    again = client.post("/jobs", json=job_body("e2e/a", max_pairs=6))
    assert again.status_code == 200 and again.json()["id"] == job["id"]


def test_a_listed_job_labels_exactly_its_pairs(client: httpx.Client, server: Server) -> None:
    listed = [{"sequence": "08", "source": 40, "target": 43}, {"sequence": "08", "source": 3, "target": 5}]
    body = job_body("e2e/listed", max_pairs=10, pairs={"listed": listed, "max_pairs": 10})
    response = client.post("/jobs", json=body)
    assert response.status_code == 201, response.text
    job = wait_for(client, response.json()["id"], {"succeeded"})
    assert job["pairs_total"] == 2
    from workers.store import open_store

    db = open_store(str(server.stores / "e2e" / "listed")).connect()
    try:
        rows = db.execute("SELECT sequence, source, target, distance_m > 0 FROM pairs ORDER BY source").fetchall()
    finally:
        db.close()
    assert rows == [("08", 3, 5, True), ("08", 40, 43, True)]  # the listed pairs, with the archive's poses
    absent = client.post("/jobs", json=job_body("e2e/absent", 1, pairs={"listed": [{**listed[0], "target": 999}]}))
    assert absent.status_code == 422 and absent.json()["detail"][0]["loc"] == ["body", "pairs", "listed"]


def test_two_jobs_into_two_stores_do_not_interfere(client: httpx.Client, server: Server) -> None:
    first = client.post("/jobs", json=job_body("e2e/b", max_pairs=4, teacher="tb")).json()["id"]
    second = client.post("/jobs", json=job_body("e2e/c", max_pairs=6, teacher="tc")).json()["id"]
    assert first != second
    jobs = [wait_for(client, job_id, {"succeeded"}) for job_id in (first, second)]
    assert [j["pairs_done"] for j in jobs] == [4, 6]
    assert store_rows(server.stores / "e2e" / "b") == (4, 4)
    assert store_rows(server.stores / "e2e" / "c") == (6, 6)
    for name, teacher in (("b", "tb"), ("c", "tc")):
        stats = client.get(f"/stores/e2e/{name}/epochs/0/stats").json()
        assert stats["teacher_versions"] == [teacher]


def test_200_concurrent_reads_while_a_job_runs_then_cancel(
    client: httpx.Client, server: Server, record_property: pytest.RecordProperty
) -> None:
    job_id = client.post("/jobs", json=job_body("e2e/d", max_pairs=20)).json()["id"]
    wait_for(client, job_id, {"running"}, timeout_s=60)

    async def burst() -> list[tuple[int, float]]:
        limits = httpx.Limits(max_connections=200, max_keepalive_connections=200)
        async with httpx.AsyncClient(base_url=server.url, headers=AUTH, limits=limits, timeout=60.0) as http:

            async def one() -> tuple[int, float]:
                start = time.perf_counter()
                response = await http.get(f"/jobs/{job_id}")
                return response.status_code, time.perf_counter() - start

            return await asyncio.gather(*(one() for _ in range(200)))

    results = asyncio.run(burst())
    assert [status for status, _ in results] == [200] * 200
    latencies = sorted(seconds * 1000 for _, seconds in results)
    p50, p99 = statistics.median(latencies), latencies[int(0.99 * len(latencies)) - 1]
    record_property("get_job_p50_ms", round(p50, 1))
    record_property("get_job_p99_ms", round(p99, 1))
    print(f"\n200 concurrent GET /jobs/{{id}} while a job runs: p50 {p50:.1f} ms, p99 {p99:.1f} ms")

    cancelled = client.post(f"/jobs/{job_id}/cancel")
    assert cancelled.status_code == 200 and cancelled.json()["state"] in ("cancelling", "cancelled")
    job = wait_for(client, job_id, {"cancelled", "succeeded"})
    if job["state"] == "cancelled":  # nothing published for a cancelled job
        from workers.store import open_store

        assert 0 not in open_store(str(server.stores / "e2e" / "d")).epochs()
        assert client.post(f"/jobs/{job_id}/cancel").status_code == 409


# -- the service dies mid-job -----------------------------------------------------------------------------------
def test_a_killed_service_resumes_the_job_on_restart(synthetic_archive: Path, tmp_path: Path) -> None:
    stores = tmp_path / "stores"
    stores.mkdir()
    env = service_env(
        synthetic_archive, stores, tmp_path / "jobs.duckdb", TOKEN,
        ray_num_cpus="1", num_workers="1", progress_interval_s="0.1",
    )  # fmt: skip
    port = free_port()
    url, log = f"http://127.0.0.1:{port}", tmp_path / "service.log"
    proc = start_service(env, port, log)
    try:
        wait_healthy(url, proc, log)
        with httpx.Client(base_url=url, headers=AUTH, timeout=30.0) as client:
            job_id = client.post("/jobs", json=job_body("killed", max_pairs=16)).json()["id"]
            deadline = time.monotonic() + JOB_TIMEOUT_S
            while (job := client.get(f"/jobs/{job_id}").json())["pairs_done"] < 2:
                assert job["state"] in ("queued", "running") and time.monotonic() < deadline, job
                time.sleep(0.1)
        assert job["pairs_done"] < job["pairs_total"] == 16, "the job finished before the kill"
        stop_group(proc, signal.SIGKILL)

        proc = start_service(env, port, log)
        wait_healthy(url, proc, log)
        with httpx.Client(base_url=url, headers=AUTH, timeout=30.0) as client:
            job = wait_for(client, job_id, {"succeeded"})
            events = client.get(f"/jobs/{job_id}/events").json()["events"]
        assert job["attempts"] == 2 and job["pairs_done"] == 16
        assert "resumed" in [e["kind"] for e in events]
        assert store_rows(stores / "killed") == (16, 16)
    finally:
        stop_group(proc, signal.SIGTERM)
