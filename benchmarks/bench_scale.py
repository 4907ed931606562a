"""Cost as the work grows: the job path at 10 to 10k shards, pair planning at KITTI size, the scan cache's size.

Parts (``--part``, one per run, each with its own result file ``benchmarks/results/bench_scale_<part>.json``):

- ``jobs``: labeling jobs of ``--shards`` shards (default 10, 100, 1000, 10000) on a multi-node
  ``ray.cluster_utils.Cluster`` (a head without CPUs, ``--nodes`` nodes of one CPU, one labeler actor each),
  with an instant labeler registered here (``InstantShardLabeler``: precomputed labels of the right shape,
  ``--labels`` per pair), so only planning, dispatch, commits and the manifest are timed. Each job's driver is
  its own process (a child run of this script): wall time, the driver's CPU time and its memory growth (RSS
  sampled every 20 ms, peak minus the RSS before the job) per shard, the store's commit time per shard (time
  inside actors less the labeling), the publish time, the manifest's and the commit log's sizes. Every job runs
  through the REST service (``create_app`` in the child, a real uvicorn server) while this process polls the job
  table's and the dashboard's routes twice a second; their response times are kept for the largest job. Then
  a job of ``--resume-shards`` shards is killed (SIGKILL of its driver) at half way and resumed: the shards
  the resume found committed, and its wall time against a fresh job of the same size.
- ``plan``: pair planning on a KITTI-size pose set (the 11 odometry sequences' frame counts, synthetic poses
  along a drive, empty scan files): time and peak Python memory for the training protocol at I_max 1 to 30 and
  for the evaluation protocol.
- ``cache``: the scan cache's bytes per scan on a synthetic HDL-64E scan (float16 and float32) and for a
  KITTI-size archive, and ``prune_cache`` bringing a cache under a size cap.
- ``store``: DuckDB statistics of one epoch against its rows (``--rows``, shards of 1000 rows: ten seed shards
  repeated with new pair ids), before and after
  ``compact_epoch``: connect + first query, the service's statistics and the REST statistics route, in wall time
  and in this process's CPU time (the REST service runs in a thread of it).

    nice .venv/bin/python benchmarks/bench_scale.py --part jobs [--shards 10 100 1000 10000]
    .venv/bin/python benchmarks/bench_scale.py --part plan
    .venv/bin/python benchmarks/bench_scale.py --part cache
    nice .venv/bin/python benchmarks/bench_scale.py --part store [--rows 10000 100000 1000000]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import tracemalloc
import urllib.request
from pathlib import Path
from typing import Any, cast

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from results import RESULTS_DIR, ResultFile, add_json_argument

from pipeline.scan_cache import CacheCounters
from schemas.jobs import JobSpec, PairSelection, TeacherSpec
from schemas.label_store import EPOCH_DIR, MANIFEST_FILE, rows_to_table
from schemas.labels import PairLabels
from schemas.scan import ScanPair
from workers.actors import ShardLabeler, ShardTask

# the KITTI odometry sequences with ground truth: frames per sequence
KITTI_FRAMES = {
    "00": 4541,
    "01": 1101,
    "02": 4661,
    "03": 801,
    "04": 271,
    "05": 2761,
    "06": 1101,
    "07": 1101,
    "08": 4071,
    "09": 1591,
    "10": 1201,
}
ROUTES = ("/jobs", "/jobs/{job}", "/jobs/{job}/events", "/ui", "/healthz")


# ---- the instant labeler ---------------------------------------------------------------------------------------


class InstantShardLabeler(ShardLabeler):
    """A labeler actor without models: every pair gets the same precomputed labels, so a shard costs only the
    store's writes and the driver's work. Shipped to the actors by value (this module is ``__main__``), with
    ``labels_per_pair`` as set before the job."""

    labels_per_pair = 256

    def __init__(self, spec: JobSpec, device: str | None = None, torch_threads: int | None = 1, archive: Any = None):
        self.spec, self.cache = spec, None
        self.worker = f"{socket.gethostname()}:{os.getpid()}"
        n = self.labels_per_pair
        rng = np.random.default_rng(0)
        self.labels = PairLabels(
            status="ok",
            source_index=rng.integers(0, 120_000, n).astype(np.int32),
            target_index=rng.integers(0, 120_000, n).astype(np.int32),
            weights=rng.random(n).astype(np.float32),
            T_target_source=np.eye(4),
            ar_before=2.0,
            ar_after=1.0,
            timings=(("label", 0.0),),
        )

    def label_rows(self, task: ShardTask) -> tuple[Any, CacheCounters]:
        rows = [_Row(pair, self.labels) for pair in task.pairs]
        return rows_to_table(rows, self.spec.teacher.version, self.spec.epoch, [0.5] * len(rows)), CacheCounters()


class _Row:
    def __init__(self, pair: ScanPair, labels: PairLabels) -> None:
        self.pair, self.labels, self.source_hash, self.target_hash = pair, labels, "0" * 32, "0" * 32


# ---- a KITTI-size pose archive -----------------------------------------------------------------------------------


def kitti_pose_archive(root: Path, frames: dict[str, int] = KITTI_FRAMES, seed: int = 0) -> Path:
    """A KITTI tree with synthetic poses along a drive (about 1 m per frame, slow turns) and empty scan files."""
    rng = np.random.default_rng(seed)
    (root / "poses").mkdir(parents=True, exist_ok=True)
    for sequence, count in frames.items():
        velodyne = root / "sequences" / sequence / "velodyne"
        velodyne.mkdir(parents=True, exist_ok=True)
        for frame in range(count):
            (velodyne / f"{frame:06d}.bin").touch()
        (root / "sequences" / sequence / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
        heading = np.cumsum(rng.normal(0, 0.01, count))
        step = rng.uniform(0.6, 1.4, count)
        x, z = np.cumsum(step * np.cos(heading)), np.cumsum(step * np.sin(heading))
        rows = [
            f"{np.cos(h):.6f} 0 {-np.sin(h):.6f} {xi:.4f} 0 1 0 0 {np.sin(h):.6f} 0 {np.cos(h):.6f} {zi:.4f}"
            for h, xi, zi in zip(heading, x, z, strict=True)
        ]
        (root / "poses" / f"{sequence}.txt").write_text("\n".join(rows) + "\n")
    return root


def job_spec(archive: Path, store: Path, shards: int, shard_size: int, epoch: int = 0) -> JobSpec:
    return JobSpec(
        dataset="kitti",
        archive_root=str(archive),
        pairs=PairSelection(protocol="eval", split=None, max_pairs=shards * shard_size),
        teacher=TeacherSpec(version="t-scale", small=True),
        labeler="nn",
        store=str(store),
        epoch=epoch,
        shard_size=shard_size,
    )


# ---- the child: one job's driver in its own process ---------------------------------------------------------------


class _RssSampler:
    """The process's resident memory, sampled in a thread: the value before the job and the peak during it."""

    def __init__(self, every_s: float = 0.02) -> None:
        self.start_mb = self.peak_mb = _rss_mb()
        self.every_s, self._stop = every_s, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            self.peak_mb = max(self.peak_mb, _rss_mb())

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def child(args: argparse.Namespace) -> int:
    """Run one job (``--child``) and write its figures as JSON to ``--child-out``."""
    import ray

    from workers.driver import execute_job

    ray.init(address=args.address, namespace="caesar-scale", log_to_driver=False)
    InstantShardLabeler.labels_per_pair = args.labels
    spec = JobSpec.model_validate_json(Path(args.child).read_text())
    figures: dict[str, Any] = {}
    marks: dict[str, tuple[float, float]] = {}  # phase -> (monotonic, process CPU time) when it was reached

    def run(spec: JobSpec, job_id: str, on_progress: Any = None, should_cancel: Any = None, **_: Any) -> Any:
        def both(progress: Any) -> None:
            now = (time.monotonic(), time.process_time())
            marks.setdefault("planned", now)  # the first update comes once the plan and the resume scan are done
            if progress.shards.committed > report_resumed(progress, marks):
                marks.setdefault("first_commit", now)
            if progress.shards.committed == progress.shards.total and "all_committed" not in marks:
                marks["all_committed"] = now  # what follows is publishing
                labeling_peak["mb"] = rss.peak_mb
            if on_progress is not None:
                on_progress(progress)

        rss = _RssSampler()
        labeling_peak = {"mb": 0.0}
        cpu, start = time.process_time(), time.monotonic()
        report = execute_job(spec, job_id, both, should_cancel, num_workers=args.nodes, actor_class=InstantShardLabeler)
        end = time.monotonic()
        end_cpu = time.process_time()
        rss.stop()
        first, last = marks.get("first_commit", (end, end_cpu)), marks.get("all_committed", (end, end_cpu))
        figures.update(
            state=report.progress.state,
            shards=report.progress.shards.total,
            resumed_shards=report.resumed_shards,
            wall_s=end - start,
            driver_cpu_s=time.process_time() - cpu,
            rss_start_mb=rss.start_mb,
            rss_peak_mb=rss.peak_mb,
            rss_labeling_peak_mb=labeling_peak["mb"] or rss.peak_mb,
            actor_s=report.actor_seconds,
            publish_s=end - last[0],
            startup_s=first[0] - start,
            plan_s=marks.get("planned", (start, cpu))[0] - start,
            steady_s=last[0] - first[0],
            steady_cpu_s=last[1] - first[1],
        )
        Path(args.child_out).write_text(json.dumps(figures))
        return report.progress

    if not args.serve:
        run(spec, "scale-job")
        return 0
    import uvicorn

    from service.app import create_app
    from service.settings import Settings

    settings = Settings(
        data_roots=(Path(spec.archive_root).parent,),
        store_roots=(Path(spec.store).parent,),
        job_db=Path(spec.store).parent / "jobs.duckdb",
        no_auth=True,
        ray_address=args.address,
        progress_interval_s=1.0,
    )
    app = create_app(settings, run_job=cast(Any, run))
    server = uvicorn.Server(uvicorn.Config(app, port=args.port, log_level="warning"))
    threading.Thread(target=_stop_when_written, args=(server, Path(args.child_out)), daemon=True).start()
    server.run()
    return 0


