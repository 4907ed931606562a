"""The scan cache on a real local Ray: the archive build job (resumed after a partial run, a bad entry replaced, a
corrupt scan reported), labeling jobs that fill then read one cache and say so, an unwritable cache root."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from pipeline.archives import open_archive
from pipeline.scan_cache import ScanCache, cache_stats, segmenter_hash
from pipeline.segmentation.base import make_segmenter
from schemas.jobs import JobSpec, PairSelection, SegmenterSpec
from workers.cache_build import CacheBuildSpec, build_cache, plan_scans
from workers.driver import run_job
from workers.store import open_store

pytestmark = pytest.mark.usefixtures("ray_local")
FAST_CAESAR = {"satr": {"steps_per_iteration": 2, "max_iterations": 1}, "rls": {"sc2": {"max_correspondences": 500}}}


def test_the_build_job_resumes_replaces_a_bad_entry_and_reports_a_corrupt_scan(
    small_kitti: Path, tmp_path: Path
) -> None:
    archive_root = tmp_path / "kitti"
    shutil.copytree(small_kitti, archive_root)
    spec = CacheBuildSpec(
        archive_root=str(archive_root), cache_root=str(tmp_path / "cache"), segmenter=SegmenterSpec(name="oracle"),
        shard_size=3,
    )  # fmt: skip
    scans = plan_scans(open_archive("kitti", archive_root), ["08"])[:10]
    first = build_cache(spec, scans[:4], num_workers=2)  # a partial run
    assert (first.scans, first.computed, first.hits, first.replaced, first.failed) == (4, 4, 0, 0, [])
    assert first.bytes_per_scan > 0

    oracle = make_segmenter("oracle")
    cache = ScanCache(spec.cache_root, oracle, segmenter_hash("oracle", None), spec.voxel_size)
    scan0 = open_archive("kitti", archive_root).load(*scans[0])
    entry = Path(cache.entry_path(scan0.content_hash))
    entry.write_bytes(entry.read_bytes()[:100])  # a truncated entry
    velodyne = archive_root / "sequences" / "08" / "velodyne" / f"{scans[6][1]:06d}.bin"
    velodyne.write_bytes(velodyne.read_bytes()[:-3])  # not a whole number of points
    seen: list[int] = []
    second = build_cache(spec, scans, num_workers=2, on_progress=lambda stats: seen.append(stats.scans))
    assert (second.scans, second.hits, second.replaced, second.computed) == (10, 3, 1, 5)
    [(scan_id, reason)] = second.failed
    assert scan_id == f"08/{scans[6][1]:06d}" and str(velodyne) in reason
    assert seen == sorted(seen) and seen[-1] == 10
    [key] = cache_stats(spec.cache_root)
    assert key.entries == 9 and key.segmenter == "oracle" and key.precision == "float16"


def caesar_spec(spec_factory: Callable[..., JobSpec], cache: Path, epoch: int) -> JobSpec:
    return spec_factory(
        labeler="caesar",
        labeler_options=FAST_CAESAR,
        segmenter=SegmenterSpec(name="oracle"),
        cache=str(cache),
        pairs=PairSelection(protocol="train", split="test", max_pairs=2, seed=epoch),
        shard_size=1,
        epoch=epoch,
    )


def test_labeling_jobs_fill_the_cache_then_read_it_and_count_what_they_replaced(
    spec_factory: Callable[..., JobSpec], tmp_path: Path
) -> None:
    cache = tmp_path / "cache"
    first = run_job(caesar_spec(spec_factory, cache, 0), "cache-e0", num_workers=1)
    assert first.state == "succeeded", first.error
    assert first.cache_misses > 0 and first.cache_replaced == 0
    assert first.cache_hits + first.cache_misses == 4  # two scans per pair, two pairs
    [key] = cache_stats(cache)
    next(iter((cache / key.folder).glob("*/*.npz"))).write_bytes(b"not an npz")  # one bad entry
    again = run_job(caesar_spec(spec_factory, cache, 0).model_copy(update={"epoch": 1}), "cache-e1", num_workers=1)
    assert again.state == "succeeded", again.error
    assert (again.cache_hits, again.cache_misses, again.cache_replaced) == (3, 0, 1)


def test_a_job_with_an_unwritable_cache_root_fails_before_claiming_its_epoch(
    spec_factory: Callable[..., JobSpec], tmp_path: Path
) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    spec = caesar_spec(spec_factory, blocker / "cache", 0)
    final = run_job(spec, "cache-unwritable", num_workers=1)
    assert final.state == "failed" and str(blocker / "cache") in final.error
    assert open_store(spec.store, create=True).claim(0) is None


def test_the_cache_cli_refuses_bad_input(small_kitti: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from service.cli import app

    runner = CliRunner()
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    build = ["cache", "build", "--archive-root", str(small_kitti), "--segmenter", "oracle", "--sequences", "08"]
    unwritable = runner.invoke(app, [*build, "--cache-root", str(blocker / "cache")])
    assert unwritable.exit_code == 2 and "--cache-root" in unwritable.output and "a-file" in unwritable.output
    unknown = runner.invoke(app, [*build, "--cache-root", str(tmp_path / "c"), "--segmenter", "sphereformer"])
    assert unknown.exit_code == 2 and "unknown segmenter" in unknown.output
    not_a_cache = runner.invoke(app, ["cache", "stats", "--cache-root", str(tmp_path)])
    assert not_a_cache.exit_code == 2 and "not a scan cache root" in not_a_cache.output


@pytest.mark.slow
def test_caesar_cache_build_fills_an_archive_and_stats_reports_it(small_kitti: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from service.cli import app

    runner = CliRunner()
    build = ["cache", "build", "--archive-root", str(small_kitti), "--segmenter", "oracle"]
    built = runner.invoke(app, [*build, "--split", "test", "--cache-root", str(tmp_path / "c"), "--workers", "2"])
    assert built.exit_code == 0, built.output
    assert "0 already present, 40 computed, 0 replaced, 0 failed" in built.output
    stats = runner.invoke(app, ["cache", "stats", "--cache-root", str(tmp_path / "c")])
    assert stats.exit_code == 0 and "oracle" in stats.output and "1 keys, 40 entries" in stats.output
