"""A short seeded chaos run (``benchmarks/chaos.py``): faults at random over labeling jobs on a multi-node Ray and
over the service, then every invariant must hold.

The run is a subprocess with its own S3 server, cluster and service, so this session's Ray and S3 server stay
untouched; its result file says which invariant broke and for which job.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests import s3_server

ROOT = Path(__file__).resolve().parents[2]
SEED = 11
RUN_TIMEOUT_S = 900


@pytest.mark.slow
def test_a_short_seeded_chaos_run_keeps_every_invariant(tmp_path: Path) -> None:
    result = tmp_path / "chaos.json"
    env = {k: v for k, v in os.environ.items() if k not in (s3_server.PORT_ENV, "AWS_ENDPOINT_URL", "RAY_ADDRESS")}
    command = [
        sys.executable,
        "benchmarks/chaos.py",
        "--minutes",
        "2",
        "--seed",
        str(SEED),
        "--pairs",
        "4",
        "--json",
        str(result),
    ]
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert result.is_file(), done.stdout[-3000:] + done.stderr[-5000:]
    figures = json.loads(result.read_text())["figures"]
    broken = [row for row in figures["invariants"] if not row["holds"]]
    assert not broken and done.returncode == 0, (broken, done.stdout[-3000:])
    injected = {row["fault"]: row["injected"] for row in figures["faults"]}
    assert sum(injected.values()) >= 4 and sum(1 for n in injected.values() if n) >= 3, injected
    assert {row["via"] for row in figures["jobs"]} == {"cluster", "service"}, figures["jobs"]