def report_resumed(progress: Any, marks: dict[str, Any]) -> int:
    """The committed count of the first update (shards an earlier run committed), kept in ``marks``."""
    marks.setdefault("resumed", progress.shards.committed)
    return int(marks["resumed"])


def _stop_when_written(server: Any, out: Path) -> None:
    while not out.exists():
        time.sleep(0.2)
    time.sleep(2.0)  # the runner writes the final state; the parent reads it
    server.should_exit = True


# ---- part "jobs" -------------------------------------------------------------------------------------------------


def run_child(args: argparse.Namespace, spec: JobSpec, work: Path, serve: bool = False) -> subprocess.Popen[bytes]:
    spec_path = work / f"spec-{spec.epoch}.json"
    spec_path.write_text(spec.model_dump_json())
    out = work / f"figures-{spec.epoch}.json"
    out.unlink(missing_ok=True)
    command = [sys.executable, __file__, "--child", str(spec_path), "--child-out", str(out)]
    command += ["--address", args.address, "--nodes", str(args.nodes), "--port", str(args.port)]
    command += ["--labels", str(args.labels)]
    return subprocess.Popen(command + (["--serve"] if serve else []))


def child_figures(work: Path, epoch: int) -> dict[str, Any]:
    return json.loads((work / f"figures-{epoch}.json").read_text())


