"""Fixtures of the worker tests: one local Ray per session, small archives, and job specs over them."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from schemas.jobs import JobSpec, PairSelection, TeacherSpec


@pytest.fixture(scope="session")
def small_kitti(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fast KITTI-layout archive (HDL-32E, 40 frames of sequence 08, ~0.3 s per pair with the small teacher)."""
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    out = tmp_path_factory.mktemp("small_kitti")
    config = SynthConfig(
        seed=3, layouts=("kitti",), kitti_lidar="hdl32e", sequences=(SynthSequence(name="08", split="test", frames=40),)
    )
    synthesize(out, config)
    return out / "kitti"


def make_spec(archive_root: Path, store: Path, **overrides: Any) -> JobSpec:
    """An "nn" labeling job with the small random teacher over evaluation pairs of sequence 08."""
    pairs = overrides.pop("pairs", PairSelection(protocol="eval", sampler="dense", split="test", max_pairs=6))
    fields: dict[str, Any] = {
        "dataset": "kitti",
        "archive_root": str(archive_root),
        "pairs": pairs,
        "teacher": TeacherSpec(version="t0", small=True),
        "labeler": "nn",
        "store": str(store),
        "epoch": 0,
        "shard_size": 2,
        "max_retries": 2,
    }
    fields.update(overrides)
    return JobSpec(**fields)


@pytest.fixture(scope="session")
def loop_archive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A KITTI-layout archive with a train (00, 45 frames) and a validation sequence (06, 40 frames)."""
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    out = tmp_path_factory.mktemp("loop")
    sequences = (SynthSequence(name="00", split="train", frames=45), SynthSequence(name="06", split="val", frames=40))
    synthesize(out, SynthConfig(seed=5, layouts=("kitti",), kitti_lidar="hdl32e", sequences=sequences))
    return out / "kitti"


def base_spec(archive: Path, store: Path) -> JobSpec:
    """The loop's "nn" labeling job over the training pairs (the loop sets teacher, interval and epoch)."""
    return JobSpec(
        archive_root=str(archive),
        pairs=PairSelection(protocol="train", split="train"),
        teacher=TeacherSpec(version="placeholder"),
        labeler="nn",
        labeler_options={"max_labels": 800},
        store=str(store),
        shard_size=2,
    )


@pytest.fixture(scope="session")
def labeled_store(ray_local: None, loop_archive: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A store with two committed epochs of the loop archive: epoch 0 at I_max 1, epoch 1 at I_max 2 (one pair
    per shard, so each epoch has several units)."""
    from pipeline.fcgf import save_checkpoint
    from pipeline.labeler.runner import build_teacher
    from pipeline.student.loop import LabelRequest
    from workers.training import in_process_labeling

    folder = tmp_path_factory.mktemp("labeled")
    teacher = folder / "teacher.pt"
    save_checkpoint(teacher, build_teacher(None, small=True))
    spec = base_spec(loop_archive, folder / "store").model_copy(update={"shard_size": 1})
    label = in_process_labeling(spec)
    for epoch in (0, 1):
        label(LabelRequest(epoch=epoch, i_max=epoch + 1, teacher_checkpoint=teacher, teacher_version=f"v{epoch}"))
    return folder / "store"


@pytest.fixture
def spec_factory(small_kitti: Path, tmp_path: Path) -> Callable[..., JobSpec]:
    def build(**overrides: Any) -> JobSpec:
        archive = overrides.pop("archive_root", small_kitti)
        store = overrides.pop("store", tmp_path / "store")
        return make_spec(archive, store, **overrides)

    return build
