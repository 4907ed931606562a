"""The API against its own OpenAPI document: schemathesis with every check and every phase, stateful included.

A real uvicorn server runs the real app and the real Ray driver (the session's local Ray) over the synthetic
archive. Schemathesis is driven through its Python API the way ``schemathesis run URL --checks all`` drives it:
a config as ``schemathesis.toml`` would hold it, then the engine's phases (examples, coverage, fuzzing,
stateful). The document's own request example (an archive ``kitti`` under the data root) seeds the runs, and
one job of it is committed first, so the links from POST /jobs and GET /stores lead to real jobs and a real
store epoch.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
import schemathesis
from schemathesis.engine import events, from_schema

from tests.service.live_server import serving

TOKEN = "contract-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SEED = 20261214

# A job spec is well formed by the schema and still refused (422) when it names something this server does not
# hold: a path (archive, store, scan cache, checkpoint) outside its roots or missing under them, a split or
# sequence the archive lacks (or a listed pair's frame), a folder archive's pose file it lacks, a shard size
# above the server's limit, labeler options the labeler's config does not have. The schema cannot know the
# server's files, just as it cannot know which job ids exist (a 404 positive_data_acceptance accepts), so POST
# /jobs may answer a schema-valid body with 422 -- but only naming one of these fields, which
# `refusals_name_server_state` below checks on every such answer.
SERVER_STATE_FIELDS = frozenset(
    {
        ("archive_root",),
        ("store",),
        ("cache",),
        ("teacher", "checkpoint"),
        ("segmenter", "checkpoint"),
        ("pairs", "split"),
        ("pairs", "sequences"),
        ("pairs", "listed"),
        ("archive_options", "poses"),
        ("shard_size",),
        ("labeler_options",),
    }
)
JOB_OPERATIONS = {
    "include-path": "/jobs",
    "include-method": "POST",
    "checks": {
        "positive_data_acceptance": {
            "expected-statuses": ["2xx", "3xx", "401", "403", "404", "409", "422", "429"],
        }
    },
}
LINKED = {
    "GET /jobs/{job_id}",
    "GET /jobs/{job_id}/events",
    "POST /jobs/{job_id}/cancel",
    "GET /stores/{name}/epochs/{epoch}/stats",
}


@schemathesis.check
def refusals_name_server_state(ctx: schemathesis.CheckContext, response: Any, case: schemathesis.Case) -> None:
    """A schema-valid job refused with 422 names only fields whose validity depends on the server's files."""
    meta = case.meta
    if case.operation.label != "POST /jobs" or response.status_code != 422 or meta is None:
        return
    if not meta.generation.mode.is_positive:
        return
    named = {tuple(str(p) for p in error["loc"][1:]) for error in response.json()["detail"]}
    unexpected = {loc for loc in named if loc not in SERVER_STATE_FIELDS}
    if unexpected:
        raise AssertionError(f"a schema-valid job was refused on {sorted(unexpected)}: {response.text[:500]}")


@dataclass
class ContractRun:
    failures: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    answers: dict[str, Counter[int]] = field(default_factory=dict)  # operation -> status codes
    through_links: dict[str, Counter[int]] = field(default_factory=dict)  # stateful steps that followed a link
    phases: dict[str, str] = field(default_factory=dict)


def run_contract(url: str, max_examples: int) -> ContractRun:
    """Every phase of schemathesis with every check against ``url``; what failed and what was answered."""
    config = schemathesis.Config.from_dict(
        {
            "seed": SEED,
            # Hypothesis gives up on an operation when it filters out too many of its generated path values (the
            # stats route's name and epoch, in one fresh-clone run): a fact about the generator, not the API
            "suppress-health-check": ["filter_too_much"],
            "headers": AUTH,
            "checks": {"enabled": True},
            "generation": {"max-examples": max_examples, "mode": "all", "database": "none"},
            "cache": {"enabled": False},
            "operations": [JOB_OPERATIONS],
        }
    )
    schema = schemathesis.openapi.from_url(f"{url}/openapi.json", config=config)
    run = ContractRun()
    for event in from_schema(schema).execute():
        if isinstance(event, events.PhaseFinished):
            run.phases[event.phase.name.value] = event.status.value
        elif isinstance(event, events.NonFatalError | events.FatalError):
            run.errors.append(repr(event))
        elif isinstance(event, events.ScenarioFinished):
            _record(run, event)
    return run


