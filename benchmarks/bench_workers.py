"""Throughput and overheads of the Ray labeling service, and DuckDB stats queries over a 100k-pair store.

1. A labeling job ("nn" labeler, small random teacher) over evaluation pairs of a synthetic HDL-64E sequence
   (``runs/synth/kitti`` when it exists, else sequence 08 of 70 frames generated into a temporary folder),
   run with 1 and then 2 labeler actors on a private local Ray of ``--cpus`` CPUs: pairs/s over the job's wall
   time (actor start-up included) and over the time inside actors, the 2-vs-1 scaling ratio (after a warm-up
   job of one shard, so that neither pays the machine's first actor start), and the
   orchestration overhead per shard: (wall time x actors - time inside actors) / shards, and where the wall time
   goes: planning, each actor's start-up (creation to ready: process, imports, models), the labeling span, the
   publish, the first shard of each actor against the later ones, the driver process's CPU time.
2. Store bytes per correspondence of that job's epoch (all file bytes / labels).
3. A store of ``--rows`` synthetic pairs (``--labels`` labels each, written with the store's own writer in
   shards of 1000 rows), and the time of DuckDB statistics queries over its ``pairs`` view (median of 3);
   ``--rows 0`` leaves it out.

    .venv/bin/python benchmarks/bench_workers.py [--pairs 16] [--cpus 2] [--rows 100000] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from results import ResultFile, add_json_argument

from schemas.jobs import JobSpec, PairSelection, TeacherSpec
from schemas.label_store import rows_to_table
from schemas.labels import PairLabels
from schemas.scan import ScanPair
from workers.driver import JobReport, execute_job
from workers.store import LabelStore, open_store, store_bytes_per_correspondence

RUNS_ARCHIVE = Path("runs/synth/kitti")
QUERIES = {
    "count by status": "SELECT status, count(*) FROM pairs GROUP BY ALL",
    "count by status x distance bin": (
        "SELECT status, floor(distance_m / 10) * 10 AS bin, count(*) FROM pairs GROUP BY ALL ORDER BY ALL"
    ),
    "quantiles gt_inlier_ratio, ar_before, ar_after": (
        "SELECT quantile_cont(gt_inlier_ratio, [0.1, 0.5, 0.9]), quantile_cont(ar_before, [0.1, 0.5, 0.9]), "
        "quantile_cont(ar_after, [0.1, 0.5, 0.9]) FROM pairs WHERE status = 'ok'"
    ),
    "median gt_inlier_ratio by distance bin": (
        "SELECT floor(distance_m / 10) AS bin, median(gt_inlier_ratio) FROM pairs WHERE epoch = 0 GROUP BY ALL"
    ),
}


def archive_root(tmp: Path) -> Path:
    if RUNS_ARCHIVE.is_dir():
        return RUNS_ARCHIVE
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    synthesize(
        tmp, SynthConfig(seed=7, layouts=("kitti",), sequences=(SynthSequence(name="08", split="test", frames=70),))
    )
    return tmp / "kitti"


def labeling_job(
    root: Path, store: Path, n_pairs: int, workers: int, epoch: int | None = None
) -> tuple[JobSpec, JobReport]:
    spec = JobSpec(
        dataset="kitti",
        archive_root=str(root),
        pairs=PairSelection(protocol="eval", sampler="dense", split="test", max_pairs=n_pairs),
        teacher=TeacherSpec(version="t0", small=True),
        labeler="nn",
        store=str(store),
        epoch=workers if epoch is None else epoch,  # one epoch per pool size
        shard_size=2,
    )
    cpu = time.process_time()
    report = execute_job(spec, f"bench-{workers}", num_workers=workers)
    report.phase_seconds["driver_cpu"] = time.process_time() - cpu
    if report.progress.state != "succeeded":
        raise RuntimeError(f"benchmark job failed: {report.progress.error}")
    return spec, report


def synthetic_store(path: Path, rows: int, labels: int, shard_rows: int = 1000) -> LabelStore:
    """A store of ``rows`` pairs with random scalar columns and ``labels`` random labels per pair."""
    store = open_store(str(path), create=True)
    store.claim_epoch(0, "t-synth", "synthetic", "bench")
    rng = np.random.default_rng(0)
    for shard, first in enumerate(range(0, rows, shard_rows)):
        batch = []
        for k in range(first, min(rows, first + shard_rows)):
            pair = ScanPair(f"{k // 5000:02d}", k % 5000, k % 5000 + 1, None, float(rng.uniform(0, 50)))
            if rng.random() < 0.03:
                batch.append(_Row(pair, PairLabels.failed("unreadable scan: synthetic")))
                continue
            result = PairLabels(
                status="ok",
                source_index=rng.integers(0, 100_000, labels).astype(np.int32),
                target_index=rng.integers(0, 100_000, labels).astype(np.int32),
                weights=rng.random(labels).astype(np.float32),
                T_target_source=np.eye(4),
                ar_before=float(rng.uniform(1, 20)),
                ar_after=float(rng.uniform(1, 10)),
                timings=(("select", 0.1),),
            )
            batch.append(_Row(pair, result))
        ratios = [float(rng.random()) if r.labels.status == "ok" else None for r in batch]
        store.write_shard(rows_to_table(batch, "t-synth", 0, ratios), 0, "t-synth", shard, 0, "bench")
    store.write_manifest(0, shards_planned=-(-rows // shard_rows))
    return store


class _Row:
    def __init__(self, pair: ScanPair, labels: PairLabels) -> None:
        self.pair, self.labels, self.source_hash, self.target_hash = pair, labels, "0" * 32, "0" * 32


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=16)
    parser.add_argument("--cpus", type=int, default=2)
    parser.add_argument("--rows", type=int, default=100_000)
    parser.add_argument("--labels", type=int, default=16, help="labels per synthetic pair")
    add_json_argument(parser, "bench_workers")
    args = parser.parse_args()
    result = ResultFile.start("bench_workers", vars(args))

    from workers.cluster import connect, shutdown

    table: list[tuple[str, str]] = [
        ("load average (1 min) at start", f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    ]
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        root = archive_root(tmp / "archive")
        connect("local", num_cpus=args.cpus, object_store_memory=300 * 1024 * 1024)
        try:
            reports = {}
            # a warm-up job of one shard first: the first actor process of a machine fills numba's kernel cache
            # and the page cache, which would otherwise be charged to the 1-actor job alone
            labeling_job(root, tmp / "store", 2, 1, epoch=0)
            for workers in (1, 2):
                _, reports[workers] = labeling_job(root, tmp / "store", args.pairs, workers)
            store = open_store(str(tmp / "store"))
        finally:
            shutdown()
        rates = {}
        phases = [phase_row(workers, report) for workers, report in reports.items()]
        for workers, report in reports.items():
            shards = sum(report.attempts.values())
            rates[workers] = args.pairs / report.wall_seconds
            inside = args.pairs / report.actor_seconds * workers
            overhead = (report.wall_seconds * workers - report.actor_seconds) / shards
            table += [
                (f"{workers} worker(s): pairs/s over job wall time", f"{rates[workers]:.3f}"),
                (f"{workers} worker(s): pairs/s inside actors (x workers)", f"{inside:.3f}"),
                (
                    f"{workers} worker(s): job wall time / time inside actors, s",
                    f"{report.wall_seconds:.1f} / {report.actor_seconds:.1f}",
                ),
                (f"{workers} worker(s): orchestration overhead per shard, s", f"{overhead:.2f}"),
            ]
        table.append(("scaling 2 vs 1 worker (wall-time pairs/s)", f"{rates[2] / rates[1]:.2f}x"))
        spans = {row["actors"]: float(str(row["labeling_span_s"])) for row in phases}
        table.append(("scaling 2 vs 1 worker (labeling span: start-up left out)", f"{spans[1] / spans[2]:.2f}x"))
        for epoch in (1, 2):
            bpc = store_bytes_per_correspondence(store, epoch)
            table.append((f"store bytes per correspondence (epoch {epoch}, 5000 labels/pair)", f"{bpc:.2f}"))
        if args.rows:
            table += store_queries(tmp, args.rows, args.labels)

    table.append(("load average (1 min) at end", f"{os.getloadavg()[0]:.1f}"))
    print_table(table)
    print()
    for row in phases:
        print("  ".join(f"{k}={v}" for k, v in row.items()))
    result.write({"labeling": [{"measure": k, "value": v} for k, v in table], "phases": phases}, args.json)


def phase_row(workers: int, report: JobReport) -> dict[str, object]:
    """Where one job's wall time went (seconds; phases from the job's start, see the module docstring)."""
    phases, ready = report.phase_seconds, sorted(report.actor_ready_seconds)
    shard_times = [report.shard_seconds[s] for s in sorted(report.shard_seconds)]
    first, later = shard_times[:workers], shard_times[workers:]  # each actor's first shard, then the rest
    shards = len(shard_times)
    dispatch = phases.get("first_dispatch", 0.0)
    return {
        "actors": workers,
        "shards": shards,
        "wall_s": round(report.wall_seconds, 2),
        "planned_s": round(phases.get("planned", 0.0), 2),
        "actor_ready_s": "/".join(f"{r:.2f}" for r in ready),
        "first_dispatch_s": round(dispatch, 2),
        "labeling_span_s": round(phases.get("labeled", 0.0) - dispatch, 2),
        "publish_s": round(phases.get("published", 0.0) - phases.get("labeled", 0.0), 2),
        "first_shard_s": round(statistics.mean(first), 2) if first else None,
        "later_shard_median_s": round(statistics.median(later), 2) if later else None,
        "driver_cpu_s": round(phases.get("driver_cpu", 0.0), 2),
        "overhead_s_per_shard": round((report.wall_seconds * workers - report.actor_seconds) / shards, 2),
        "start_up_s_per_shard": round(dispatch * workers / shards, 2),
    }


def store_queries(tmp: Path, rows: int, labels: int) -> list[tuple[str, str]]:
    """The synthetic store of ``rows`` pairs: write time, size, DuckDB statistics (median of 3), connect."""
    table: list[tuple[str, str]] = []
    start = time.perf_counter()
    big = synthetic_store(tmp / "big", rows, labels)
    write_s = time.perf_counter() - start
    manifest = big.epoch(0).manifest
    table.append((f"synthetic store: {rows} pairs written, s", f"{write_s:.1f}"))
    table.append(("synthetic store: MB on disk", f"{manifest.bytes / 1e6:.1f}"))
    con = big.connect()
    [(count,)] = con.execute("SELECT count(*) FROM pairs").fetchall()
    assert count == rows, count
    for name, sql in QUERIES.items():
        times = []
        for _ in range(3):
            start = time.perf_counter()
            con.execute(sql).fetchall()
            times.append(time.perf_counter() - start)
        table.append((f"DuckDB {name}, ms", f"{1000 * statistics.median(times):.1f}"))
    start = time.perf_counter()
    con2 = big.connect()
    con2.execute(QUERIES["count by status"]).fetchall()
    table.append(
        ("DuckDB connect (100 manifest files) + first query, ms", f"{1000 * (time.perf_counter() - start):.1f}")
    )
    return table


def print_table(table: list[tuple[str, str]]) -> None:
    """A two-column (measure, value) table, aligned."""
    width = max(len(k) for k, _ in table)
    print(f"{'measure':<{width}}  value")
    print(f"{'-' * width}  -----")
    for key, value in table:
        print(f"{key:<{width}}  {value}")


if __name__ == "__main__":
    main()
