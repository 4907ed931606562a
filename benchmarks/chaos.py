"""Faults at random over labeling jobs and the service, then the invariants a user relies on.

One seeded run, bounded in time:

- a moto S3 server on 127.0.0.1 holds the archive and every label store, reached through an ``EndpointProxy``
  that the injector takes away for a few seconds (the data behind it stays);
- a multi-node Ray (``ray.cluster_utils.Cluster``: a head without CPUs and two 1-CPU worker nodes) runs a stream
  of labeling jobs (``nn``, ``eyoc`` and ``caesar`` with small settings), one at a time, each rerun as the same job
  while it fails;
- beside it, a real ``caesar serve`` with its own local Ray takes a second stream of jobs over HTTP; each is
  submitted with an idempotency key and submitted again after every restart (the same job must come back), and
  submitted anew (a new key over the same store) after a failure;
- an injector draws faults from a seeded schedule: SIGKILL of the service (restarted at once), ``ray.kill`` of a
  labeler actor, removal of a worker node (a new one joins seconds later), the S3 endpoint away for a few seconds.
  Faults overlap: a node or the endpoint can be away while the next fault comes.

First, each kind of job runs once without faults: the reference labels and the fault-free throughput. At the end
the run checks, per job, and prints as a table: every submitted job ended (succeeded, or failed with a reason and
then succeeded when rerun); every pair of every committed epoch appears exactly once with the reference's labels
(status and pose within tolerance everywhere; every label column equal where the labeler is deterministic); the
store holds nothing outside its commit protocol; the service's job table agrees with the manifests. Exit status 0
only when every invariant holds.

    python benchmarks/chaos.py --minutes 10 --seed 1
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from results import ResultFile, add_json_argument

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for the tests' servers
from tests import s3_server
from tests.service import live_server

TOKEN = "chaos-token-0123456789"
LABELERS = ("nn", "eyoc", "caesar")
DETERMINISTIC = ("nn",)  # labelers whose rows are equal run to run; the others are compared by status and pose
LABEL_COLUMNS = ("status", "n_labels", "source_index", "target_index", "weights", "T_target_source")
FAST_OPTIONS: dict[str, dict[str, Any]] = {
    "nn": {"max_labels": 300},
    "eyoc": {"sc2": {"max_correspondences": 300}, "nn_points": 1000},
    "caesar": {"satr": {"steps_per_iteration": 2, "max_iterations": 1}, "rls": {"sc2": {"max_correspondences": 300}}},
}
POSE_TOLERANCE = (1e-3, 1e-3)  # (rotation entries, translation m) between a chaos run's pose and the reference's
FAULT_KINDS = ("kill_service", "kill_actor", "node_cycle", "s3_outage")
JOB_TIMEOUT_S = 600.0


@dataclass
class JobRecord:
    """One submitted job and what it went through."""

    name: str
    labeler: str
    store: str
    via: str  # "cluster" or "service"
    runs: list[str] = field(default_factory=list)  # final state of each run ("failed: reason" for failures)
    retries: int = 0  # shard labeling calls beyond one per shard
    blocked_s: float = 0.0  # longest time without progress while running
    pairs: int = 0
    job_id: str = ""
    resubmits: int = 0
    same_id_on_resubmit: bool = True

    @property
    def succeeded(self) -> bool:
        return bool(self.runs) and self.runs[-1] == "succeeded"


class Progress:
    """The longest gap between two increases of pairs_done, fed by progress updates."""

    def __init__(self) -> None:
        self.last_change = time.monotonic()
        self.done = -1
        self.longest = 0.0

    def update(self, pairs_done: int) -> None:
        now = time.monotonic()
        if pairs_done != self.done:
            self.done = pairs_done
            self.last_change = now
        self.longest = max(self.longest, now - self.last_change)


class Service:
    """``caesar serve`` as a process group (its local Ray included), restartable on the same job table."""

    def __init__(self, env: dict[str, str], log: Path) -> None:
        self.env, self.log = env, log
        self.port = live_server.free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.lock = threading.Lock()
        self.up = threading.Event()
        self.process = self.start()

    def start(self) -> Any:
        process = live_server.start_service(self.env, self.port, self.log)
        live_server.wait_healthy(self.url, process, self.log, timeout_s=180.0)
        self.up.set()
        return process

    def kill_and_restart(self) -> None:
        with self.lock:
            self.up.clear()
            live_server.stop_group(self.process, signal.SIGKILL)
            self.process = self.start()

    def stop(self) -> None:
        live_server.stop_group(self.process, signal.SIGTERM)


class World:
    """The S3 server behind its proxy, the multi-node cluster and the service."""

    def __init__(self, work: Path, seed: int) -> None:
        os.environ[s3_server.PORT_ENV] = str(s3_server.free_port())  # a server of its own, whatever the caller runs
        s3_server.configure_environment()
        self.moto_port = int(os.environ[s3_server.PORT_ENV])
        self.moto = s3_server.start_moto(self.moto_port, work / "moto.log")
        self.proxy = s3_server.EndpointProxy(s3_server.free_port(), self.moto_port)
        self.proxy.start()
        self.proxy_lock = threading.Lock()
        os.environ["AWS_ENDPOINT_URL"] = f"http://127.0.0.1:{self.proxy.port}"  # before Ray: workers inherit it
        # a short deadline per request, so an outage reaches the driver, whose shard deadline carries the job over
        os.environ["CAESAR_OBJECT_IO_DEADLINE_S"] = "3"
        self.bucket = s3_server.new_bucket("chaos")
        self.archive = s3_server.upload_tree(synthetic_archive(work), self.bucket, "lidar/kitti")
        self.cluster, self.nodes, self.node_lock = start_cluster()
        data, stores = work / "data", work / "stores"
        data.mkdir()
        stores.mkdir()
        env = live_server.service_env(data, stores, work / "jobs.duckdb", TOKEN, ray_num_cpus="1", num_workers="1")
        env["CAESAR_DATA_ROOTS"] = f"{data},s3://{self.bucket}/lidar"
        env["CAESAR_STORE_ROOTS"] = f"{stores},s3://{self.bucket}/labels"
        env["CAESAR_PROGRESS_INTERVAL_S"] = "0.2"
        self.service = Service(env, work / "service.log")

    def close(self) -> None:
        import ray

        self.service.stop()
        ray.shutdown()
        self.cluster.shutdown()
        self.proxy.stop()
        s3_server.stop(self.moto)


def synthetic_archive(work: Path) -> Path:
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    config = SynthConfig(seed=7, layouts=("kitti",), sequences=(SynthSequence(name="08", split="test", frames=40),))
    synthesize(work / "synth", config)
    return work / "synth" / "kitti"


def start_cluster() -> tuple[Any, list[Any], threading.Lock]:
    import ray
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
    nodes = [cluster.add_node(num_cpus=1) for _ in range(2)]
    cluster.wait_for_nodes()
    ray.init(address=cluster.address, namespace="caesar", log_to_driver=False)
    return cluster, nodes, threading.Lock()


def job_spec(archive: str, store: str, labeler: str, pairs: int) -> Any:
    from schemas.jobs import JobSpec, PairSelection, SegmenterSpec, TeacherSpec

    return JobSpec(
        dataset="kitti",
        archive_root=archive,
        pairs=PairSelection(protocol="eval", sampler="dense", split="test", max_pairs=pairs),
        teacher=TeacherSpec(version="t0", small=True),
        labeler=labeler,
        segmenter=SegmenterSpec(name="oracle") if labeler == "caesar" else None,
        labeler_options=FAST_OPTIONS[labeler],
        store=store,
        shard_size=2,
        max_retries=1,
        retry_deadline_s=120.0,
    )


# ---- jobs ------------------------------------------------------------------------------------------------------


def run_on_cluster(spec: Any, record: JobRecord, max_runs: int = 4) -> None:
    """The job on the cluster, rerun as the same job (it resumes) while it fails."""
    from workers.driver import execute_job

    progress = Progress()
    while len(record.runs) < max_runs:
        report = execute_job(spec, record.job_id, on_progress=lambda p: progress.update(p.pairs_done), num_workers=2)
        record.retries += sum(report.attempts.values()) - len(report.attempts)
        state = report.progress.state
        record.runs.append("succeeded" if state == "succeeded" else f"{state}: {report.progress.error[:300]}")
        record.pairs = report.progress.pairs_done
        if state == "succeeded":
            break
    record.blocked_s = progress.longest


def run_on_service(world: World, body: dict[str, Any], record: JobRecord, key: str) -> None:
    """Submit with an idempotency key and follow the job; after a restart submit again (the same job must answer);
    after a failure submit a rerun (a new key over the same store, which resumes the epoch)."""
    import httpx

    progress = Progress()
    deadline = time.monotonic() + JOB_TIMEOUT_S
    run_id = ""  # the job of the current run, once submitted
    needs_post = True
    job: dict[str, Any] = {"pairs_done": 0, "attempts": 1}
    while time.monotonic() < deadline and len(record.runs) < 4:
        world.service.up.wait(timeout=200)
        headers = {"Authorization": f"Bearer {TOKEN}", "Idempotency-Key": f"{key}-run{len(record.runs)}"}
        try:
            with httpx.Client(base_url=world.service.url, headers=headers, timeout=10.0) as client:
                if needs_post:
                    answer = client.post("/jobs", json=body)
                    answer.raise_for_status()
                    if run_id:  # a resubmit after a restart: the idempotency key must find the same job
                        record.resubmits += 1
                        record.same_id_on_resubmit &= answer.json()["id"] == run_id
                    run_id = record.job_id = answer.json()["id"]
                    needs_post = False
                job = client.get(f"/jobs/{run_id}").json()
        except httpx.HTTPError:  # the service is down: submit again once it is back
            needs_post = True
            time.sleep(0.5)
            continue
        progress.update(int(job["pairs_done"]))
        if job["state"] == "succeeded":
            record.runs.append("succeeded")
            break
        if job["state"] in ("failed", "cancelled"):
            record.runs.append(f"{job['state']}: {str(job['error'])[:300]}")
            run_id, needs_post = "", True
        time.sleep(0.25)
    record.pairs = int(job["pairs_done"])
    record.retries = max(0, int(job.get("attempts", 1)) - 1)
    record.blocked_s = progress.longest


# ---- faults ----------------------------------------------------------------------------------------------------


class Injector:
    """Faults drawn from a seeded schedule until ``stop_at``, on the main thread (Ray's ``Cluster`` adds nodes only
    there). A node comes back and the endpoint returns a few seconds after they went, while the next faults come:
    faults overlap."""

    def __init__(self, world: World, rng: random.Random, stop_at: float, mean_gap_s: float) -> None:
        self.world, self.rng, self.stop_at, self.mean_gap_s = world, rng, stop_at, mean_gap_s
        self.injected: Counter[str] = Counter()
        self.skipped: Counter[str] = Counter()  # drawn, but nothing to hit (no labeler actor alive)
        self.helpers: list[threading.Thread] = []
        self.nodes_back_at: list[float] = []  # when each removed node is replaced by a new one

    def run(self) -> None:
        next_fault = time.monotonic() + self.gap()
        while time.monotonic() < self.stop_at or self.nodes_back_at:
            now = time.monotonic()
            for at in [t for t in self.nodes_back_at if t <= now]:
                self.nodes_back_at.remove(at)
                with self.world.node_lock:
                    self.world.nodes.append(self.world.cluster.add_node(num_cpus=1))
            if now >= next_fault and now < self.stop_at:
                self.inject(self.rng.choice(FAULT_KINDS), self.rng.uniform(2.0, 6.0))
                next_fault = now + self.gap()
            time.sleep(0.1)
        for helper in self.helpers:
            helper.join()

    def gap(self) -> float:
        return self.rng.uniform(0.5, 1.5) * self.mean_gap_s

    def inject(self, kind: str, seconds: float) -> None:
        if kind == "kill_actor":
            if not self.kill_actor():
                self.skipped[kind] += 1
                return
        elif kind == "node_cycle":
            with self.world.node_lock:
                if not self.world.nodes:  # both away already
                    self.skipped[kind] += 1
                    return
                self.world.cluster.remove_node(self.world.nodes.pop(0), allow_graceful=False)
            self.nodes_back_at.append(time.monotonic() + seconds)
        else:  # a restart or an outage takes seconds: beside the schedule
            target = self.world.service.kill_and_restart if kind == "kill_service" else self.s3_outage
            helper = threading.Thread(target=target, args=() if kind == "kill_service" else (seconds,), daemon=True)
            helper.start()
            self.helpers.append(helper)
        self.injected[kind] += 1

    def kill_actor(self) -> bool:
        import ray

        names = sorted(n for n in ray.util.list_named_actors() if n.startswith("caesar-labeler-"))
        if not names:
            return False
        try:
            ray.kill(ray.get_actor(self.rng.choice(names)), no_restart=True)
        except ValueError:  # gone meanwhile
            return False
        return True

    def s3_outage(self, seconds: float) -> None:
        with self.world.proxy_lock:  # overlapping outages join into one
            self.world.proxy.stop()
            time.sleep(seconds)
            self.world.proxy.start()


# ---- invariants ------------------------------------------------------------------------------------------------


def reference_rows(store: str) -> dict[str, dict[str, Any]]:
    from workers.store import open_store

    table = open_store(store).epoch(0).read(columns=["pair_id", *LABEL_COLUMNS])
    return {row["pair_id"]: row for row in table.to_pylist()}


def rows_problem(store: str, reference: dict[str, dict[str, Any]], deterministic: bool) -> str:
    """'' when the epoch holds each reference pair exactly once with the reference's labels, else what differs."""
    from workers.store import open_store

    table = open_store(store).epoch(0).read(columns=["pair_id", *LABEL_COLUMNS])
    ids = table.column("pair_id").to_pylist()
    if len(ids) != len(set(ids)):
        return f"{len(ids) - len(set(ids))} duplicated pairs"
    if set(ids) != set(reference):
        return f"{len(set(reference) - set(ids))} pairs lost, {len(set(ids) - set(reference))} pairs not planned"
    for row in table.to_pylist():
        want = reference[row["pair_id"]]
        if row["status"] != want["status"]:
            return f"{row['pair_id']}: status {row['status']} (reference {want['status']})"
        got_t, want_t = np.reshape(row["T_target_source"], (4, 4)), np.reshape(want["T_target_source"], (4, 4))
        rotation, translation = POSE_TOLERANCE  # a labeler without a pose stores NaN: equal to NaN here
        if not (
            np.allclose(got_t[:3, :3], want_t[:3, :3], rtol=0, atol=rotation, equal_nan=True)
            and np.allclose(got_t[:3, 3], want_t[:3, 3], rtol=0, atol=translation, equal_nan=True)
        ):
            return f"{row['pair_id']}: pose differs from the reference"
        differ = [c for c in LABEL_COLUMNS if not same_values(row[c], want[c])]
        if deterministic and differ:
            return f"{row['pair_id']}: {', '.join(differ)} differ from the reference"
    return ""