def store_figures(store_root: Path, epoch: int, shards: int, actor_s: float) -> dict[str, Any]:
    from workers.store import open_store

    store = open_store(str(store_root))
    records = store.commit_records(epoch)
    labeling = sum(r.labeling_seconds for r in records.values())
    control = store_root / EPOCH_DIR.format(epoch=epoch)
    log_files = [p for p in control.rglob("*.json") if p.name != "manifest.json"]
    return {
        "commit_ms_per_shard": 1000 * (actor_s - labeling) / shards,
        "manifest_kb": (store_root / MANIFEST_FILE.format(epoch=epoch)).stat().st_size / 1024,
        "commit_log_files": len(log_files),
        "commit_log_kb": sum(p.stat().st_size for p in log_files) / 1024,
    }


def poll_routes(port: int, job_id: str, stop: threading.Event) -> dict[str, list[float]]:
    times: dict[str, list[float]] = {route: [] for route in ROUTES}
    while not stop.is_set():
        for route in ROUTES:
            start = time.perf_counter()
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}{route.format(job=job_id)}", timeout=30) as r:
                    r.read()
            except OSError:
                continue
            times[route].append(1000 * (time.perf_counter() - start))
        stop.wait(0.5)
    return times


def http_json(port: int, path: str, body: dict[str, Any] | None = None) -> Any:
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(
        f"http://127.0.0.1:{port}{path}", data=data, headers={"Content-Type": "application/json"}
    )
    with urllib.request.urlopen(request, timeout=30) as response:
        return json.loads(response.read())


