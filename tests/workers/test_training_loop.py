"""The unsupervised loop end to end on a local Ray: labeling jobs into a store, the student trained on it, the
teacher updated, resume after an interrupted epoch."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from pipeline.archives import open_archive
from pipeline.fcgf import FCGFConfig, load_checkpoint
from pipeline.student.loop import LoopConfig, UnsupervisedLoop
from pipeline.student.trainer import StudentConfig, StudentTrainer
from tests.workers.conftest import base_spec
from workers.store import open_store
from workers.training import epoch_labels, in_process_labeling

TINY = FCGFConfig(encoder_channels=(8, 16, 16, 16), decoder_channels=(16, 16, 16, 16), conv1_kernel_size=3)


def test_two_epochs_label_train_and_update_the_teacher(ray_local: None, loop_archive: Path, tmp_path: Path) -> None:
    store = tmp_path / "store"
    config = LoopConfig(epochs=2, i_end=2, student=StudentConfig(fcgf=TINY), val_pairs_per_bin=1, run_name="t")
    archive = open_archive("kitti", loop_archive)
    loop = UnsupervisedLoop(
        archive, tmp_path / "run", config, in_process_labeling(base_spec(loop_archive, store)), None
    )
    records = loop.run()
    assert [r.epoch for r in records] == [0, 1]
    assert [r.i_max for r in records] == [1, 2]
    assert [r.teacher_update for r in records] == ["copy", "ema"]
    assert all(r.pairs_ok > 0 and 0 <= r.tir <= 1 for r in records)
    labels = open_store(str(store))
    assert labels.epochs() == [0, 1]
    assert [labels.epoch(e).manifest.teacher_version for e in (0, 1)] == ["t-e000", "t-e001"]
    for epoch in (0, 1, 2):
        load_checkpoint(tmp_path / "run" / "teachers" / f"teacher-e{epoch:03d}.pt")
    assert (tmp_path / "run" / "checkpoints" / "best.pt").is_file()
    rows = list(csv.DictReader((tmp_path / "run" / "epochs.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [0, 1]
    # a new loop over the same folder has nothing left to do
    again = UnsupervisedLoop(
        archive, tmp_path / "run", config, in_process_labeling(base_spec(loop_archive, store)), None
    )
    assert again.next_epoch == 2 and len(again.run()) == 2


def test_without_validation_pairs_the_last_epoch_is_the_best_checkpoint(
    ray_local: None, loop_archive: Path, tmp_path: Path
) -> None:
    config = LoopConfig(epochs=1, i_end=1, student=StudentConfig(fcgf=TINY), val_pairs_per_bin=1, run_name="n")
    archive = open_archive("kitti", loop_archive)
    store = tmp_path / "store"
    loop = UnsupervisedLoop(
        archive, tmp_path / "run", config, in_process_labeling(base_spec(loop_archive, store)), None
    )
    loop.side.val_pairs = []  # as for an archive without a validation split
    [record] = loop.run()
    assert record.val_rho5 != record.val_rho5  # NaN: nothing to validate on
    best = tmp_path / "run" / "checkpoints" / "best.pt"
    assert best.read_bytes() == (tmp_path / "run" / "checkpoints" / "student-e000.pt").read_bytes()


def test_the_overlapped_loop_labels_each_epoch_with_the_previous_teacher(
    ray_local: None, loop_archive: Path, tmp_path: Path
) -> None:
    """With overlap, epoch e + 1 is labeled (while epoch e trains) by epoch e's teacher; the EMA chain is unchanged.
    With two passes the student trains each store epoch twice (student epochs 0..5)."""
    store = tmp_path / "store"
    config = LoopConfig(
        epochs=3, i_end=2, student=StudentConfig(fcgf=TINY), val_pairs_per_bin=1, run_name="o", overlap=True, passes=2
    )
    archive = open_archive("kitti", loop_archive)
    loop = UnsupervisedLoop(
        archive, tmp_path / "run", config, in_process_labeling(base_spec(loop_archive, store)), None
    )
    records = loop.run()
    assert [r.teacher_version for r in records] == ["o-e000", "o-e000", "o-e001"]
    labels = open_store(str(store))
    assert [labels.epoch(e).manifest.teacher_version for e in (0, 1, 2)] == ["o-e000", "o-e000", "o-e001"]
    assert [(r.i_max, r.teacher_update) for r in records] == [(1, "copy"), (1, "copy"), (2, "ema")]
    assert all(r.pairs_ok > 0 and r.wall_seconds > 0 for r in records)
    for epoch in range(4):
        load_checkpoint(tmp_path / "run" / "teachers" / f"teacher-e{epoch:03d}.pt")
    assert loop.epoch_done == 5


def test_an_interrupted_epoch_resumes_without_repeating_or_skipping(
    ray_local: None, loop_archive: Path, tmp_path: Path
) -> None:
    from pipeline.fcgf import save_checkpoint
    from pipeline.labeler.runner import build_teacher
    from pipeline.student.loop import LabelRequest

    store = tmp_path / "store"
    teacher = tmp_path / "teacher.pt"
    save_checkpoint(teacher, build_teacher(None, small=True))
    label = in_process_labeling(base_spec(loop_archive, store).model_copy(update={"shard_size": 1}))
    labels = label(LabelRequest(epoch=0, i_max=2, teacher_checkpoint=teacher, teacher_version="v0"))
    archive = open_archive("kitti", loop_archive)
    config = StudentConfig(fcgf=TINY, batch_size=1, checkpoint_every=1)
    first = StudentTrainer(archive, tmp_path / "run", config, None)
    assert first.train_epoch(0, labels.units, labels.read_unit, None, use_spd=False, stop_after_steps=1) is None
    seen_before = list(first.trained_pair_ids)
    resumed = StudentTrainer(archive, tmp_path / "run", config, None)  # a new process would load the same state
    log = resumed.train_epoch(0, labels.units, labels.read_unit, None, use_spd=False)
    assert log is not None
    ok_ids = [r["pair_id"] for r in open_store(str(store)).epoch(0).read().to_pylist() if r["status"] == "ok"]
    assert len(seen_before) == 1 and len(resumed.trained_pair_ids) >= 2
    assert sorted(seen_before + resumed.trained_pair_ids) == sorted(ok_ids)
    with pytest.raises(ValueError, match="already trained"):
        resumed.train_epoch(0, labels.units, labels.read_unit, None, use_spd=False)
    assert epoch_labels(str(store), 0, 0.0).pairs == len(ok_ids) + labels.pairs - labels.pairs_ok


TRAIN_IN_SUBPROCESS = """
import sys
from pipeline.archives import open_archive
from pipeline.fcgf import FCGFConfig
from pipeline.student.trainer import StudentConfig, StudentTrainer
from workers.store import open_store

