"""The HTTP layer: auth, validation (4xx naming the field), idempotency, 404/409, health, metrics, docs.

A fake driver stands in for Ray here (``create_app(settings, run_job=...)``); the real one is exercised by
test_service_e2e.py. Jobs run in the app's runner threads exactly as in production.
"""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from schemas.jobs import JobProgress, JobSpec, ShardCounts
from service.app import create_app
from service.jobs import JobTable
from service.settings import Settings, SettingsError

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


class FakeDriver:
    """``run_job`` without Ray: reports progress, then waits for ``release`` (or a cancel) before finishing."""

    def __init__(self, pairs: int = 10, block: bool = False) -> None:
        self.pairs, self.block = pairs, block
        self.release = threading.Event()
        self.started = threading.Event()
        self.calls: list[str] = []

    def __call__(
        self,
        spec: JobSpec,
        job_id: str,
        on_progress: Callable[[JobProgress], None] | None = None,
        should_cancel: Callable[[], bool] | None = None,
        num_workers: int | None = None,
    ) -> JobProgress:
        self.calls.append(job_id)
        shards = -(-self.pairs // 2)
        running = JobProgress(
            state="running", shards=ShardCounts(pending=shards - 1, committed=1), pairs_total=self.pairs, pairs_done=2
        )
        if on_progress is not None:
            on_progress(running)
        self.started.set()
        while self.block and not self.release.is_set():
            if should_cancel is not None and should_cancel():
                return running.model_copy(update={"state": "cancelled"})
            time.sleep(0.01)
        return JobProgress(
            state="succeeded",
            shards=ShardCounts(committed=shards),
            pairs_total=self.pairs,
            pairs_done=self.pairs,
            pairs_failed=1,
            pairs_per_second=5.0,
            cache_hits=7,
            cache_replaced=1,
        )


@pytest.fixture
def roots(synthetic_archive: Path, tmp_path: Path) -> dict[str, Path]:
    other = tmp_path / "data2"
    (other / "empty").mkdir(parents=True)
    outside = tmp_path / "outside"
    outside.mkdir()
    (other / "escape").symlink_to(outside, target_is_directory=True)
    stores = tmp_path / "stores"
    stores.mkdir()
    (stores / "escape").symlink_to(outside, target_is_directory=True)
    return {"archive": synthetic_archive, "data2": other, "stores": stores, "outside": outside, "tmp": tmp_path}


def make_settings(roots: dict[str, Path], **overrides: Any) -> Settings:
    values: dict[str, Any] = {
        "data_roots": (roots["archive"], roots["data2"]),
        "store_roots": (roots["stores"],),
        "job_db": roots["tmp"] / "jobs.duckdb",
        "token": TOKEN,
        "max_shard_size": 64,
        "progress_interval_s": 0.0,
    }
    return Settings(**(values | overrides))


@pytest.fixture
def driver() -> FakeDriver:
    return FakeDriver()


@pytest.fixture
def client(roots: dict[str, Path], driver: FakeDriver) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(roots), run_job=driver), headers=AUTH) as test_client:
        yield test_client
    driver.release.set()


def job_body(**overrides: Any) -> dict[str, Any]:
    body: dict[str, Any] = {
        "dataset": "kitti",
        "archive_root": "kitti",
        "pairs": {"protocol": "train", "split": "test", "max_pairs": 4},
        "teacher": {"version": "t0", "small": True},
        "labeler": "nn",
        "store": "s1",
        "shard_size": 2,
    }
    return body | overrides


