"""Shared fixtures: where the real LiDAR samples are, and small helpers every test module uses."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# ../shared/data beside the project root (CI lays a copy there too); CAESAR_SHARED_DATA overrides it.
SHARED_DATA = Path(os.environ.get("CAESAR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.fail(f"real LiDAR samples not found at {SHARED_DATA} (set CAESAR_SHARED_DATA)")
    return SHARED_DATA
