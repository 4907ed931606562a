"""One simulated LiDAR sweep, as the synthetic world hands it to the archive writers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SynthFrame:
    """A simulated sweep in the sensor frame (x forward, y left, z up; KITTI's velodyne convention)."""

    points: np.ndarray  # (N, 3) float32, sensor frame
    intensity: np.ndarray  # (N,) float32 in [0, 1]
    ring: np.ndarray  # (N,) uint8 beam index, 0 = lowest beam
    raw_label: np.ndarray  # (N,) uint32 SemanticKITTI raw id (schemas.semantics.RAW_ID), no instance bits
    instance: np.ndarray  # (N,) uint16 instance id (0 = stuff; cars and poles get their own)
    T_world_sensor: np.ndarray  # (4, 4) float64 sensor pose at the sweep's timestamp
    timestamp_s: float