def served_job(args: argparse.Namespace, spec: JobSpec, work: Path) -> dict[str, Any]:
    """The job through the REST service; the routes timed from this process while it runs."""
    proc = run_child(args, spec, work, serve=True)
    for _ in range(300):
        try:
            http_json(args.port, "/healthz")
            break
        except OSError:
            time.sleep(0.2)
    job = http_json(args.port, "/jobs", spec.model_dump(mode="json"))
    stop = threading.Event()
    polled: dict[str, list[float]] = {}
    poller = threading.Thread(target=lambda: polled.update(poll_routes(args.port, job["id"], stop)), daemon=True)
    poller.start()
    proc.wait()
    stop.set()
    poller.join()
    figures = child_figures(work, spec.epoch)
    figures["routes"] = [
        {
            "route": route,
            "requests": len(polled[route]),
            "median_ms": round(statistics.median(polled[route]), 1) if polled[route] else None,
            "p95_ms": round(float(np.percentile(polled[route], 95)), 1) if polled[route] else None,
            "max_ms": round(max(polled[route]), 1) if polled[route] else None,
        }
        for route in ROUTES
    ]
    return figures


def killed_and_resumed(args: argparse.Namespace, spec: JobSpec, work: Path) -> dict[str, Any]:
    """SIGKILL the job's driver once half its shards are committed, then run it again to the end."""
    from schemas.label_store import COMMITS_DIR

    total = -(-len_pairs(spec) // spec.shard_size)
    commits = Path(spec.store) / COMMITS_DIR.format(epoch=spec.epoch)
    proc = run_child(args, spec, work)
    while proc.poll() is None:
        if commits.is_dir() and sum(1 for _ in commits.iterdir()) >= total // 2:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.05)
    proc.wait()
    committed_at_kill = sum(1 for _ in commits.iterdir())
    start = time.monotonic()
    resumed = run_child(args, spec, work)
    resumed.wait()
    figures = child_figures(work, spec.epoch)
    figures["committed_at_kill"] = committed_at_kill
    figures["resume_total_s"] = time.monotonic() - start
    return figures


def len_pairs(spec: JobSpec) -> int:
    assert spec.pairs.max_pairs is not None
    return spec.pairs.max_pairs


def part_jobs(args: argparse.Namespace) -> dict[str, Any]:
    import ray
    from ray.cluster_utils import Cluster

    work = Path(tempfile.mkdtemp(prefix="caesar-scale-"))
    archive = kitti_pose_archive(work / "archive" / "kitti")
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
    for _ in range(args.nodes):
        cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    args.address = cluster.address
    rows, resume = [], {}
    routes: list[dict[str, Any]] = []
    try:
        for epoch, shards in enumerate(args.shards):
            spec = job_spec(archive, work / "stores" / "labels", shards, args.shard_size, epoch)
            figures = served_job(args, spec, work)
            if shards == max(args.shards):
                routes = figures.pop("routes")
            if figures["state"] != "succeeded":
                raise RuntimeError(f"job of {shards} shards: {figures}")
            figures |= store_figures(Path(spec.store), epoch, shards, figures["actor_s"])
            rss_start = figures["rss_start_mb"]
            rows.append(
                {
                    "shards": shards,
                    "pairs": shards * args.shard_size,
                    "wall_s": round(figures["wall_s"], 1),
                    "plan_s": round(figures["plan_s"], 1),
                    "startup_s": round(figures["startup_s"], 1),
                    "steady_ms_per_shard": round(1000 * figures["steady_s"] / max(1, shards - 1), 2),
                    "driver_cpu_ms_per_shard": round(1000 * figures["steady_cpu_s"] / max(1, shards - 1), 2),
                    "commit_ms_per_shard": round(figures["commit_ms_per_shard"], 1),
                    "publish_s": round(figures["publish_s"], 2),
                    "driver_rss_start_mb": round(figures["rss_start_mb"]),
                    "driver_rss_growth_labeling_mb": round(figures["rss_labeling_peak_mb"] - rss_start, 1),
                    "driver_rss_growth_mb": round(figures["rss_peak_mb"] - rss_start, 1),
                    "manifest_kb": round(figures["manifest_kb"], 1),
                    "commit_log_files": figures["commit_log_files"],
                    "commit_log_kb": round(figures["commit_log_kb"]),
                }
            )
            print(rows[-1], flush=True)
        if args.resume_shards:
            shards = args.resume_shards
            spec = job_spec(archive, work / "stores" / "labels", shards, args.shard_size, 100)
            figures = killed_and_resumed(args, spec, work)
            fresh = next((r for r in rows if r["shards"] == shards), None)
            resume = {
                "shards": shards,
                "committed_at_kill": figures["committed_at_kill"],
                "resumed_shards": figures["resumed_shards"],
                "resume_wall_s": round(figures["wall_s"], 1),
                "resume_process_s": round(figures["resume_total_s"], 1),
                "fresh_job_wall_s": fresh["wall_s"] if fresh else None,
                "state": figures["state"],
            }
            print(resume, flush=True)
    finally:
        ray.shutdown()
        cluster.shutdown()
    by_shards = {r["shards"]: r for r in rows}
    figures_out: dict[str, Any] = {"per_shard": rows, "routes_during_largest": routes}
    if resume:
        figures_out["resume"] = [resume]
    if 100 in by_shards and len(by_shards) > 1:
        largest = by_shards[max(by_shards)]
        figures_out["cost_ratio"] = [
            {
                "measure": f"{key} at {largest['shards']} / at 100 shards",
                "ratio": round(largest[key] / by_shards[100][key], 2) if by_shards[100][key] else None,
            }
            for key in ("steady_ms_per_shard", "driver_cpu_ms_per_shard", "commit_ms_per_shard")
        ]
    return figures_out


# ---- part "plan" -------------------------------------------------------------------------------------------------


def part_plan(args: argparse.Namespace) -> dict[str, Any]:
    from pipeline.archives import open_archive
    from workers.shards import plan_job

    work = Path(tempfile.mkdtemp(prefix="caesar-plan-"))
    archive_root = kitti_pose_archive(work / "kitti")
    rows = []
    cases = [("train", i) for i in args.i_max] + [("eval", 1)]
    for protocol, i_max in cases:
        spec = JobSpec(
            dataset="kitti",
            archive_root=str(archive_root),
            pairs=PairSelection(protocol=protocol, split=None, i_max=i_max),
            teacher=TeacherSpec(version="t0", small=True),
            labeler="nn",
            store=str(work / "store"),
        )
        start = time.perf_counter()
        plan = plan_job(spec, open_archive("kitti", archive_root))  # the archive's indices built inside
        seconds = time.perf_counter() - start
        tracemalloc.start()
        plan_job(spec, open_archive("kitti", archive_root))
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        rows.append(
            {
                "protocol": protocol,
                "i_max": i_max if protocol == "train" else None,
                "frames": sum(KITTI_FRAMES.values()),
                "pairs": plan.num_pairs,
                "shards": len(plan.shards),
                "plan_s": round(seconds, 2),
                "peak_mb": round(peak / 2**20, 1),
            }
        )
        print(rows[-1], flush=True)
    return {"plan": rows}


# ---- part "cache" ------------------------------------------------------------------------------------------------


def part_cache(args: argparse.Namespace) -> dict[str, Any]:
    from pipeline.scan_cache import ScanCache, cache_stats, prune_cache, segmenter_hash
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    work = Path(tempfile.mkdtemp(prefix="caesar-cache-"))
    synthesize(
        work / "archive",
        SynthConfig(seed=3, layouts=("kitti",), sequences=(SynthSequence(name="00", split="train", frames=4),)),
    )
    from pipeline.archives import open_archive

    archive = open_archive("kitti", work / "archive" / "kitti")
    scans = [archive.load("00", int(f)) for f in archive.index("00").frames]
    import torch

    from pipeline.segmentation.unet import SegUNet, UNetConfig, UNetSegmenter

    torch.manual_seed(0)
    segmenter = UNetSegmenter(SegUNet(UNetConfig()).eval(), "cpu")  # random weights: an entry's size is the same
    rows = []
    for precision in ("float16", "float32"):
        root = work / f"cache-{precision}"
        cache = ScanCache(root, segmenter, segmenter_hash("unet", None), 0.3, precision=precision)
        for scan in scans:
            cache.cues(scan)
        [size] = cache_stats(root)
        per_scan = size.bytes_per_entry
        rows.append(
            {
                "precision": precision,
                "points_per_scan": int(np.mean([len(s.points) for s in scans])),
                "mb_per_scan": round(per_scan / 1e6, 2),
                "kitti_scans": sum(KITTI_FRAMES.values()),
                "kitti_archive_gb": round(per_scan * sum(KITTI_FRAMES.values()) / 1e9, 1),
            }
        )
        print(rows[-1], flush=True)
    root = work / "cache-float32"
    [before] = cache_stats(root)
    cap = int(before.bytes * 0.5)
    pruned = prune_cache(root, cap)
    [after] = cache_stats(root)
    prune = [
        {
            "entries_before": before.entries,
            "cap_mb": round(cap / 1e6, 2),
            "evicted": pruned.removed,
            "entries_after": after.entries,
            "mb_after": round(after.bytes / 1e6, 2),
        }
    ]
    print(prune, flush=True)
    return {"cache_size": rows, "prune": prune}


# ---- part "store" ------------------------------------------------------------------------------------------------


def part_store(args: argparse.Namespace, partial: Any = None) -> dict[str, Any]:
    from bench_workers import synthetic_store

    from service.stores import _compute
    from workers.compaction import compact_epoch

    work = Path(tempfile.mkdtemp(prefix="caesar-store-"))
    (work / "stores").mkdir()
    server, thread = serve_in_thread(work, args.port)
    rows = []
    seed_store = synthetic_store(work / "seed", SEED_SHARDS * 1000, args.labels)
    seed_tables = [pa_table_of(seed_store, f) for f in seed_store.epoch(0).files]
    for n in args.rows:
        store = repeated_store(work / "stores" / f"store-{n}", n, seed_tables)
        for layout in ("shard files", "compacted"):
            if layout == "compacted":
                start = time.perf_counter()
                compact_epoch(store, 0)
                compact_s = time.perf_counter() - start
            files = len(store.epoch(0).manifest.files)
            first = cost(connect_and_query, store)
            stats = [cost(_compute, store, "bench", 0, 100) for _ in range(3)]
            # the REST route (its first answer per manifest is computed, later ones come from its cache) and the
            # dashboard's store page: the page, the store list, then the statistics
            stats_route = f"/stores/store-{n}/epochs/0/stats"
            route = cost(http_get, args.port, stats_route)
            page = cost(http_get, args.port, "/ui", "/stores", stats_route)
            rows.append(
                {
                    "rows": n,
                    "layout": layout,
                    "files": files,
                    "compact_s": round(compact_s, 1) if layout == "compacted" else None,
                    "connect_first_query_ms": round(1000 * first[0], 1),
                    "connect_first_query_cpu_ms": round(1000 * first[1], 1),
                    "stats_ms": round(1000 * statistics.median(w for w, _, _ in stats), 1),
                    "stats_cpu_ms": round(1000 * statistics.median(c for _, c, _ in stats), 1),
                    "rest_stats_first_ms": round(1000 * route[0], 1),
                    "rest_stats_first_cpu_ms": round(1000 * route[1], 1),
                    "dashboard_store_page_ms": round(1000 * page[0], 1),
                    "pairs_counted": stats[0][2].pairs,
                }
            )
            print(rows[-1], flush=True)
        if partial is not None:
            partial({"store_stats": rows})  # each size's rows on disk as soon as measured (the 1M store is slow)
    server.should_exit = True
    thread.join(timeout=30)
    return {"store_stats": rows}


SEED_SHARDS = 10  # distinct synthetic shard files; larger stores repeat them with new pair ids


def pa_table_of(store: Any, rel: str) -> Any:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from pipeline import objstore

    return pq.read_table(pa.BufferReader(objstore.read_bytes(store.location(rel))))


def repeated_store(path: Path, rows: int, tables: list[Any], shard_rows: int = 1000) -> Any:
    """A store of ``rows`` pairs in shards of ``shard_rows``: the seed shards in turn, each row's pair id (and
    source and target frame) made unique, written with the store's own writer."""
    import pyarrow as pa

    from workers.store import open_store

    store = open_store(str(path), create=True)
    store.claim_epoch(0, "t-synth", "synthetic", "bench")
    for shard in range(-(-rows // shard_rows)):
        table = tables[shard % len(tables)].slice(0, min(shard_rows, rows - shard * shard_rows))
        frames = pa.array(np.arange(shard * shard_rows, shard * shard_rows + len(table), dtype=np.int32))
        ids = pa.array([f"{shard // 100:02d}/{f:06d}-{f + 1:06d}" for f in frames.to_pylist()])
        for name, column in (("pair_id", ids), ("source", frames), ("target", pa.compute.add(frames, 1))):
            i = table.schema.get_field_index(name)
            table = table.set_column(i, table.schema.field(i), column.cast(table.schema.field(i).type))
        store.write_shard(table, 0, "t-synth", shard, 0, "bench")
    store.write_manifest(0, shards_planned=-(-rows // shard_rows))
    return store


def serve_in_thread(work: Path, port: int) -> tuple[Any, threading.Thread]:
    """The REST service on 127.0.0.1:``port`` over the stores under ``work/stores`` (a real uvicorn server)."""
    import uvicorn

    from service.app import create_app
    from service.settings import Settings

    settings = Settings(data_roots=(work,), store_roots=(work / "stores",), job_db=work / "jobs.duckdb", no_auth=True)
    server = uvicorn.Server(uvicorn.Config(create_app(settings), port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)
    return server, thread


def cost(call: Any, *args: Any) -> tuple[float, float, Any]:
    """(wall seconds, this process's CPU seconds over all its threads, result) of ``call(*args)``: the CPU time
    is what a machine shared with other jobs does not inflate much."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = call(*args)
    return time.perf_counter() - wall, time.process_time() - cpu, result


def connect_and_query(store: Any) -> None:
    con = store.connect()
    con.execute("SELECT status, count(*) FROM pairs GROUP BY ALL").fetchall()
    con.close()


def http_get(port: int, *paths: str) -> None:
    for path in paths:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=300) as response:
            response.read()


# ---- main --------------------------------------------------------------------------------------------------------


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("jobs", "plan", "cache", "store"))
    parser.add_argument("--shards", type=int, nargs="+", default=[10, 100, 1000, 10000])
    parser.add_argument("--shard-size", type=int, default=2, help="pairs per shard")
    parser.add_argument("--labels", type=int, default=256, help="labels per pair")
    parser.add_argument("--nodes", type=int, default=2, help="worker nodes of one CPU (one labeler actor each)")
    parser.add_argument("--resume-shards", type=int, default=1000, help="size of the killed-and-resumed job (0: none)")
    parser.add_argument("--i-max", type=int, nargs="+", default=[1, 5, 10, 20, 30])
    parser.add_argument("--rows", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--port", type=int, default=18765, help="the REST service's port during the largest job")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--child-out", help=argparse.SUPPRESS)
    parser.add_argument("--address", help=argparse.SUPPRESS)
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    add_json_argument(parser, "bench_scale")
    args = parser.parse_args()
    if args.child:
        return child(args)
    if args.part is None:
        parser.error("--part is required")
    if args.json == RESULTS_DIR / "bench_scale.json":
        args.json = RESULTS_DIR / f"bench_scale_{args.part}.json"
    settings = {k: v for k, v in vars(args).items() if not k.startswith("child") and k not in ("address", "serve")}
    result = ResultFile.start(f"bench_scale_{args.part}", settings)
    parts = {"jobs": part_jobs, "plan": part_plan, "cache": part_cache, "store": part_store}
    if args.part == "store":
        figures = part_store(args, lambda done: result.write(done, args.json))
    else:
        figures = parts[args.part](args)
    for name, table in figures.items():
        print(f"\n{name}")
        for row in table:
            print("  " + "  ".join(f"{k}={v}" for k, v in row.items()))
    result.write(figures, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
