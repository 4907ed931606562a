"""Fixtures of the labeler tests."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def small_archive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4-frame synthetic KITTI-like sequence (HDL-64E in a street with labels), written once per run."""
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    out = tmp_path_factory.mktemp("dcrm_synth")
    synthesize(
        out, SynthConfig(seed=7, layouts=("kitti",), sequences=(SynthSequence(name="08", split="test", frames=4),))
    )
    return out / "kitti"