def same_values(a: Any, b: Any) -> bool:
    """Equal, NaN equal to NaN (numbers and lists of numbers), else ``==``."""
    if isinstance(a, str) or isinstance(b, str):
        return bool(a == b)
    return bool(np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float), equal_nan=True))


def orphans(store: str) -> list[str]:
    """Objects of the store outside its commit protocol: data files neither in the manifest nor in a commit
    record (a committed epoch keeps only its manifest's files), anything else but the protocol's records."""
    from pipeline import objstore
    from workers.store import open_store

    opened = open_store(store)
    manifest = opened.epoch(0).manifest
    listed = {f.path for f in manifest.files}
    known = {"_store.json"}
    found = []
    for path in objstore.list_files(store):
        if path in known or path in listed:
            continue
        if path.startswith("_epochs/epoch=0/") and path.endswith(".json"):
            continue  # claim, commit records, attempt markers, manifest
        found.append(path)
    return found


def service_agrees(world: World, record: JobRecord) -> str:
    """'' when the service's job row matches the store's manifest, else what differs."""
    import httpx

    from workers.store import open_store

    with httpx.Client(base_url=world.service.url, headers={"Authorization": f"Bearer {TOKEN}"}) as client:
        job = client.get(f"/jobs/{record.job_id}").json()
    manifest = open_store(record.store).epoch(0).manifest
    if (job["state"] == "succeeded") != manifest.complete:
        return f"job {job['state']}, manifest complete={manifest.complete}"
    if job["pairs_done"] != manifest.rows or job["pairs_total"] != manifest.rows:
        return f"job pairs_done={job['pairs_done']}/{job['pairs_total']}, manifest rows={manifest.rows}"
    return ""


