"""Latency of the REST service under load: GET /jobs/{id} while a job runs, and the store-stats route.

Starts ``caesar serve`` as a subprocess on a free loopback port (its own local Ray, 2 CPUs, one labeler actor)
over a small synthetic archive, labels a short job to have a committed epoch, then starts a longer job and
fires rounds of 200 concurrent requests at each route. Everything it starts it stops.

    .venv/bin/python benchmarks/bench_service.py [--rounds 3] [--concurrency 200]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
from results import ResultFile, add_json_argument  # benchmarks/ is on sys.path when a script runs from there

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "bench-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _job(store: str, max_pairs: int) -> dict[str, Any]:
    return {
        "dataset": "kitti",
        "archive_root": "kitti",
        "pairs": {"protocol": "train", "split": "test", "max_pairs": max_pairs},
        "teacher": {"version": "t0", "small": True},
        "labeler": "nn",
        "store": store,
        "shard_size": 2,
    }


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _wait(client: httpx.Client, job_id: str, states: set[str], timeout_s: float = 600.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        job: dict[str, Any] = client.get(f"/jobs/{job_id}").json()
        if job["state"] in states:
            return job
        if time.monotonic() > deadline:
            raise TimeoutError(f"job {job_id} still {job['state']}")
        time.sleep(0.25)


async def _burst(url: str, path: str, n: int) -> list[float]:
    """Latencies (ms) of ``n`` concurrent GETs of ``path``; raises on any non-200."""
    limits = httpx.Limits(max_connections=n, max_keepalive_connections=n)
    async with httpx.AsyncClient(base_url=url, headers=AUTH, limits=limits, timeout=120.0) as http:

        async def one() -> float:
            start = time.perf_counter()
            response = await http.get(path)
            if response.status_code != 200:
                raise RuntimeError(f"GET {path}: {response.status_code} {response.text[:200]}")
            return (time.perf_counter() - start) * 1000

        return list(await asyncio.gather(*(one() for _ in range(n))))


def _row(name: str, latencies: list[float], seconds: float) -> dict[str, Any]:
    ordered = sorted(latencies)
    p99 = ordered[max(0, int(0.99 * len(ordered)) - 1)]
    return {
        "route": name,
        "requests": len(ordered),
        "p50 ms": round(statistics.median(ordered), 1),
        "p99 ms": round(p99, 1),
        "max ms": round(ordered[-1], 1),
        "req/s": round(len(ordered) / seconds),
    }


def _line(row: dict[str, Any]) -> str:
    return (
        f"| {row['route']:<42} | {row['requests']:>8} | {row['p50 ms']:>8.1f} | {row['p99 ms']:>8.1f} | "
        f"{row['max ms']:>8.1f} | {row['req/s']:>8} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="bursts per route")
    parser.add_argument("--concurrency", type=int, default=200, help="requests per burst")
    add_json_argument(parser, "bench_service")
    args = parser.parse_args()
    result = ResultFile.start("bench_service", vars(args))

    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    with tempfile.TemporaryDirectory(prefix="caesar-bench-") as tmp:
        base = Path(tmp)
        synthesize(
            base / "archive", SynthConfig(seed=7, sequences=(SynthSequence(name="08", split="test", frames=70),))
        )
        (base / "stores").mkdir()
        port = _free_port()
        url = f"http://127.0.0.1:{port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("CAESAR_")} | {
            "CAESAR_DATA_ROOTS": str(base / "archive"),
            "CAESAR_STORE_ROOTS": str(base / "stores"),
            "CAESAR_JOB_DB": str(base / "jobs.duckdb"),
            "CAESAR_TOKEN": TOKEN,
            "CAESAR_RAY_NUM_CPUS": "2",
            "CAESAR_NUM_WORKERS": "1",
            "PYTHONPATH": str(ROOT),
        }
        code = "import sys; from service.cli import app; sys.argv = ['caesar', *sys.argv[1:]]; app()"
        log = (base / "service.log").open("wb")
        proc = subprocess.Popen(
            [sys.executable, "-c", code, "serve", "--port", str(port), "--log-level", "warning"],
            cwd=ROOT,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        rows = []
        try:
            with httpx.Client(base_url=url, headers=AUTH, timeout=30.0) as client:
                for _ in range(600):
                    try:
                        if client.get("/healthz").status_code == 200:
                            break
                    except httpx.HTTPError:
                        time.sleep(0.1)
                small = client.post("/jobs", json=_job("bench/stats", 8)).json()["id"]
                _wait(client, small, {"succeeded", "failed"})
                stats_path = "/stores/bench/stats/epochs/0/stats"
                start = time.perf_counter()
                client.get(stats_path).raise_for_status()
                cold = (time.perf_counter() - start) * 1000

                running = client.post("/jobs", json=_job("bench/running", 60)).json()["id"]
                _wait(client, running, {"running"})
                for name, path in (
                    ("GET /jobs/{id} (job running)", f"/jobs/{running}"),
                    ("GET stats (cached)", stats_path),
                ):
                    latencies: list[float] = []
                    start = time.perf_counter()
                    for _ in range(args.rounds):
                        latencies += asyncio.run(_burst(url, path, args.concurrency))
                    rows.append(_row(f"{name}, {args.concurrency} concurrent", latencies, time.perf_counter() - start))
                rows.append(_row("GET stats, first call (DuckDB aggregates)", [cold], cold / 1000))
                client.post(f"/jobs/{running}/cancel")
                _wait(client, running, {"cancelled", "succeeded", "failed"})
                latencies = []  # the same requests with no job running: the service's own cost
                start = time.perf_counter()
                for _ in range(args.rounds):
                    latencies += asyncio.run(_burst(url, f"/jobs/{running}", args.concurrency))
                rows.insert(
                    1,
                    _row(
                        f"GET /jobs/{{id}} (idle), {args.concurrency} concurrent",
                        latencies,
                        time.perf_counter() - start,
                    ),
                )
        finally:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(30)
            log.close()
    print(f"| {'route':<42} | {'requests':>8} | {'p50 ms':>8} | {'p99 ms':>8} | {'max ms':>8} | {'req/s':>8} |")
    print(f"|{'-' * 44}|{'-' * 10}:|{'-' * 10}:|{'-' * 10}:|{'-' * 10}:|{'-' * 10}:|")
    print("\n".join(_line(row) for row in rows))
    result.write({"routes": rows}, args.json)


if __name__ == "__main__":
    main()