def _record(run: ContractRun, event: events.ScenarioFinished) -> None:
    recorder = event.recorder
    for case_id, node in recorder.cases.items():
        interaction = recorder.interactions.get(case_id)
        if interaction is None or interaction.response is None:
            continue
        label, status = node.value.operation.label, interaction.response.status_code
        run.answers.setdefault(label, Counter())[status] += 1
        if node.transition is not None:
            run.through_links.setdefault(label, Counter())[status] += 1
    for nodes in recorder.checks.values():
        for check in nodes:
            if check.failure_info is not None:
                failure = check.failure_info.failure
                run.failures.append(
                    f"[{event.phase.value}] {failure.code} {failure.title} ({check.name}): {failure.message}\n"
                    f"{check.failure_info.code_sample}"
                )


def wait_for(client: httpx.Client, job_id: str, states: set[str], timeout_s: float = 300.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while (job := client.get(f"/jobs/{job_id}").json())["state"] not in states:
        assert time.monotonic() < deadline, f"job {job_id} still {job['state']}: {job}"
        time.sleep(0.2)
    return job


@pytest.fixture(scope="module")
def server(ray_local: None, synthetic_archive: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    from service.app import create_app
    from service.settings import Settings

    base = tmp_path_factory.mktemp("contract")
    (base / "stores").mkdir()
    settings = Settings(
        data_roots=(synthetic_archive,),
        store_roots=(base / "stores",),
        job_db=base / "jobs.duckdb",
        token=TOKEN,
        num_workers=1,
        max_shard_size=2,  # a cancelled job stops after at most two more pairs
        progress_interval_s=0.2,
    )
    with serving(create_app(settings)) as url, httpx.Client(base_url=url, headers=AUTH, timeout=30.0) as client:
        document = client.get("/openapi.json").json()
        example = document["paths"]["/jobs"]["post"]["requestBody"]["content"]["application/json"]["examples"]
        created = client.post("/jobs", json=example["nn"]["value"])
        assert created.status_code == 201, created.text
        assert wait_for(client, created.json()["id"], {"succeeded", "failed"})["state"] == "succeeded"
        yield url
        # the jobs the fuzzer created: stop them before the server goes
        for job in client.get("/jobs", params={"limit": 1000}).json()["jobs"]:
            if job["state"] in ("queued", "running"):
                client.post(f"/jobs/{job['id']}/cancel")
        for job in client.get("/jobs", params={"limit": 1000}).json()["jobs"]:
            wait_for(client, job["id"], {"succeeded", "failed", "cancelled"})


def check_contract(url: str, max_examples: int) -> ContractRun:
    run = run_contract(url, max_examples)
    report = "\n\n".join(run.failures[:20] + run.errors[:5])
    assert not run.failures and not run.errors, f"{len(run.failures)} failures, {len(run.errors)} errors:\n{report}"
    assert run.phases.get("stateful") == "success", run.phases
    assert set(run.answers) >= LINKED | {"POST /jobs", "GET /jobs", "GET /stores"}
    # the stateful phase got from a created job and the store listing to the routes behind the links
    followed = {label for label, statuses in run.through_links.items() if any(200 <= s < 300 for s in statuses)}
    assert followed >= {"GET /jobs/{job_id}", "GET /stores/{name}/epochs/{epoch}/stats"}, run.through_links
    return run


def test_the_api_keeps_its_contract(server: str) -> None:
    check_contract(server, max_examples=5)


@pytest.mark.slow
def test_the_api_keeps_its_contract_at_length(server: str) -> None:
    run = check_contract(server, max_examples=50)
    assert set(run.through_links) >= LINKED, run.through_links
