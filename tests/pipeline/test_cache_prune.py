"""``prune_cache``: a scan cache brought under a size cap, least recently used entries first."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipeline.scan_cache import MANIFEST, ScanCacheError, prune_cache


def cache_root(tmp_path: Path, sizes_and_times: list[tuple[int, float]]) -> tuple[Path, list[Path]]:
    """A cache root with one entry per (bytes, last use as a Unix time), in two key folders."""
    root = tmp_path / "cache"
    root.mkdir()
    (root / MANIFEST).write_text('{"format": "caesar.scan_cache", "format_version": 1}')
    entries = []
    for k, (size, used) in enumerate(sizes_and_times):
        key = root / f"seg=abc/voxel=0.3/{'float16' if k % 2 else 'float32'}"
        path = key / f"{k:02d}" / f"{k:02d}{'0' * 30}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.touch()
        os.truncate(path, size)  # sparse: the size without the disk space
        os.utime(path, (used, used))
        entries.append(path)
    return root, entries


def test_the_least_recently_used_go_first_until_the_cap_holds(tmp_path: Path) -> None:
    root, entries = cache_root(tmp_path, [(100, 5000.0), (300, 1000.0), (200, 3000.0), (400, 4000.0)])
    result = prune_cache(root, 650)
    # by last use: 300 B (t=1000) then 200 B (t=3000) go; 100 + 400 = 500 <= 650 stay
    assert (result.removed, result.bytes_removed, result.bytes_left) == (2, 500, 500)
    assert [p.exists() for p in entries] == [True, False, False, True]
    assert prune_cache(root, 650).removed == 0  # already under the cap
    assert prune_cache(root, 0).bytes_left == 0


def test_a_read_after_the_write_counts_as_use(tmp_path: Path) -> None:
    root, entries = cache_root(tmp_path, [(100, 1000.0), (100, 2000.0)])
    os.utime(entries[0], (9000.0, 1000.0))  # read at t=9000, written at 1000: the newer use
    prune_cache(root, 100)
    assert [p.exists() for p in entries] == [True, False]


def test_bad_roots_and_caps_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ScanCacheError, match="not a scan cache root"):
        prune_cache(tmp_path, 10)
    root, _ = cache_root(tmp_path, [(10, 1.0)])
    with pytest.raises(ValueError, match="max_bytes"):
        prune_cache(root, -1)


def test_the_cli_prunes_to_the_cap(tmp_path: Path) -> None:
    from service.cli import app

    root, entries = cache_root(tmp_path, [(600_000_000, 1.0), (500_000_000, 2.0)])
    result = CliRunner().invoke(app, ["cache", "prune", "--cache-root", str(root), "--max-gb", "0.5"])
    assert result.exit_code == 0, result.output
    assert "1 entries removed (0.60 GB), 0.50 GB left" in result.output
    assert [p.exists() for p in entries] == [False, True]
