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


@pytest.fixture
def spec_factory(small_kitti: Path, tmp_path: Path) -> Callable[..., JobSpec]:
    def build(**overrides: Any) -> JobSpec:
        archive = overrides.pop("archive_root", small_kitti)
        store = overrides.pop("store", tmp_path / "store")
        return make_spec(archive, store, **overrides)

    return build