archive_root, store_uri, out = sys.argv[1:4]
tiny = FCGFConfig(encoder_channels=(8, 16, 16, 16), decoder_channels=(16, 16, 16, 16), conv1_kernel_size=3)
labels = open_store(store_uri).epoch(0)
trainer = StudentTrainer(open_archive("kitti", archive_root), out, StudentConfig(fcgf=tiny, batch_size=1,
                         checkpoint_every=1), None)
trainer.train_epoch(0, labels.units(), labels.read_unit, None, use_spd=False)
"""


def test_a_killed_trainer_resumes_its_epoch_without_repeating_or_skipping(
    ray_local: None, loop_archive: Path, tmp_path: Path
) -> None:
    """SIGKILL a trainer process after its first mid-epoch checkpoint; a new trainer finishes the epoch."""
    import signal
    import subprocess
    import sys
    import time

    import torch

    from pipeline.fcgf import save_checkpoint
    from pipeline.labeler.runner import build_teacher
    from pipeline.student.dataset import LabelStoreDataset
    from pipeline.student.loop import LabelRequest
    from pipeline.student.trainer import STATE_FILE

    store, teacher, run = tmp_path / "store", tmp_path / "teacher.pt", tmp_path / "run"
    save_checkpoint(teacher, build_teacher(None, small=True))
    label = in_process_labeling(base_spec(loop_archive, store).model_copy(update={"shard_size": 1}))
    labels = label(LabelRequest(epoch=0, i_max=2, teacher_checkpoint=teacher, teacher_version="v0"))
    process = subprocess.Popen([sys.executable, "-c", TRAIN_IN_SUBPROCESS, str(loop_archive), str(store), str(run)])
    state = run / STATE_FILE
    deadline = time.monotonic() + 300
    while not state.exists():
        assert process.poll() is None, "the trainer ended before its first checkpoint"
        assert time.monotonic() < deadline
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    saved = torch.load(state, weights_only=True)
    consumed = {(f, g): r for f, g, r in saved["consumed"]}
    assert saved["running_epoch"] == 0 and 0 < sum(consumed.values()) < labels.pairs
    archive = open_archive("kitti", loop_archive)
    dataset = LabelStoreDataset(labels.units, labels.read_unit, archive, 0)
    before = [row["pair_id"] for unit, rows in consumed.items() for row in dataset.rows_of(unit)[:rows]]
    resumed = StudentTrainer(archive, run, StudentConfig(fcgf=TINY, batch_size=1, checkpoint_every=1), None)
    assert resumed.train_epoch(0, labels.units, labels.read_unit, None, use_spd=False) is not None
    ok_ids = [r["pair_id"] for r in open_store(str(store)).epoch(0).read().to_pylist() if r["status"] == "ok"]
    assert not set(before) & set(resumed.trained_pair_ids)
    assert sorted(before + resumed.trained_pair_ids) == sorted(ok_ids)


@pytest.mark.slow
def test_the_loop_trains_its_student_on_two_rank_processes(ray_local: None, loop_archive: Path, tmp_path: Path) -> None:
    """The loop with data-parallel ranks: each epoch labeled on Ray, trained on 2 spawned ranks, then validated."""
    import torch

    from workers.ranks import LocalRanks, RankSetup

    spec = base_spec(loop_archive, tmp_path / "store")
    config = LoopConfig(epochs=2, i_end=2, student=StudentConfig(fcgf=TINY), val_pairs_per_bin=1, run_name="r")
    ranks = LocalRanks(RankSetup(spec, str(tmp_path / "run"), config.student), 2)
    try:
        loop = UnsupervisedLoop(
            open_archive("kitti", loop_archive), tmp_path / "run", config, in_process_labeling(spec), None,
            ranks=ranks,
        )  # fmt: skip
        records = loop.run()
    finally:
        ranks.close()
    assert [r.teacher_update for r in records] == ["copy", "ema"] and loop.trainer is None
    assert all(0 < r.trained <= r.pairs_ok for r in records) and loop.epoch_done == 1
    last, _ = load_checkpoint(tmp_path / "run" / "checkpoints" / "student-e001.pt")
    for name, value in last.state_dict().items():
        assert torch.equal(value, ranks.student.state_dict()[name]), name
