"""The clone alone is enough: its tracked files, copied into an empty folder, hold every real sample the tests read."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.samples import FILES, missing

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"

# a pytest plugin that keeps only the tests using the real samples (the shared_data fixture, directly or not)
SAMPLE_USERS_PLUGIN = """
def pytest_collection_modifyitems(config, items):
    keep = [item for item in items if "shared_data" in getattr(item, "fixturenames", ())]
    config.hook.pytest_deselected(items=[item for item in items if item not in keep])
    items[:] = keep
"""


@pytest.fixture(scope="module")
def clone_copy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The files git tracks (as the index holds them), copied alone into an empty folder."""
    if not (ROOT / ".git").exists():
        pytest.fail(f"{ROOT} is not a git checkout: the check copies the files git tracks")
    listing = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=60)
    copy = tmp_path_factory.mktemp("clone") / "caesar-labels"
    for name in listing.stdout.decode().split("\0"):
        if name and (ROOT / name).is_file():  # a tracked file deleted in the work tree is not copied
            (copy / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, copy / name)
    return copy


def test_the_samples_are_tracked_and_listed(clone_copy: Path) -> None:
    copied = clone_copy / "tests" / "data"
    assert missing(copied) == []
    for name in FILES:
        assert (copied / name).read_bytes() == (DATA / name).read_bytes(), name
    # every sample file in tests/data is in FILES: no test reads a file the list (and so this check) misses
    on_disk = {p.relative_to(DATA).as_posix() for p in DATA.rglob("*") if p.is_file()}
    notes = {name for name in on_disk if name.endswith(("README.md", "SOURCE.md"))}
    assert on_disk - notes == set(FILES)
    assert {p.relative_to(copied).as_posix() for p in copied.rglob("*") if p.is_file()} == on_disk
    assert all((copied / Path(name).parts[0] / "SOURCE.md").is_file() for name in FILES)  # source and licence


def test_a_missing_sample_fails_loudly(tmp_path: Path) -> None:
    """A test reading a sample fails (not skips) naming the root and the files when they are absent."""
    (tmp_path / "semantickitti_scan").mkdir()
    (tmp_path / "semantickitti_scan" / "000000.bin").write_bytes(b"")
    env = os.environ | {"CAESAR_SHARED_DATA": str(tmp_path)}
    test = "tests/pipeline/archives/test_formats.py::test_read_label_semantickitti_counts"
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", test],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 1, result.stdout
    assert f"real LiDAR samples missing under {tmp_path}: semantickitti_scan/000000.label" in result.stdout
    assert "1 error" in result.stdout.splitlines()[-1]


@pytest.mark.slow
def test_the_tests_reading_samples_pass_in_the_copy(clone_copy: Path, tmp_path: Path) -> None:
    """Every test using the samples, run from the copy with no CAESAR_SHARED_DATA: none needs a file beside it."""
    (tmp_path / "sample_users.py").write_text(SAMPLE_USERS_PLUGIN)
    env = {k: v for k, v in os.environ.items() if k != "CAESAR_SHARED_DATA"}
    env["PYTHONPATH"] = f"{clone_copy}{os.pathsep}{tmp_path}"
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-x", "-m", "not slow", "-p", "sample_users", "-p", "no:cacheprovider"],
        cwd=clone_copy,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-2000:]
    assert " passed" in result.stdout.splitlines()[-1]
