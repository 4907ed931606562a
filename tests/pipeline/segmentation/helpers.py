"""Scans built in memory for the segmentation tests."""

from __future__ import annotations

import numpy as np

from schemas.scan import Scan


def make_scan(labels: np.ndarray | None, sequence: str = "08", frame: int = 3, seed: int = 0) -> Scan:
    """A random scan of len(labels) points (or 50 without labels)."""
    n = 50 if labels is None else len(labels)
    rng = np.random.default_rng(seed)
    return Scan(
        scan_id=f"{sequence}/{frame:06d}",
        sequence=sequence,
        frame=frame,
        points=rng.uniform(-20, 20, (n, 3)).astype(np.float32),
        intensity=rng.uniform(0, 1, n).astype(np.float32),
        T_world_sensor=None,
        content_hash="0" * 32,
        labels=None if labels is None else np.asarray(labels, dtype=np.uint8),
        path=f"/data/sequences/{sequence}/velodyne/{frame:06d}.bin",
    )
