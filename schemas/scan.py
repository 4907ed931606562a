"""Scans, sequences and scan pairs as typed values.

Frames: ``T_a_b`` maps points of frame b into frame a (p_a = R p_b + t), as 4x4 float64 matrices.
A scan's points are in its sensor (LiDAR) frame; ``T_world_sensor`` places the sensor in the archive's world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Scan:
    """One LiDAR sweep as read from an archive."""

    scan_id: str  # "<sequence>/<frame:06d>", unique within an archive
    sequence: str
    frame: int
    points: np.ndarray  # (N, 3) float32, sensor frame, finite
    intensity: np.ndarray  # (N,) float32
    T_world_sensor: np.ndarray | None  # (4, 4) float64; None when the archive has no poses
    content_hash: str  # blake2b-128 hex of the raw point file's bytes
    labels: np.ndarray | None = None  # (N,) uint8 SemanticKITTI training ids (0 = unlabeled)
    timestamp_s: float | None = None
    n_nonfinite_dropped: int = 0  # points removed because a coordinate was NaN or Inf
    path: str = ""  # the point file it came from

    def __post_init__(self) -> None:
        n = len(self.points)
        if self.points.shape != (n, 3) or self.points.dtype != np.float32:
            raise ValueError(
                f"{self.scan_id}: points must be (N, 3) float32, got {self.points.shape} {self.points.dtype}"
            )
        if self.intensity.shape != (n,):
            raise ValueError(f"{self.scan_id}: intensity must be ({n},), got {self.intensity.shape}")
        if self.labels is not None and self.labels.shape != (n,):
            raise ValueError(f"{self.scan_id}: labels must be ({n},), got {self.labels.shape}")
        if self.T_world_sensor is not None and self.T_world_sensor.shape != (4, 4):
            raise ValueError(f"{self.scan_id}: T_world_sensor must be 4x4, got {self.T_world_sensor.shape}")

    @property
    def num_points(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class SequenceIndex:
    """The frames of one sequence that are present on disk, with their poses."""

    sequence: str
    frames: np.ndarray  # (F,) int64 frame numbers, ascending
    T_world_sensor: np.ndarray | None  # (F, 4, 4) float64 aligned with ``frames``; None without poses
    timestamps_s: np.ndarray | None = None  # (F,) float64

    @property
    def positions(self) -> np.ndarray:
        """(F, 3) sensor positions in the world frame."""
        if self.T_world_sensor is None:
            raise ValueError(f"sequence {self.sequence} has no poses")
        return self.T_world_sensor[:, :3, 3]

    def pose_of(self, frame: int) -> np.ndarray:
        """T_world_sensor of one frame number."""
        if self.T_world_sensor is None:
            raise ValueError(f"sequence {self.sequence} has no poses")
        i = int(np.searchsorted(self.frames, frame))
        if i >= len(self.frames) or self.frames[i] != frame:
            raise KeyError(f"sequence {self.sequence} has no frame {frame}")
        return self.T_world_sensor[i]


@dataclass(frozen=True)
class ScanPair:
    """A source -> target pair of frames of one sequence."""

    sequence: str
    source: int  # frame number of the source scan
    target: int  # frame number of the target scan
    T_target_source: np.ndarray | None = None  # (4, 4) float64 ground truth when poses exist
    distance_m: float | None = None  # distance between the two sensor positions
    overlap: float | None = None  # estimated fraction of source points seen by the target, in [0, 1]
    sampled_bin: tuple[float, float] | None = None  # the distance bin [low, high) EYOC's sampler drew it for

    @property
    def pair_id(self) -> str:
        return f"{self.sequence}/{self.source:06d}-{self.target:06d}"
