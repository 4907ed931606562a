"""Result files of the benchmarks: one JSON per run with its command, code, machine, settings and figures.

Every benchmark script writes one through ``ResultFile`` (``--json PATH``; the default is
``benchmarks/results/<name>.json``), and ``benchmarks/render.py`` renders the docs' tables from those files.

    result = ResultFile.start("bench_scan_cache", vars(args))
    ...
    result.write({"hit_ms": 9.8, "recompute_ms": 120.0}, args.json)
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

RESULTS_DIR = Path(__file__).resolve().parent / "results"
REPO_ROOT = Path(__file__).resolve().parents[1]
VECTOR_FLAGS = (
    "sse4_2",
    "avx",
    "avx2",
    "fma",
    "avx512f",
    "avx512bw",
    "avx512vl",
    "avx512_vnni",
    "amx_tile",
    "neon",
    "asimd",
)


def add_json_argument(parser: argparse.ArgumentParser, name: str) -> None:
    """``--json PATH``: where the run's result file goes (default ``benchmarks/results/<name>.json``)."""
    parser.add_argument(
        "--json",
        type=Path,
        default=RESULTS_DIR / f"{name}.json",
        help=f"write the run's result file here (default: benchmarks/results/{name}.json)",
    )


def _git(*args: str) -> str:
    try:
        done = subprocess.run(["git", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return ""
    return done.stdout.strip()


def code_version() -> dict[str, Any]:
    """The commit the run's code comes from and whether the tree had uncommitted changes (outside results/)."""
    status = [line for line in _git("status", "--porcelain").splitlines() if "benchmarks/results/" not in line]
    return {"commit": _git("rev-parse", "HEAD") or None, "dirty": bool(status)}


def _cpu_info() -> tuple[str, list[str]]:
    model, flags = "", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and not model:
                model = value.strip()
            elif key.strip() in ("flags", "Features") and not flags:
                flags = set(value.split())
    except OSError:
        pass
    return model or platform.processor() or platform.machine(), [flag for flag in VECTOR_FLAGS if flag in flags]


def _memory_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def _load() -> list[float] | None:
    try:
        return [round(value, 2) for value in os.getloadavg()]
    except OSError:
        return None


def machine() -> dict[str, Any]:
    """The machine and the numeric libraries the figures depend on."""
    import numba
    import numpy
    import torch

    model, vector = _cpu_info()
    return {
        "cpu": model,
        "vector_extensions": vector,
        "cores": os.cpu_count(),
        "memory_gib": _memory_gib(),
        "os": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "mkl": bool(torch.backends.mkl.is_available()),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "numpy": numpy.__version__,
        "numba": numba.__version__,
        "numba_threads": numba.config.NUMBA_NUM_THREADS,
    }


@dataclass
class ResultFile:
    """One benchmark run: started before the measurements (load before), written after them (load after)."""

    benchmark: str
    settings: dict[str, Any]
    command: list[str] = field(default_factory=lambda: [Path(sys.executable).name, *sys.argv])
    started: str = field(default_factory=lambda: dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"))
    load_before: list[float] | None = field(default_factory=_load)

    @classmethod
    def start(cls, benchmark: str, settings: dict[str, Any]) -> ResultFile:
        return cls(benchmark, {key: _plain(value) for key, value in settings.items() if key != "json"})

    def write(self, figures: dict[str, Any], path: Path | None = None) -> Path:
        """Write the result file (``path``, default ``benchmarks/results/<benchmark>.json``) and return its path."""
        path = Path(path) if path is not None else RESULTS_DIR / f"{self.benchmark}.json"
        record = {
            "benchmark": self.benchmark,
            "command": " ".join(self.command),
            "date": self.started,
            "code": code_version(),
            "machine": {**machine(), "load_before": self.load_before, "load_after": _load()},
            "settings": self.settings,
            "figures": _plain(figures),
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(record, indent=2, sort_keys=False) + "\n")
        tmp.replace(path)
        print(f"results: {path}")
        return path


def _plain(value: Any) -> Any:
    """JSON-ready: paths as strings, numpy scalars and arrays as numbers and lists, containers recursively."""
    if isinstance(value, dict):
        return {str(key): _plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "tolist"):
        return value.tolist()
    return value


def load(path: Path) -> dict[str, Any]:
    """A result file as written by ``ResultFile.write``."""
    return json.loads(Path(path).read_text())
