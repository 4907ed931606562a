"""The package as a user installs it: ``python -m build``, the wheel in a fresh virtual environment outside the
tree, and its ``caesar`` command run there (package data, segmenter entry points and dependencies declared)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# the dashboard's files, read where the installed package puts them
UI_CHECK = """
from pathlib import Path
from service.api.routes.ui import ASSETS, UI_DIR
assert "site-packages" in UI_DIR.parts, UI_DIR
print(sorted(name for name in ASSETS if (UI_DIR / name).is_file()))
"""


def run(command: list[str], cwd: Path, env: dict[str, str], timeout_s: float) -> str:
    result = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s)
    assert result.returncode == 0, f"{command}: {result.stdout[-3000:]}{result.stderr[-3000:]}"
    return result.stdout


@pytest.mark.slow
def test_the_wheel_installs_and_labels(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("CAESAR_", "RAY_ADDRESS", "PYTHON"))}
    dist = tmp_path / "dist"
    run([sys.executable, "-m", "build", "--outdir", str(dist), str(ROOT)], tmp_path, env, 600)
    wheels = sorted(dist.glob("caesar_labels-*.whl"))
    assert len(wheels) == 1 and len(list(dist.glob("caesar_labels-*.tar.gz"))) == 1

    # a fresh environment from the base interpreter (not this venv), the wheel with the development pins
    venv = tmp_path / "venv"
    run([sys.executable, "-m", "venv", str(venv)], tmp_path, env, 120)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--no-compile"]
    run([*pip, "-c", str(ROOT / "constraints" / "dev.txt"), str(wheels[0])], tmp_path, env, 900)

    caesar = str(venv / "bin" / "caesar")
    assert "label" in run([caesar, "--help"], tmp_path, env, 60)
    assert run([str(venv / "bin" / "python"), "-c", UI_CHECK], tmp_path, env, 60).strip() == str(
        ["app.js", "index.html", "style.css"]
    )
    run(
        [caesar, "synth", "--out", "archive", "--sequences", "08:test:2,09:test:2", "--layouts", "kitti"],
        tmp_path,
        env,
        300,
    )
    label = [
        caesar,
        "label",
        "--local",
        "--archive-root",
        "archive/kitti",
        "--store",
        "store",
        "--teacher-version",
        "t0",
    ]
    label += ["--small", "--segmenter", "oracle", "--split", "test", "--max-pairs", "2", "--workers", "1"]
    run(label, tmp_path, env | {"CAESAR_RAY_NUM_CPUS": "2"}, 600)
    stats = json.loads(run([caesar, "store", "stats", "store", "--epoch", "0", "--json"], tmp_path, env, 120))
    assert stats["pairs"] == 2 and stats["by_status"] == {"ok": 2}
