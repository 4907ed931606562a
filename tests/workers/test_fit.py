"""``caesar fit`` on real stores: every committed epoch trained with best.pt and the EMA teacher, bad input refused
before training, skipped rows counted, --follow picking up a commit, a bucket store, a killed rank resumed."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from pipeline.fcgf import load_checkpoint
from pipeline.student.ema import parameter_distance
from service.cli import app
from workers.fit import FIT_STATE
from workers.store import open_store

runner = CliRunner()
TINY = ["--small", "--batch-size", "1", "--val-pairs-per-bin", "1"]


def fit(*args: object) -> tuple[int, str]:
    result = runner.invoke(app, ["fit", *(str(a) for a in args)])
    return result.exit_code, result.output


def records(out: Path) -> list[dict[str, object]]:
    return list(json.loads((out / FIT_STATE).read_text())["records"])


@pytest.mark.slow
def test_fit_trains_every_committed_epoch_with_best_and_the_ema_teacher(
    labeled_store: Path, one_torch_thread: None, tmp_path: Path
) -> None:
    out = tmp_path / "fit"
    store = open_store(str(labeled_store))
    confidences = sorted(float(c) for c in store.epoch(1).read(columns=["confidence"])["confidence"].to_pylist())
    threshold = (confidences[len(confidences) // 2 - 1] + confidences[len(confidences) // 2]) / 2  # some on each side
    code, output = fit("--store", labeled_store, "--out", out, *TINY, "--min-confidence", threshold)
    assert code == 0, output
    done = records(out)
    assert [r["store_epoch"] for r in done] == [0, 1] and [r["teacher_update"] for r in done] == ["copy", "ema"]
    for r in done:
        manifest = store.epoch(int(r["store_epoch"])).manifest  # type: ignore[call-overload]
        assert (r["pairs"], r["failed"]) == (manifest.rows, manifest.rows - manifest.n_ok)
        columns = ["status", "source_index", "confidence"]
        rows = store.epoch(int(r["store_epoch"])).read(columns=columns).to_pylist()  # type: ignore[call-overload]
        labeled = [row for row in rows if row["status"] == "ok" and row["source_index"]]
        below = sum(1 for row in labeled if (row["confidence"] or 0.0) < threshold)
        assert r["below_confidence"] == below and r["trained"] == len(labeled) - below
    assert done[1]["below_confidence"] > 0 and done[1]["trained"] > 0
    # the EMA: teacher 2 = 0.2 * teacher 1 + 0.8 * student 1, so it stays 0.2 x as far from the student
    teacher1, _ = load_checkpoint(out / "teachers" / "teacher-e001.pt")
    teacher2, _ = load_checkpoint(out / "teachers" / "teacher-e002.pt")
    student1, extra = load_checkpoint(out / "checkpoints" / "student-e001.pt")
    assert parameter_distance(teacher1, student1) > 1e-3  # epoch 1 trained the student away from teacher 1
    assert done[1]["teacher_distance"] == pytest.approx(0.2 * parameter_distance(teacher1, student1), rel=1e-4)
    assert done[1]["teacher_distance"] == pytest.approx(parameter_distance(teacher2, student1), rel=1e-4)
    assert json.loads(extra["run_config"])["ema_decay"] == 0.2 and (out / "checkpoints" / "best.pt").exists()
    best = max(done, key=lambda r: (r["val_rho5"], r["epoch"]))
    best_model, _ = load_checkpoint(out / "checkpoints" / "best.pt")
    chosen, _ = load_checkpoint(out / "checkpoints" / f"student-e{best['epoch']:03d}.pt")
    assert all(
        torch.equal(a, b) for a, b in zip(best_model.state_dict().values(), chosen.state_dict().values(), strict=True)
    )
    code, output = fit("--store", labeled_store, "--out", out, *TINY)
    assert code == 2 and "--resume" in output
    code, output = fit("--store", labeled_store, "--out", out, *TINY, "--resume")
    assert code == 0 and "resuming" in output and len(records(out)) == 2


def test_bad_input_fails_before_training_naming_store_epoch_or_scan(
    labeled_store: Path, loop_archive: Path, tmp_path: Path
) -> None:
    out = tmp_path / "fit"
    code, output = fit("--store", tmp_path / "no-store", "--out", out)
    assert code == 2 and str(tmp_path / "no-store") in output
    code, output = fit("--store", labeled_store, "--out", out, "--store-epoch", "0-5")
    assert code == 2 and "epoch 2 is not committed" in output and str(labeled_store) in output
    newer = tmp_path / "newer"
    shutil.copytree(labeled_store, newer)
    manifest = newer / "_epochs" / "epoch=1" / "manifest.json"
    manifest.write_text(json.dumps(json.loads(manifest.read_text()) | {"schema_version": 99}))
    code, output = fit("--store", newer, "--out", out, "--store-epoch", "1")
    assert code == 2 and "99" in output and str(newer) in output
    # an archive without one of the labeled scans
    archive = tmp_path / "archive"
    shutil.copytree(loop_archive, archive)
    row = open_store(str(labeled_store)).epoch(0).read(columns=["sequence", "source", "status"]).to_pylist()
    ok = next(r for r in row if r["status"] == "ok")
    scan = next((archive / "sequences" / ok["sequence"] / "velodyne").glob(f"{ok['source']:06d}.*"))
    scan.unlink()
    code, output = fit("--store", labeled_store, "--out", out, "--root", archive)
    assert code == 2 and f"scan {ok['sequence']}/{ok['source']}" in output
    assert not (out / FIT_STATE).exists() and not (out / "student_state.pt").exists()


@pytest.mark.slow
def test_follow_trains_an_epoch_committed_while_it_waits(
    labeled_store: Path, one_torch_thread: None, tmp_path: Path
) -> None:
    store = tmp_path / "store"
    shutil.copytree(labeled_store, store)
    manifest = store / "_epochs" / "epoch=1" / "manifest.json"
    held = tmp_path / "manifest-1.json"
    manifest.rename(held)  # epoch 1 is labeled but not committed yet

    def commit_later() -> None:
        while not (tmp_path / "fit" / FIT_STATE).exists():  # the trainer finished epoch 0 and is waiting
            time.sleep(0.1)
        held.rename(manifest)

    committer = threading.Thread(target=commit_later)
    committer.start()
    code, output = fit("--store", store, "--out", tmp_path / "fit", *TINY, "--follow", "--last-epoch", "1",
                       "--poll-seconds", "0.2", "--follow-timeout", "600")  # fmt: skip
    committer.join()
    assert code == 0, output
    assert "waiting up to 600 s for store epoch 1" in output
    assert [r["store_epoch"] for r in records(tmp_path / "fit")] == [0, 1]


@pytest.mark.slow
def test_fit_reads_a_store_and_archive_in_a_bucket(
    labeled_store: Path, loop_archive: Path, s3_endpoint: str, one_torch_thread: None, tmp_path: Path
) -> None:
    from tests import s3_server

    bucket = s3_server.new_bucket("fit")
    root = s3_server.upload_tree(loop_archive, bucket, "lidar/kitti")
    store = s3_server.upload_tree(labeled_store, bucket, "labels/run")
    out = tmp_path / "fit"
    code, output = fit("--store", store, "--out", out, "--root", root, "--store-epoch", "1", *TINY)
    assert code == 0, output
    assert [r["store_epoch"] for r in records(out)] == [1] and (out / "checkpoints" / "best.pt").exists()


KILLABLE = """
import sys
from pathlib import Path
from pipeline.student.trainer import StudentConfig
from schemas.jobs import JobSpec
from tests.workers.rank_harness import TINY
from workers.ranks import LocalRanks, RankSetup
from workers.store import open_store

