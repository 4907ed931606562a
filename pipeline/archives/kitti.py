"""KITTI odometry / SemanticKITTI archives.

Layout (any subset of frames may be present, as after a partial download)::

    ROOT/sequences/NN/velodyne/XXXXXX.bin   float32 x4 (x, y, z, reflectance), velodyne frame
    ROOT/sequences/NN/labels/XXXXXX.label   optional SemanticKITTI labels
    ROOT/sequences/NN/calib.txt             Tr: T_cam0_velo (needed only when the sequence has poses)
    ROOT/sequences/NN/times.txt             optional, one timestamp per frame
    ROOT/poses/NN.txt or ROOT/sequences/NN/poses.txt   optional camera-0 poses, line i = frame i

Poses are turned into LiDAR poses ``T_world_sensor = inv(Tr) @ P @ Tr``: the world is the LiDAR frame of the
frame whose camera pose is the identity (frame 0 in KITTI's files).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.archives.base import ArchiveError, register_archive
from pipeline.archives.formats import (
    bin_from_bytes,
    build_scan,
    read_bytes,
    read_kitti_calib,
    read_kitti_poses,
    read_kitti_times,
    read_label,
)
from pipeline.geometry import invert
from schemas.scan import Scan, SequenceIndex
from schemas.semantics import raw_to_train

SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("00", "01", "02", "03", "04", "05"),
    "val": ("06", "07"),
    "test": ("08", "09", "10"),
}
BIN_FIELDS = 4  # x, y, z, reflectance


@register_archive("kitti")
class KittiArchive:
    """A KITTI odometry or SemanticKITTI tree; sequences are the folder names under ``ROOT/sequences``.

    Options: ``labels`` (default True) reads ``labels/XXXXXX.label`` when present, mapped to training ids.
    """

    has_splits = True
    train_start_every = 11
    train_max_distance_m: float | None = None

    def __init__(self, root: Path, *, labels: bool = True) -> None:
        self.root = Path(root)
        self.labels = labels
        self._sequences_dir = self.root / "sequences"
        if not self._sequences_dir.is_dir():
            raise ArchiveError(f"{self._sequences_dir}: not a folder; a KITTI archive holds sequences/NN/velodyne/")
        self._indices: dict[str, SequenceIndex] = {}

    def sequences(self, split: str | None = None) -> list[str]:
        """Sequences with at least one scan on disk, optionally only those of "train", "val" or "test"."""
        present = sorted(
            d.name for d in self._sequences_dir.iterdir() if d.is_dir() and any((d / "velodyne").glob("*.bin"))
        )
        if split is None:
            return present
        if split not in SPLITS:
            raise ValueError(f"unknown KITTI split {split!r}; valid: {', '.join(SPLITS)}")
        return [s for s in present if s in SPLITS[split]]

    def index(self, sequence: str) -> SequenceIndex:
        """Frames present on disk with their LiDAR poses and timestamps (built once per sequence)."""
        if sequence not in self._indices:
            self._indices[sequence] = self._build_index(sequence)
        return self._indices[sequence]

    def load(self, sequence: str, frame: int) -> Scan:
        """Read one scan with its labels (when present and enabled), pose and timestamp."""
        index = self.index(sequence)
        i = int(np.searchsorted(index.frames, frame))
        path = self._sequence_dir(sequence) / "velodyne" / f"{frame:06d}.bin"
        if i >= len(index.frames) or index.frames[i] != frame:
            raise ArchiveError(f"{path}: frame {frame} is not on disk ({len(index.frames)} frames present)")
        data = read_bytes(path)
        cloud = bin_from_bytes(data, BIN_FIELDS, path)  # (N, 4) float32
        labels = self._labels(sequence, frame, len(cloud))
        T_world_sensor = None if index.T_world_sensor is None else index.T_world_sensor[i]
        timestamp_s = None if index.timestamps_s is None else float(index.timestamps_s[i])
        return build_scan(sequence, frame, data, path, cloud[:, :3], cloud[:, 3], T_world_sensor, labels, timestamp_s)

    def _sequence_dir(self, sequence: str) -> Path:
        seq_dir = self._sequences_dir / sequence
        if not (seq_dir / "velodyne").is_dir():
            raise ArchiveError(f"{seq_dir / 'velodyne'}: no such folder; sequences present: {self.sequences()}")
        return seq_dir

    def _build_index(self, sequence: str) -> SequenceIndex:
        seq_dir = self._sequence_dir(sequence)
        frames = _frames_on_disk(seq_dir / "velodyne")
        T_world_sensor = None
        poses_path = self._poses_path(sequence)
        if poses_path is not None:
            T_cam0_velo = read_kitti_calib(seq_dir / "calib.txt")
            T_world_cam0 = _rows_of_frames(read_kitti_poses(poses_path), frames, poses_path)
            T_world_sensor = lidar_poses(T_world_cam0, T_cam0_velo)
        times_path = seq_dir / "times.txt"
        timestamps = _rows_of_frames(read_kitti_times(times_path), frames, times_path) if times_path.is_file() else None
        return SequenceIndex(sequence, frames, T_world_sensor, timestamps)

    def _poses_path(self, sequence: str) -> Path | None:
        """KITTI's ``poses/NN.txt`` if present, else SemanticKITTI's ``sequences/NN/poses.txt``, else None."""
        for path in (self.root / "poses" / f"{sequence}.txt", self._sequences_dir / sequence / "poses.txt"):
            if path.is_file():
                return path
        return None

    def _labels(self, sequence: str, frame: int, n_points: int) -> np.ndarray | None:
        path = self._sequences_dir / sequence / "labels" / f"{frame:06d}.label"
        if not self.labels or not path.is_file():
            return None
        return raw_to_train(read_label(path, n_points))


def lidar_poses(T_world_cam0: np.ndarray, T_cam0_velo: np.ndarray) -> np.ndarray:
    """Camera-0 poses (F, 4, 4) and Tr (4, 4) -> LiDAR poses inv(Tr) @ P @ Tr, (F, 4, 4) float64."""
    return invert(T_cam0_velo) @ T_world_cam0 @ T_cam0_velo


def _frames_on_disk(velodyne_dir: Path) -> np.ndarray:
    """(F,) int64 ascending frame numbers of ``XXXXXX.bin`` files; other ``.bin`` names are an error."""
    frames = []
    for path in velodyne_dir.glob("*.bin"):
        if not (path.stem.isdigit() and path.stem == f"{int(path.stem):06d}"):
            raise ArchiveError(f"{path}: KITTI scans are named by six-digit frame number, e.g. 000042.bin")
        frames.append(int(path.stem))
    return np.array(sorted(frames), dtype=np.int64)


def _rows_of_frames(rows: np.ndarray, frames: np.ndarray, path: Path) -> np.ndarray:
    """The rows of a per-frame file (line i = frame i) for the frames present; too few lines is an error."""
    if len(frames) and frames[-1] >= len(rows):
        raise ArchiveError(
            f"{path}: {len(rows)} lines, but frame {frames[-1]} is on disk (needs at least {frames[-1] + 1} lines)"
        )
    return rows[frames]