def wait_state(client: TestClient, job_id: str, states: set[str], timeout_s: float = 10.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        job = client.get(f"/jobs/{job_id}").json()
        if job["state"] in states:
            return job
        assert time.monotonic() < deadline, f"job {job_id} stayed {job['state']}"
        time.sleep(0.02)


# -- settings ----------------------------------------------------------------------------------------------------
def test_settings_from_env(tmp_path: Path) -> None:
    env = {
        "CAESAR_DATA_ROOTS": f"{tmp_path}/a:{tmp_path}/b",
        "CAESAR_STORE_ROOTS": str(tmp_path / "s"),
        "CAESAR_JOB_DB": str(tmp_path / "jobs.duckdb"),
        "CAESAR_TOKEN": TOKEN,
        "CAESAR_READ_AUTH": "true",
        "CAESAR_MAX_SHARD_SIZE": "32",
    }
    settings = Settings.from_env(env)
    assert settings.data_roots == (tmp_path / "a", tmp_path / "b") and settings.read_auth
    assert Settings.from_env({k: v for k, v in env.items() if k != "CAESAR_READ_AUTH"}).read_auth  # the default
    assert not Settings.from_env(env | {"CAESAR_READ_AUTH": "0"}).read_auth
    assert settings.max_shard_size == 32 and settings.ray_address == "local"
    with pytest.raises(SettingsError, match="CAESAR_MAX_SHARD_SIZE"):
        Settings.from_env(env | {"CAESAR_MAX_SHARD_SIZE": "lots"})
    with pytest.raises(SettingsError, match="CAESAR_TOKEN"):
        Settings.from_env({k: v for k, v in env.items() if k != "CAESAR_TOKEN"})
    with pytest.raises(SettingsError, match="CAESAR_STORE_ROOTS"):
        Settings.from_env({k: v for k, v in env.items() if k != "CAESAR_STORE_ROOTS"})


# -- system routes -----------------------------------------------------------------------------------------------
def test_health_docs_and_openapi(client: TestClient) -> None:
    health = client.get("/healthz")
    assert health.status_code == 200 and health.json()["status"] == "ok"
    assert health.json()["runner_threads"] == 1
    assert client.get("/docs").status_code == 200 and "swagger" in client.get("/docs").text.lower()
    spec = client.get("/openapi.json").json()
    assert {"/jobs", "/jobs/{job_id}", "/jobs/{job_id}/cancel", "/jobs/{job_id}/events", "/stores"} <= set(
        spec["paths"]
    )
    assert "/stores/{name}/epochs/{epoch}/stats" in spec["paths"]


def test_the_document_links_a_job_to_its_routes_and_the_stores_to_the_stats(client: TestClient) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    operations = {op["operationId"] for ops in paths.values() for op in ops.values()}
    for status in ("201", "200"):
        links = paths["/jobs"]["post"]["responses"][status]["links"]
        assert {link["operationId"] for link in links.values()} == {"get_job", "job_events", "cancel_job"}
        assert all(link["parameters"] == {"job_id": "$response.body#/id"} for link in links.values())
    (stats,) = paths["/stores"]["get"]["responses"]["200"]["links"].values()
    assert stats["operationId"] == "get_epoch_stats" and set(stats["parameters"]) == {"name", "epoch"}
    assert operations >= {"get_job", "job_events", "cancel_job", "get_epoch_stats"}


def test_an_unsupported_method_lists_every_method_of_the_path(client: TestClient) -> None:
    response = client.delete("/jobs")
    assert response.status_code == 405 and set(response.headers["allow"].split(", ")) >= {"GET", "POST"}


# -- auth --------------------------------------------------------------------------------------------------------
GUARDED = [
    ("POST", "/jobs"),
    ("POST", "/jobs/abc/cancel"),
    ("GET", "/jobs"),
    ("GET", "/jobs/abc"),
    ("GET", "/jobs/abc/events"),
    ("GET", "/stores"),
    ("GET", "/stores/s1/epochs/0/stats"),
]


def security_by_route(client: TestClient) -> dict[tuple[str, str], bool]:
    """(method, path) -> whether the document declares the bearer token (and its 401 / 403) there."""
    found = {}
    for path, operations in client.get("/openapi.json").json()["paths"].items():
        for method, operation in operations.items():
            declared = operation.get("security") == [{"HTTPBearer": []}]
            assert declared == ({"401", "403"} <= set(operation["responses"])), (method, path)
            found[(method.upper(), path)] = declared
    return found


def test_every_route_but_the_probes_needs_the_token_by_default(client: TestClient) -> None:
    bare = TestClient(client.app)  # no Authorization header
    for method, path in GUARDED:
        missing = bare.request(method, path, json=job_body() if path == "/jobs" else None)
        assert missing.status_code == 401 and missing.headers["www-authenticate"] == "Bearer", (method, path)
        wrong = bare.request(method, path, headers={"Authorization": "Bearer not-the-token"})
        assert wrong.status_code == 403, (method, path)
        assert bare.request(method, path, headers={"Authorization": f"Basic {TOKEN}"}).status_code == 401
    assert bare.get("/healthz").status_code == 200 and bare.get("/metrics").status_code == 200
    declared = security_by_route(client)
    assert not declared.pop(("GET", "/healthz")) and not declared.pop(("GET", "/metrics"))
    assert all(declared.values()), declared


def test_read_auth_off_opens_the_read_routes_and_the_document_says_so(
    roots: dict[str, Path], driver: FakeDriver
) -> None:
    with TestClient(create_app(make_settings(roots, read_auth=False), run_job=driver)) as bare:
        assert bare.get("/jobs").status_code == 200 and bare.get("/stores").status_code == 200
        assert bare.get("/jobs/abc").status_code == 404
        assert bare.post("/jobs", json=job_body()).status_code == 401
        declared = security_by_route(bare)
    assert {route for route, guarded in declared.items() if guarded} == {
        ("POST", "/jobs"),
        ("POST", "/jobs/{job_id}/cancel"),
    }


def test_without_a_token_nothing_is_guarded_or_declared(roots: dict[str, Path], driver: FakeDriver) -> None:
    with TestClient(create_app(make_settings(roots, token=None, no_auth=True), run_job=driver)) as bare:
        assert bare.get("/jobs").status_code == 200
        assert bare.post("/jobs", json=job_body()).status_code == 201
        assert not any(security_by_route(bare).values())


# -- validation --------------------------------------------------------------------------------------------------
BAD_SPECS: list[tuple[str, dict[str, Any], str]] = [
    ("unknown dataset", {"dataset": "waymo"}, "dataset"),
    ("missing archive", {"archive_root": "no-such-archive"}, "archive_root"),
    ("dot-dot escape", {"archive_root": "kitti/../../../../etc"}, "archive_root"),
    ("absolute outside", {"archive_root": "/etc"}, "archive_root"),
    ("symlink escape", {"archive_root": "escape"}, "archive_root"),
    ("not an archive", {"archive_root": "empty"}, "archive_root"),
    ("unknown sequence", {"pairs": {"split": "test", "sequences": ["99"]}}, "sequences"),
    ("shard size beyond the max", {"shard_size": 65}, "shard_size"),
    ("shard size zero", {"shard_size": 0}, "shard_size"),
    ("unknown labeler", {"labeler": "magic"}, "labeler"),
    ("unknown labeler option", {"labeler_options": {"bogus": 1}}, "labeler_options"),
    ("bad labeler option", {"labeler_options": {"max_labels": 0}}, "labeler_options"),
    ("store outside", {"store": "../elsewhere"}, "store"),
    ("store absolute outside", {"store": "/tmp/caesar-elsewhere"}, "store"),
    ("store symlink escape", {"store": "escape/s"}, "store"),
    ("store root itself", {"store": "."}, "store"),
    ("store in no such user's home", {"store": "~no-such-user-caesar/s"}, "store"),
    ("store URI", {"store": "s3://bucket/labels"}, "store"),
    ("cache outside", {"cache": "../elsewhere"}, "cache"),
    ("cache root itself", {"cache": "."}, "cache"),
    ("bad cache precision", {"cache_precision": "int8"}, "cache_precision"),
    ("teacher checkpoint outside", {"teacher": {"version": "t0", "checkpoint": "/etc/passwd"}}, "checkpoint"),
    ("teacher checkpoint missing", {"teacher": {"version": "t0", "checkpoint": "kitti/none.pt"}}, "checkpoint"),
    ("bad teacher version", {"teacher": {"version": "../x"}}, "version"),
    ("unknown field", {"colour": "red"}, "colour"),
    ("bad device", {"device": "tpu"}, "device"),
    ("listed frame absent", {"pairs": {"listed": [{"sequence": "08", "source": 0, "target": 999}]}}, "listed"),
    ("listed sequence absent", {"pairs": {"listed": [{"sequence": "99", "source": 0, "target": 1}]}}, "listed"),
    ("listed negative frame", {"pairs": {"listed": [{"sequence": "08", "source": -1, "target": 1}]}}, "source"),
    ("folder options on kitti", {"archive_options": {"poses_format": "tum"}}, "archive_options"),
    ("unknown pose format", {"archive_options": {"poses_format": "g2o"}}, "poses_format"),
    ("stride zero", {"pairs": {"stride": 0}}, "stride"),
]


@pytest.mark.parametrize("case, change, field", BAD_SPECS, ids=[c[0] for c in BAD_SPECS])
def test_bad_specs_are_422_naming_the_field(client: TestClient, case: str, change: dict[str, Any], field: str) -> None:
    response = client.post("/jobs", json=job_body(**change))
    assert response.status_code == 422, response.text
    locations = [loc for error in response.json()["detail"] for loc in error["loc"]]
    assert field in locations, (case, response.json())
    assert client.get("/jobs").json()["jobs"] == []


def test_missing_body_and_bad_idempotency_key_are_422(client: TestClient) -> None:
    assert client.post("/jobs").status_code == 422
    assert client.post("/jobs", content=b"{not json", headers={"content-type": "application/json"}).status_code == 422
    bad_key = client.post("/jobs", json=job_body(), headers={"Idempotency-Key": "a b/c"})
    assert bad_key.status_code == 422 and bad_key.json()["detail"][0]["loc"] == ["header", "Idempotency-Key"]


def test_a_body_that_is_not_utf8_is_a_documented_400(client: TestClient) -> None:
    response = client.post("/jobs", content=b'{"store": "\xff"}', headers={"content-type": "application/json"})
    assert response.status_code == 400
    assert "400" in client.get("/openapi.json").json()["paths"]["/jobs"]["post"]["responses"]


def test_a_selection_without_pairs_is_422_naming_what_was_searched(
    client: TestClient, roots: dict[str, Path], koide_folder: Path
) -> None:
    folder = roots["data2"] / "koide"  # two frames 0.5 m apart: no pair 5-50 m apart
    folder.mkdir()
    for file in koide_folder.iterdir():
        shutil.copy(file, folder / file.name)
    body = job_body(
        dataset="folder", archive_root="koide", pairs={"protocol": "eval", "sampler": "dense", "split": None}
    )
    refused = client.post("/jobs", json=body)
    assert refused.status_code == 422, refused.text
    [error] = refused.json()["detail"]
    assert error["loc"] == ["body", "pairs"] and "no pairs in koide" in error["msg"], error
    assert str(roots["data2"]) not in refused.text  # the caller's value, not the server's path
    refused = client.post("/jobs", json=body | {"pairs": {"split": "train"}})  # folders have no splits
    assert refused.status_code == 422 and refused.json()["detail"][0]["loc"] == ["body", "pairs", "split"]
    assert "folder archive koide has no splits" in refused.text and str(roots["data2"]) not in refused.text
    assert client.get("/jobs").json()["jobs"] == []


def test_the_caesar_labeler_needs_a_segmenter_in_the_schema_too(client: TestClient) -> None:
    refused = client.post("/jobs", json=job_body(labeler="caesar", segmenter=None))
    assert refused.status_code == 422 and ["body", "segmenter"] in [e["loc"] for e in refused.json()["detail"]]
    schema = client.get("/openapi.json").json()["components"]["schemas"]["JobSpec"]
    assert schema["if"] == {"properties": {"labeler": {"const": "caesar"}}}
    assert schema["then"]["required"] == ["segmenter"] and schema["then"]["properties"]["segmenter"]["type"] == "object"
    [folder_rule] = schema["allOf"]  # archive options other than the defaults: folder archives only
    assert folder_rule["then"]["properties"]["archive_options"]["properties"]["poses"] == {"type": "null"}
    refused = client.post("/jobs", json=job_body(archive_options={"poses": "poses.tum"}))
    assert refused.status_code == 422 and refused.json()["detail"][0]["loc"] == ["body", "archive_options"]


def test_paths_are_normalised_under_the_roots(client: TestClient, roots: dict[str, Path]) -> None:
    response = client.post("/jobs", json=job_body(archive_root="kitti/./", store="nested/s1"))
    assert response.status_code == 201, response.text
    spec = response.json()["spec"]
    assert spec["archive_root"] == str((roots["archive"] / "kitti").resolve())
    assert spec["store"] == str((roots["stores"] / "nested" / "s1").resolve())


# -- idempotency -------------------------------------------------------------------------------------------------
def test_same_spec_returns_the_same_job(client: TestClient) -> None:
    first = client.post("/jobs", json=job_body())
    second = client.post("/jobs", json=job_body(archive_root=str(Path("kitti"))))
    assert (first.status_code, second.status_code) == (201, 200)
    assert first.json()["id"] == second.json()["id"]
    assert first.headers["location"] == f"/jobs/{first.json()['id']}"
    other = client.post("/jobs", json=job_body(epoch=1))
    assert other.status_code == 201 and other.json()["id"] != first.json()["id"]


def test_idempotency_key_header(client: TestClient) -> None:
    first = client.post("/jobs", json=job_body(), headers={"Idempotency-Key": "run-42"})
    again = client.post("/jobs", json=job_body(epoch=3), headers={"Idempotency-Key": "run-42"})
    assert (first.status_code, again.status_code) == (201, 200)
    assert again.json()["id"] == first.json()["id"] and again.json()["spec"]["epoch"] == 0
    assert first.json()["idempotency_key"] == "run-42"


def test_concurrent_posts_with_one_key_create_one_job(client: TestClient) -> None:
    def post(_: int) -> tuple[int, str]:
        response = client.post("/jobs", json=job_body(), headers={"Idempotency-Key": "concurrent"})
        return response.status_code, response.json()["id"]

    with ThreadPoolExecutor(20) as pool:
        results = list(pool.map(post, range(20)))
    assert sorted(status for status, _ in results) == [200] * 19 + [201]
    assert len({job_id for _, job_id in results}) == 1
    assert len(client.get("/jobs").json()["jobs"]) == 1


def test_the_table_refuses_a_second_job_with_the_same_key(tmp_path: Path) -> None:
    table = JobTable(tmp_path / "jobs.duckdb")
    spec = JobSpec.model_validate(job_body())
    (first, created), (second, again) = table.create(spec, "k"), table.create(spec, "k")
    assert created and not again and first.id == second.id
    import duckdb

    with pytest.raises(duckdb.ConstraintException):
        table._db.execute(
            "INSERT INTO jobs SELECT 'other', idempotency_key, spec, state, progress, cancel_requested, attempts, "
            "created_at, updated_at, started_at, finished_at FROM jobs"
        )
    table.close()


# -- job life cycle, 404 and 409 ---------------------------------------------------------------------------------
def test_a_job_runs_to_success_with_progress_and_events(client: TestClient) -> None:
    job_id = client.post("/jobs", json=job_body()).json()["id"]
    job = wait_state(client, job_id, {"succeeded"})
    assert job["pairs_done"] == job["pairs_total"] == 10 and job["shards"]["committed"] == 5
    assert job["pairs_per_second"] == 5.0 and job["eta_seconds"] is None and job["attempts"] == 1
    assert (job["cache_hits"], job["cache_misses"], job["cache_replaced"]) == (7, 0, 1)  # the job says what it replaced
    events = client.get(f"/jobs/{job_id}/events").json()["events"]
    messages = [(e["kind"], e["message"]) for e in events]
    assert messages[0][0] == "created" and ("state", "running") in messages and ("state", "succeeded") in messages
    assert [e["seq"] for e in events] == sorted(e["seq"] for e in events)
    assert client.get("/jobs", params={"state": "succeeded"}).json()["jobs"][0]["id"] == job_id
    assert client.get("/jobs", params={"state": "failed"}).json()["jobs"] == []


def test_unknown_job_is_404(client: TestClient) -> None:
    assert client.get("/jobs/nope").status_code == 404
    assert client.get("/jobs/nope/events").status_code == 404
    assert client.post("/jobs/nope/cancel").status_code == 404
    assert client.get("/jobs", params={"state": "sleeping"}).status_code == 422


def test_cancel_of_a_finished_job_is_409(client: TestClient) -> None:
    job_id = client.post("/jobs", json=job_body()).json()["id"]
    wait_state(client, job_id, {"succeeded"})
    response = client.post(f"/jobs/{job_id}/cancel")
    assert response.status_code == 409 and "succeeded" in response.json()["detail"]


def test_cancel_of_a_running_job(roots: dict[str, Path]) -> None:
    driver = FakeDriver(block=True)
    with TestClient(create_app(make_settings(roots), run_job=driver), headers=AUTH) as client:
        job_id = client.post("/jobs", json=job_body()).json()["id"]
        assert driver.started.wait(5)
        assert wait_state(client, job_id, {"running"})["pairs_done"] == 2  # the live progress
        cancelling = client.post(f"/jobs/{job_id}/cancel")
        assert cancelling.status_code == 200 and cancelling.json()["state"] in ("cancelling", "cancelled")
        assert wait_state(client, job_id, {"cancelled"})["cancel_requested"]
        kinds = [e["message"] for e in client.get(f"/jobs/{job_id}/events").json()["events"]]
        assert any(m.startswith("cancelling") for m in kinds) and "cancelled" in kinds
        assert client.post(f"/jobs/{job_id}/cancel").status_code == 409


def test_cancel_of_a_queued_job_is_immediate(roots: dict[str, Path]) -> None:
    driver = FakeDriver(block=True)
    with TestClient(create_app(make_settings(roots), run_job=driver), headers=AUTH) as client:
        first = client.post("/jobs", json=job_body()).json()["id"]
        queued = client.post("/jobs", json=job_body(epoch=1)).json()["id"]
        assert driver.started.wait(5)
        response = client.post(f"/jobs/{queued}/cancel")
        assert response.status_code == 200 and response.json()["state"] == "cancelled"
        driver.release.set()
        wait_state(client, first, {"succeeded"})
        assert driver.calls == [first]


def test_a_restarted_service_resumes_unfinished_jobs(roots: dict[str, Path]) -> None:
    settings = make_settings(roots)
    driver = FakeDriver(block=True)
    with TestClient(create_app(settings, run_job=driver), headers=AUTH) as client:
        job_id = client.post("/jobs", json=job_body()).json()["id"]
        assert driver.started.wait(5)
    # a graceful stop leaves it unfinished; a hard kill leaves it 'running': both resume
    table = JobTable(settings.job_db)
    assert table.get(job_id).state == "queued"
    table.update(job_id, state="running")
    cancelling = table.create(JobSpec.model_validate(job_body(epoch=5)), "c")[0].id
    table.update(cancelling, state="cancelling", cancel_requested=True)
    table.close()
    resumed = FakeDriver()
    with TestClient(create_app(settings, run_job=resumed), headers=AUTH) as client:
        job = wait_state(client, job_id, {"succeeded"})
        assert job["attempts"] == 2 and resumed.calls == [job_id]
        assert client.get(f"/jobs/{cancelling}").json()["state"] == "cancelled"
        kinds = [e["kind"] for e in client.get(f"/jobs/{job_id}/events").json()["events"]]
        assert "resumed" in kinds


def test_a_driver_exception_fails_the_job_with_the_error(roots: dict[str, Path]) -> None:
    def broken(spec: JobSpec, job_id: str, **_: Any) -> JobProgress:
        raise ConnectionError("the Ray head is gone")

    with TestClient(create_app(make_settings(roots), run_job=broken), headers=AUTH) as client:
        job_id = client.post("/jobs", json=job_body()).json()["id"]
        job = wait_state(client, job_id, {"failed"})
        assert "the Ray head is gone" in job["error"] and any("Ray head" in e for e in job["errors"])


def test_a_second_service_on_the_same_table_is_refused(roots: dict[str, Path], client: TestClient) -> None:
    import subprocess
    import sys

    code = f"from service.jobs import JobTable\nJobTable({str(roots['tmp'] / 'jobs.duckdb')!r})\n"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode != 0 and "--workers" in result.stderr


# -- stores and metrics ------------------------------------------------------------------------------------------
def test_store_routes_without_stores(client: TestClient) -> None:
    assert client.get("/stores").json() == {"stores": []}
    assert client.get("/stores/s1/epochs/0/stats").status_code == 404
    assert client.get("/stores/..%2F..%2Fetc/epochs/0/stats").status_code == 404
    assert client.get("/stores/escape/epochs/0/stats").status_code == 404
    assert client.get("/stores/s1/epochs/-1/stats").status_code == 422


def test_metrics_expose_jobs_pairs_and_latency(client: TestClient) -> None:
    job_id = client.post("/jobs", json=job_body()).json()["id"]
    wait_state(client, job_id, {"succeeded"})
    text = client.get("/metrics").text
    assert 'caesar_jobs{state="succeeded"} 1.0' in text and 'caesar_jobs{state="running"} 0.0' in text
    assert "caesar_jobs_submitted_total 1.0" in text
    assert "caesar_pairs_labeled_total 10.0" in text and "caesar_pairs_failed_total 1.0" in text
    assert 'caesar_http_request_duration_seconds_count{method="GET",route="/jobs/{job_id}",status="200"}' in text


# -- training runs and the dashboard's files ---------------------------------------------------------------------
def test_runs_list_the_training_folders_with_their_epochs_and_plots(client: TestClient, roots: dict[str, Path]) -> None:
    from tests.service.training_runs import write_training_run

    write_training_run(roots["stores"] / "runs" / "demo")
    (roots["stores"] / "half").mkdir()
    (roots["stores"] / "half" / "loop.json").write_text('{"records": [')  # being written: left out
    write_training_run(roots["outside"] / "elsewhere")  # reachable only through the escaping symlink
    runs = client.get("/runs").json()["runs"]
    assert [(r["name"], r["epochs"]) for r in runs] == [("runs/demo", 3)]
    epochs = client.get("/runs/runs/demo/epochs").json()
    assert [r["epoch"] for r in epochs["records"]] == [0, 1, 2]
    assert epochs["records"][0]["loss_spd"] is None and epochs["records"][1]["loss_spd"] == 0.4  # NaN is null
    assert epochs["plots"] == ["average_rank.png", "label_inlier_ratio.png"]
    png = client.get("/runs/runs/demo/plots/average_rank.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png" and png.content[:4] == b"\x89PNG"
    assert client.get("/runs/runs/demo/plots/rr_per_bin.png").status_code == 404  # written after the evaluation
    assert client.get("/runs/runs/demo/plots/passwd").status_code == 422
    assert client.get("/runs/half/epochs").status_code == 404
    assert client.get("/runs/escape/elsewhere/epochs").status_code == 404
    assert client.get("/runs/~no-such-user-caesar/plots/average_rank.png").status_code == 404
    assert TestClient(client.app).get("/runs").status_code == 401


def test_the_dashboard_is_served_with_a_strict_content_security_policy(client: TestClient) -> None:
    bare = TestClient(client.app)  # the page holds no data: no token needed to load it
    page = bare.get("/ui")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "script-src 'self'" in page.headers["content-security-policy"] and "/ui/app.js" in page.text
    assert bare.get("/ui/app.js").headers["content-type"].startswith("text/javascript")
    assert bare.get("/ui/style.css").headers["content-type"].startswith("text/css")
    assert bare.get("/ui/settings.py").status_code == 404
    assert bare.get("/", follow_redirects=False).headers["location"] == "/ui"
    assert "/ui" not in client.get("/openapi.json").json()["paths"]