spec_json, store, out = sys.argv[1:4]
setup = RankSetup(JobSpec.model_validate_json(spec_json), out, StudentConfig(fcgf=TINY, batch_size=1,
                  checkpoint_every=1))
ranks = LocalRanks(setup, 2)
print("pids", *ranks.pids, flush=True)
ranks.train_epoch(0, store, 1, use_spd=False)
"""


@pytest.mark.slow
def test_a_killed_rank_ends_the_run_and_one_process_resumes_without_repeats_or_gaps(
    labeled_store: Path, loop_archive: Path, tmp_path: Path
) -> None:
    from pipeline.archives import open_archive
    from pipeline.student.dataset import LabelStoreDataset, unit_order
    from pipeline.student.trainer import STATE_FILE, StudentConfig, StudentTrainer
    from tests.workers.conftest import base_spec
    from tests.workers.rank_harness import TINY

    run = tmp_path / "run"
    spec = base_spec(loop_archive, labeled_store)
    driver = subprocess.Popen(
        [sys.executable, "-c", KILLABLE, spec.model_dump_json(), str(labeled_store), str(run)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert driver.stdout is not None
    pids = [int(p) for p in driver.stdout.readline().split()[1:]]
    state = run / STATE_FILE
    deadline = time.monotonic() + 600
    while not (state.exists() and torch.load(state, weights_only=True)["consumed"]):
        assert driver.poll() is None, driver.stderr.read() if driver.stderr else ""
        assert time.monotonic() < deadline
        time.sleep(0.05)
    os.kill(pids[1], signal.SIGKILL)  # rank 1, mid-epoch
    _, err = driver.communicate(timeout=300)
    assert driver.returncode != 0 and "student rank" in err, err
    saved = torch.load(state, weights_only=True)
    consumed = {(f, g): r for f, g, r in saved["consumed"]}
    labels = open_store(str(labeled_store)).epoch(1)
    archive = open_archive("kitti", loop_archive)
    dataset = LabelStoreDataset(labels.units(), labels.read_unit, archive, 0)
    before = [
        row["pair_id"] for unit, n in consumed.items() for row in dataset.rows_of(unit)[:n] if row["status"] == "ok"
    ]
    assert saved["running_epoch"] == 0 and 0 < len(before) < labels.manifest.n_ok
    order = unit_order(labels.units(), 0, 0)
    assert set(consumed) & set(order[0::2]) and set(consumed) & set(order[1::2])  # both ranks' positions kept
    resumed = StudentTrainer(archive, run, StudentConfig(fcgf=TINY, batch_size=1, checkpoint_every=1), None)
    assert resumed.train_epoch(0, labels.units(), labels.read_unit, None, use_spd=False) is not None
    ok_ids = [r["pair_id"] for r in labels.read(columns=["pair_id", "status"]).to_pylist() if r["status"] == "ok"]
    assert not set(before) & set(resumed.trained_pair_ids)
    assert sorted(before + resumed.trained_pair_ids) == sorted(ok_ids)