# ---- the run ---------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0, help="how long faults are injected (default 10)")
    parser.add_argument("--seed", type=int, default=1, help="seeds the fault schedule and the job stream")
    parser.add_argument("--pairs", type=int, default=6, help="pairs per job")
    parser.add_argument("--mean-fault-gap-s", type=float, default=12.0, help="mean seconds between faults")
    add_json_argument(parser, "chaos")
    args = parser.parse_args(argv)
    result = ResultFile.start("chaos", vars(args))
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory(prefix="caesar-chaos-") as tmp:
        world = World(Path(tmp), args.seed)
        try:
            figures, ok = chaos_run(world, rng, args)
        finally:
            world.close()
    result.write(figures, args.json)
    return 0 if ok else 1


def chaos_run(world: World, rng: random.Random, args: argparse.Namespace) -> tuple[dict[str, Any], bool]:
    labels = f"s3://{world.bucket}/labels"
    # the fault-free reference: each labeler once, on the cluster
    references: dict[str, dict[str, dict[str, Any]]] = {}
    start = time.monotonic()
    reference_pairs = 0
    for labeler in LABELERS:
        store = f"{labels}/reference-{labeler}"
        record = JobRecord(f"reference-{labeler}", labeler, store, "cluster", job_id=f"reference-{labeler}")
        run_on_cluster(job_spec(world.archive, store, labeler, args.pairs), record, max_runs=1)
        if not record.succeeded:
            raise RuntimeError(f"the fault-free {labeler} job did not succeed: {record.runs}")
        references[labeler] = reference_rows(store)
        reference_pairs += record.pairs
    fault_free_rate = reference_pairs / (time.monotonic() - start)

    # the stream under faults
    chaos_start = time.monotonic()
    stop_at = chaos_start + 60.0 * args.minutes
    injector = Injector(world, random.Random(rng.random()), stop_at, args.mean_fault_gap_s)
    streams: dict[str, list[JobRecord]] = {}

    def stream(via: str, seed: float) -> None:
        streams[via] = job_stream(world, via, random.Random(seed), args, stop_at)

    threads = [threading.Thread(target=stream, args=(via, rng.random()), daemon=True) for via in ("cluster", "service")]
    for thread in threads:
        thread.start()
    injector.run()
    for thread in threads:
        thread.join()
    jobs = streams.get("cluster", []) + streams.get("service", [])
    chaos_seconds = time.monotonic() - chaos_start
    world.service.up.wait(timeout=200)
    cluster_pairs = sum(j.pairs for j in jobs if j.via == "cluster" and j.succeeded)
    cluster_rate = cluster_pairs / chaos_seconds
    return report(world, jobs, references, injector, (fault_free_rate, cluster_rate), chaos_seconds)


