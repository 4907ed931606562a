"""A multi-node Ray cluster (``ray.cluster_utils.Cluster``) in its own process, driven over stdin/stdout.

A process can hold one Ray connection, and the test session already holds the local Ray, so the fault tests
talk to this harness instead: ``python -m tests.workers.fault_harness`` starts a head node without CPUs (the
driver's) and two 1-CPU worker nodes (one labeler actor each), prints ``{"ready": ...}``, then runs one JSON
command per input line and answers one JSON line:

    {"scenario": "remove_node" | "kill_actor" | "kill_driver" | "none", "spec": {...JobSpec...}, "job_id": "..."}

Each scenario runs the job, injects its fault once a shard has committed, lets the job finish, and reports
the shards committed before the fault with their labeling attempts, the store after the job, and the driver's
report. "none" injects nothing and reports no "before": the test injects its own fault (an S3 endpoint going
away) and takes that snapshot itself. EOF or
``{"quit": true}`` shuts the cluster down.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

COMMIT_WAIT_S = 240.0  # for the first commit of a job (actor start-up included)
WORKER_NODES = 2


def main() -> int:
    import ray
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
    workers = [cluster.add_node(num_cpus=1) for _ in range(WORKER_NODES)]
    cluster.wait_for_nodes()
    ray.init(address=cluster.address, namespace="caesar")
    reply({"ready": True, "address": cluster.address})
    try:
        for line in sys.stdin:
            command = json.loads(line)
            if command.get("quit"):
                break
            try:
                workers = [w for w in workers if w in cluster.worker_nodes]
                while len(workers) < WORKER_NODES:  # nodes removed by an earlier scenario come back
                    workers.append(cluster.add_node(num_cpus=1))
                cluster.wait_for_nodes()
                reply(run_scenario(cluster, workers, command))
            except Exception as error:  # report, keep serving
                reply({"error": f"{type(error).__name__}: {error}"})
    finally:
        ray.shutdown()
        cluster.shutdown()
    return 0


def run_scenario(cluster: Any, workers: list[Any], command: dict[str, Any]) -> dict[str, Any]:
    from schemas.jobs import JobSpec

    spec = JobSpec.model_validate(command["spec"])
    job_id, scenario = command["job_id"], command["scenario"]
    if scenario == "kill_driver":
        return kill_driver(cluster.address, spec, job_id)
    outcome: dict[str, Any] = {}
    thread = threading.Thread(target=run_in_thread, args=(spec, job_id, outcome))
    thread.start()
    if scenario == "none":  # the test injects its own fault and takes its own snapshot of the store then
        thread.join()
        return outcome if "error" in outcome else {"after": after_the_job(spec), "report": outcome["report"]}
    before = snapshot(wait_for_commit(spec, thread), spec.epoch)
    if scenario == "remove_node":
        cluster.remove_node(workers[-1], allow_graceful=False)
    elif scenario == "kill_actor":
        import ray

        names = [n for n in ray.util.list_named_actors() if n.startswith(f"caesar-labeler-{job_id}-")]
        ray.kill(ray.get_actor(sorted(names)[0]), no_restart=True)
    else:
        raise ValueError(f"unknown scenario {scenario!r}")
    thread.join()
    if "error" in outcome:
        return outcome
    return {"before": before, "after": after_the_job(spec), "report": outcome["report"]}


def after_the_job(spec: Any) -> dict[str, Any]:
    """The store's snapshot once the job has ended, waiting while its bucket is unreachable (a test may have
    taken the endpoint away)."""
    from pipeline.objstore import ObjectStoreUnavailableError
    from workers.store import open_store

    deadline = time.monotonic() + COMMIT_WAIT_S
    while True:
        try:
            return snapshot(open_store(spec.store), spec.epoch)
        except ObjectStoreUnavailableError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def kill_driver(address: str, spec: Any, job_id: str) -> dict[str, Any]:
    """Run the driver as its own process, SIGKILL it after a commit, then run the job again here."""
    from workers.driver import execute_job
    from workers.store import open_store

    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        f.write(spec.model_dump_json())
    command = [sys.executable, "-m", "workers.driver", "--spec", f.name, "--job-id", job_id, "--address", address]
    driver = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        store = wait_for_commit(spec, driver)
        before = snapshot(store, spec.epoch)
        os.kill(driver.pid, signal.SIGKILL)
    finally:
        driver.kill()
        driver.wait()
        Path(f.name).unlink()
    rerun = execute_job(spec, job_id, num_workers=2)
    return {"before": before, "after": snapshot(open_store(spec.store), spec.epoch), "report": summary(rerun)}


def run_in_thread(spec: Any, job_id: str, outcome: dict[str, Any]) -> None:
    from workers.driver import execute_job

    try:
        outcome["report"] = summary(execute_job(spec, job_id, num_workers=2))
    except Exception as error:
        outcome["error"] = f"{type(error).__name__}: {error}"


def wait_for_commit(spec: Any, runner: threading.Thread | subprocess.Popen[bytes]) -> Any:
    """The store, once its epoch has a commit record (the job is mid-way)."""
    from pipeline.objstore import ObjectStoreUnavailableError
    from workers.store import StoreNotFoundError, open_store

    deadline = time.monotonic() + COMMIT_WAIT_S
    while time.monotonic() < deadline:
        alive = runner.is_alive() if isinstance(runner, threading.Thread) else runner.poll() is None
        try:
            store = open_store(spec.store)
            if store.commit_records(spec.epoch):
                return store
        except (StoreNotFoundError, ObjectStoreUnavailableError):  # not yet written, or the endpoint is away
            pass
        if not alive:
            raise RuntimeError("the job ended before its first commit")
        time.sleep(0.05)
    raise TimeoutError(f"no shard committed within {COMMIT_WAIT_S} s")


def snapshot(store: Any, epoch: int) -> dict[str, Any]:
    records = store.commit_records(epoch)
    return {
        "committed": {str(s): {"attempt": r.attempt, "file": r.file} for s, r in records.items()},
        "attempts": {str(s): a for s, a in store.attempts(epoch).items()},
        "epochs": store.epochs(),
    }


def summary(report: Any) -> dict[str, Any]:
    return {
        "state": report.progress.state,
        "error": report.progress.error,
        "pairs_done": report.progress.pairs_done,
        "replaced_actors": report.replaced_actors,
        "resumed_shards": report.resumed_shards,
        "attempts": {str(s): n for s, n in report.attempts.items()},
        "max_in_flight": report.max_in_flight,
        "in_flight_bound": report.in_flight_bound,
    }


def reply(message: dict[str, Any]) -> None:
    print("HARNESS " + json.dumps(message), flush=True)


if __name__ == "__main__":
    sys.exit(main())
