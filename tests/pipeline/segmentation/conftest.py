"""Scans for the segmentation tests: a small in-memory labelled scan and the real SemanticKITTI scan."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.archives.formats import build_scan, read_bin, read_bytes, read_label
from schemas.scan import Scan
from schemas.semantics import raw_to_train
from tests.pipeline.segmentation.helpers import make_scan


@pytest.fixture(autouse=True)
def _one_torch_thread(one_torch_thread: None) -> None:
    """Every segmentation test runs torch on one thread (tests/conftest.py)."""


@pytest.fixture
def labelled_scan() -> Scan:
    """40 points of a few classes, unlabeled (0) included."""
    return make_scan(np.array([0, 1, 9, 9, 11, 13, 15, 17, 18, 19] * 4))


@pytest.fixture(scope="session")
def real_scan(shared_data: Path) -> Scan:
    """The real HDL-64E scan (123,389 points) with its SemanticKITTI labels as training ids."""
    folder = shared_data / "semantickitti_scan"
    cloud = read_bin(folder / "000000.bin", 4)
    labels = raw_to_train(read_label(folder / "000000.label", len(cloud)))
    data = read_bytes(folder / "000000.bin")
    return build_scan("real", 0, data, folder / "000000.bin", cloud[:, :3], cloud[:, 3], None, labels)