def job_stream(world: World, via: str, rng: random.Random, args: argparse.Namespace, stop_at: float) -> list[JobRecord]:
    """Jobs one after another until ``stop_at``, on the cluster or through the service, each labeler drawn."""
    jobs: list[JobRecord] = []
    while time.monotonic() < stop_at:
        labeler = rng.choice(LABELERS)
        name = f"{via}-{len(jobs):03d}-{labeler}"
        store = f"s3://{world.bucket}/labels/{name}"
        spec = job_spec(world.archive, store, labeler, args.pairs)
        record = JobRecord(name, labeler, store, via, job_id=name)
        if via == "service":
            run_on_service(world, spec.model_dump(mode="json"), record, f"chaos-{args.seed}-{name}")
        else:
            run_on_cluster(spec, record)
        jobs.append(record)
    return jobs


def report(
    world: World,
    jobs: list[JobRecord],
    references: dict[str, dict[str, dict[str, Any]]],
    injector: Injector,
    rates: tuple[float, float],
    chaos_seconds: float,
) -> tuple[dict[str, Any], bool]:
    """The invariants, faults, jobs and summary tables (printed), and whether every invariant holds."""
    checks: dict[str, list[str]] = {"ended": [], "labels": [], "protocol": [], "service": []}
    per_job = []
    for job in jobs:
        found = {name: "" for name in checks}
        if not job.succeeded:
            found["ended"] = f"never succeeded: {job.runs}"
        elif any(r != "succeeded" and not r.split(": ", 1)[1:] for r in job.runs):
            found["ended"] = f"a run failed without a reason: {job.runs}"
        if job.succeeded:
            found["labels"] = rows_problem(job.store, references[job.labeler], job.labeler in DETERMINISTIC)
            left = orphans(job.store)
            found["protocol"] = f"{len(left)} objects outside the commit protocol, e.g. {left[0]}" if left else ""
            if job.via == "service":
                found["service"] = service_agrees(world, job) or (
                    "" if job.same_id_on_resubmit else "a resubmit with the same key made a second job"
                )
        for name, problem in found.items():
            if problem:
                checks[name].append(f"{job.name}: {problem}")
        per_job.append(
            {
                "job": job.name,
                "labeler": job.labeler,
                "via": job.via,
                "runs": len(job.runs),
                "failed_runs": sum(1 for r in job.runs if r != "succeeded"),
                "retries": job.retries,
                "resubmits": job.resubmits,
                "blocked_s": round(job.blocked_s, 1),
                "pairs": job.pairs,
                "problem": "; ".join(p for p in found.values() if p) or "-",
            }
        )
    titles = {
        "ended": "every submitted job ended; failures named a reason and their rerun succeeded",
        "labels": "every pair of every epoch once, with the fault-free run's labels",
        "protocol": "no object outside the store's commit protocol",
        "service": "the service's job table agrees with the manifests",
    }
    invariants = [
        {"invariant": titles[name], "holds": not problems, "detail": "; ".join(problems)[:300] or "-"}
        for name, problems in checks.items()
    ]
    faults = [
        {"fault": k, "injected": injector.injected[k], "nothing_to_hit": injector.skipped[k]} for k in FAULT_KINDS
    ]
    fault_free, under_faults = rates
    summary = [
        {"measure": "seconds under faults", "value": round(chaos_seconds, 1)},
        {"measure": "jobs", "value": len(jobs)},
        {"measure": "jobs that needed a rerun", "value": sum(1 for r in per_job if r["failed_runs"])},
        {"measure": "pairs labeled", "value": sum(j.pairs for j in jobs if j.succeeded)},
        {"measure": "retries (shard calls and driver runs beyond the first)", "value": sum(j.retries for j in jobs)},
        {
            "measure": "longest time a job was blocked (s)",
            "value": round(max((j.blocked_s for j in jobs), default=0), 1),
        },
        {"measure": "cluster pairs/s, fault-free", "value": round(fault_free, 3)},
        {"measure": "cluster pairs/s, under faults", "value": round(under_faults, 3)},
        {"measure": "under faults / fault-free", "value": round(under_faults / fault_free, 2) if fault_free else 0.0},
    ]
    for title, rows in (("invariants", invariants), ("faults", faults), ("jobs", per_job), ("summary", summary)):
        print_rows(title, rows)
    ok = all(row["holds"] for row in invariants)
    return {"invariants": invariants, "faults": faults, "jobs": per_job, "summary": summary}, ok


def print_rows(title: str, rows: list[dict[str, Any]]) -> None:
    print(f"\n{title}")
    if not rows:
        print("  (none)")
        return
    keys = list(rows[0])
    widths = {k: max(len(k), *(len(str(r[k])) for r in rows)) for k in keys}
    print("  " + "  ".join(f"{k:<{widths[k]}}" for k in keys))
    for row in rows:
        print("  " + "  ".join(f"{row[k]!s:<{widths[k]}}" for k in keys))


if __name__ == "__main__":
    sys.exit(main())
