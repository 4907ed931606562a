"""Shared fixtures: where the real LiDAR samples are, and small helpers every test module uses."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

# ../shared/data beside the project root (CI lays a copy there too); CAESAR_SHARED_DATA overrides it.
SHARED_DATA = Path(os.environ.get("CAESAR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.fail(f"real LiDAR samples not found at {SHARED_DATA} (set CAESAR_SHARED_DATA)")
    return SHARED_DATA


def random_rigid(rng: np.random.Generator, max_angle_deg: float = 180.0, max_translation: float = 10.0) -> np.ndarray:
    """A random 4x4 rigid transform: rotation about a random axis, uniform translation."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.uniform(-max_angle_deg, max_angle_deg))
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
    T[:3, 3] = rng.uniform(-max_translation, max_translation, size=3)
    return T
