"""Jobs on a real local Ray: a full job, corrupt scans, resume, backpressure, cancellation, refusals."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from schemas.jobs import JobProgress, JobSpec, PairSelection
from workers.driver import IN_FLIGHT_PER_ACTOR, execute_job, run_job
from workers.shards import plan_job
from workers.store import open_store

pytestmark = pytest.mark.usefixtures("ray_local")


def test_job_over_the_synthetic_archive(synthetic_archive: Path, tmp_path: Path) -> None:
    from tests.workers.conftest import make_spec

    spec = make_spec(
        synthetic_archive / "kitti",
        tmp_path / "store",
        pairs=PairSelection(protocol="train", split="test", i_max=3, max_pairs=4),
        shard_size=2,
    )
    n_pairs = plan_job(spec).num_pairs
    seen: list[JobProgress] = []
    final = run_job(spec, "job-full", on_progress=seen.append)
    assert final.state == "succeeded", final.error
    assert (final.pairs_done, final.pairs_total, final.shards.committed) == (n_pairs, n_pairs, 2)
    assert [p.pairs_done for p in seen] == sorted(p.pairs_done for p in seen)  # monotone
    assert any(p.pairs_per_second > 0 and p.eta_seconds is not None for p in seen if p.state == "running")
    store = open_store(spec.store)
    con = store.connect()
    [(count, distinct)] = con.execute("SELECT count(*), count(DISTINCT pair_id) FROM pairs WHERE epoch = 0").fetchall()
    assert count == distinct == n_pairs
    [(ok, with_gt, hashed)] = con.execute(
        "SELECT count(*) FILTER (status = 'ok'), count(gt_inlier_ratio), count(*) FILTER (len(source_hash) = 32) "
        "FROM pairs"
    ).fetchall()
    assert ok == with_gt == hashed == n_pairs
    manifest = store.epoch(0).manifest
    assert manifest.complete and manifest.teacher_version == "t0" and manifest.rows == n_pairs
    assert manifest.job_spec["labeler"] == "nn"


def test_corrupt_scans_become_failed_rows(
    small_kitti: Path, tmp_path: Path, spec_factory: Callable[..., JobSpec]
) -> None:
    archive = tmp_path / "archive"
    shutil.copytree(small_kitti, archive)
    spec = spec_factory(archive_root=archive)
    pairs = plan_job(spec).pairs
    truncated, garbled = pairs[0].source, pairs[-1].target
    velodyne = archive / "sequences" / "08" / "velodyne"
    data = (velodyne / f"{truncated:06d}.bin").read_bytes()
    (velodyne / f"{truncated:06d}.bin").write_bytes(data[: len(data) // 2 + 3])  # not a whole number of points
    garbage = np.full(len((velodyne / f"{garbled:06d}.bin").read_bytes()) // 4, np.nan, np.float32)
    (velodyne / f"{garbled:06d}.bin").write_bytes(garbage.tobytes())  # same size, every coordinate NaN
    final = run_job(spec, "job-corrupt")
    assert final.state == "succeeded", final.error
    bad = {p.pair_id for p in pairs if {p.source, p.target} & {truncated, garbled}}
    rows = open_store(spec.store).connect().execute("SELECT pair_id, status, error FROM pairs").fetchall()
    assert len(rows) == len(pairs) and final.pairs_failed == len(bad)
    for pair_id, status, error in rows:
        assert (status == "failed") == (pair_id in bad), (pair_id, error)
    reasons = {pair_id: error for pair_id, status, error in rows if status == "failed"}
    assert all(reasons.values())
    assert any("unreadable scan" in e and "not a multiple of 16" in e for e in reasons.values())
    garbled_pair = next(
        p.pair_id for p in pairs if garbled in (p.source, p.target) and truncated not in (p.source, p.target)
    )
    assert reasons[garbled_pair], reasons


def test_rerun_after_all_shards_committed_only_rewrites_the_manifest(spec_factory: Callable[..., JobSpec]) -> None:
    spec = spec_factory(pairs=PairSelection(protocol="eval", sampler="dense", split="test", max_pairs=4))
    first = execute_job(spec, "job-rerun")
    assert first.progress.state == "succeeded"
    store = open_store(spec.store)
    attempts, manifest = store.attempts(0), store.epoch(0).manifest
    again = execute_job(spec, "job-rerun")
    assert again.progress.state == "succeeded" and again.progress.pairs_done == 4
    assert again.workers == 0 and again.attempts == {} and again.resumed_shards == 2
    assert store.attempts(0) == attempts == {0: [0], 1: [0]}
    rewritten = store.epoch(0).manifest
    assert rewritten.files == manifest.files and rewritten.created_at >= manifest.created_at


def test_in_flight_work_is_bounded(spec_factory: Callable[..., JobSpec]) -> None:
    spec = spec_factory(shard_size=1, pairs=PairSelection(protocol="eval", sampler="dense", split="test", max_pairs=5))
    running: list[int] = []
    report = execute_job(spec, "job-bounded", on_progress=lambda p: running.append(p.shards.running), num_workers=1)
    assert report.progress.state == "succeeded"
    assert report.in_flight_bound == IN_FLIGHT_PER_ACTOR == 2
    assert report.max_in_flight == 2  # the bound was reached, never exceeded
    assert max(running) <= 2
    assert sum(report.attempts.values()) == 5


def test_cancel_stops_scheduling_and_a_rerun_resumes(spec_factory: Callable[..., JobSpec]) -> None:
    spec = spec_factory(shard_size=1, pairs=PairSelection(protocol="eval", sampler="dense", split="test", max_pairs=5))
    progress: list[JobProgress] = []
    cancelled = execute_job(
        spec, "job-cancel", on_progress=progress.append, should_cancel=lambda: any(p.shards.committed for p in progress)
    )
    assert cancelled.progress.state == "cancelled"
    assert "cancelling" in {p.state for p in progress}
    store = open_store(spec.store)
    assert store.epochs() == []  # no manifest
    done_before = store.commit_records(0)
    assert 1 <= len(done_before) < 5
    resumed = execute_job(spec, "job-cancel")
    assert resumed.progress.state == "succeeded" and resumed.resumed_shards == len(done_before)
    assert set(resumed.attempts).isdisjoint(done_before)  # committed shards were not labeled again
    assert {s: a for s, a in store.attempts(0).items() if s in done_before} == {s: [0] for s in done_before}
    assert store.connect().execute("SELECT count(DISTINCT pair_id), count(*) FROM pairs").fetchone() == (5, 5)


def test_a_second_teacher_on_an_epoch_is_refused(spec_factory: Callable[..., JobSpec]) -> None:
    spec = spec_factory(pairs=PairSelection(protocol="eval", sampler="dense", split="test", max_pairs=2))
    assert run_job(spec, "job-t0").state == "succeeded"
    other = spec.model_copy(update={"teacher": spec.teacher.model_copy(update={"version": "t1"})})
    final = run_job(other, "job-t1")
    assert final.state == "failed" and "labeled by teacher 't0'" in final.error


def test_bad_labeler_options_fail_the_job_with_the_reason(spec_factory: Callable[..., JobSpec]) -> None:
    spec = spec_factory(labeler_options={"no_such_option": 1})
    final = run_job(spec, "job-bad-options")
    assert final.state == "failed"
    assert "LabelerOptionsError" in final.error and "no_such_option" in final.error
    assert open_store(spec.store, create=True).claim(0) is None  # refused before claiming the epoch


def test_a_job_counts_the_published_pairs_below_its_confidence_threshold(
    spec_factory: Callable[..., JobSpec],
) -> None:
    spec = spec_factory(
        pairs=PairSelection(protocol="eval", sampler="dense", split="test", max_pairs=4), min_confidence=0.5
    )
    final = run_job(spec, "job-confidence")
    assert final.state == "succeeded", final.error
    con = open_store(spec.store).connect()
    [(below, ok)] = con.execute(
        "SELECT count(*) FILTER (status = 'ok' AND confidence < 0.5), count(*) FILTER (status = 'ok') FROM pairs"
    ).fetchall()
    assert final.pairs_below_confidence == below and ok == 4
    # the same spec without a threshold counts nothing (None, not 0: it was not asked)
    again = run_job(spec.model_copy(update={"min_confidence": 0.0}), "job-confidence-off")
    assert again.state == "succeeded" and again.pairs_below_confidence is None


def test_actor_deaths_fail_a_job_only_while_no_shard_commits_between_them(spec_factory: Callable[..., JobSpec]) -> None:
    """A long job meets an actor death now and then (a node lost, an actor killed): that is no reason to fail it.
    The job fails when actors keep dying with nothing committed in between (2 * (max_retries + 2) for 2 slots)."""
    from schemas.label_store import CommitRecord
    from workers.driver import _FatalJobError, _JobRun

    run = _JobRun(spec_factory(max_retries=0), "job-deaths", None, lambda: False, 2)
    run.slots = [run.new_slot(0, 0), run.new_slot(1, 0)]
    try:
        for shard in range(12):  # 12 deaths in all, each followed by a commit: more than any count per job allowed
            run.replace(shard % 2, run.slots[shard % 2].generation, "killed")
            record = CommitRecord(
                epoch=0, shard=shard, attempt=0, file=f"part-{shard}.parquet", rows=1, row_groups=1,
                n_ok=1, n_failed=0, n_labels=1, bytes=1, job_id="job-deaths",
            )  # fmt: skip
            run.commit(shard, record)
        assert run.report.replaced_actors == 12
        for death in range(4):  # the limit: deaths with no commit in between
            run.replace(death % 2, run.slots[death % 2].generation, "killed")
        with pytest.raises(_FatalJobError, match=r"keep dying \(5 replaced since a shard last committed, 17 in all\)"):
            run.replace(0, run.slots[0].generation, "killed")
    finally:
        run.stop_actors()
