"""KITTI odometry / SemanticKITTI archives.

Layout (any subset of frames may be present, as after a partial download)::

    ROOT/sequences/NN/velodyne/XXXXXX.bin   float32 x4 (x, y, z, reflectance), velodyne frame
    ROOT/sequences/NN/labels/XXXXXX.label   optional SemanticKITTI labels
    ROOT/sequences/NN/calib.txt             Tr: T_cam0_velo (needed only when the sequence has poses)
    ROOT/sequences/NN/times.txt             optional, one timestamp per frame
    ROOT/sequences/NN/poses.txt or ROOT/poses/NN.txt   optional camera-0 poses, line i = frame i

Where both pose files exist, ``pose_source`` picks one: "semantickitti" (``sequences/NN/poses.txt``, SemanticKITTI's
SuMa poses, what EYOC reads; the default) or "kitti" (``poses/NN.txt``, KITTI odometry's ground truth); where only
one exists, that one is read. Poses are turned into LiDAR poses ``T_world_sensor = inv(Tr) @ P @ Tr``: the world is
the LiDAR frame of the frame whose camera pose is the identity (frame 0 in KITTI's files).

ROOT may be a bucket URI (``s3://lidar/kitti``): each folder is listed once per archive (one paginated request
per sequence's ``velodyne/`` and ``labels/``, not one per scan) and scans are then read by key.
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath

import numpy as np

from pipeline import objstore
from pipeline.archives.base import ArchiveError, archive_root, register_archive
from pipeline.archives.formats import (
    bin_from_bytes,
    build_scan,
    list_folder,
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
POSE_SOURCES = ("semantickitti", "kitti")  # sequences/NN/poses.txt (EYOC's, the default), poses/NN.txt


@register_archive("kitti")
class KittiArchive:
    """A KITTI odometry or SemanticKITTI tree; sequences are the folder names under ``ROOT/sequences``.

    Options: ``labels`` (default True) reads ``labels/XXXXXX.label`` when present, mapped to training ids;
    ``pose_source`` ("semantickitti" or "kitti") is the pose file read where a sequence has both.
    """

    has_splits = True
    train_start_every = 11
    train_intervals_count_scans = False
    train_max_distance_m: float | None = None

    def __init__(self, root: str | Path, *, labels: bool = True, pose_source: str = "semantickitti") -> None:
        if pose_source not in POSE_SOURCES:
            raise ValueError(f"unknown pose source {pose_source!r}; valid: {', '.join(POSE_SOURCES)}")
        self.root = archive_root(root)
        self.labels = labels
        self.pose_source = pose_source
        self._sequences_dir = objstore.join(self.root, "sequences")
        try:
            _, self._sequence_names = list_folder(self._sequences_dir)
        except ArchiveError as error:
            raise ArchiveError(f"{error}; a KITTI archive holds sequences/NN/velodyne/") from None
        self._listings: dict[str, tuple[list[str], list[str]]] = {}  # folder -> (files, subfolders), listed once
        self._indices: dict[str, SequenceIndex] = {}

    def sequences(self, split: str | None = None) -> list[str]:
        """Sequences with at least one scan on disk, optionally only those of "train", "val" or "test"."""
        present = [s for s in self._sequence_names if any(n.endswith(".bin") for n in self._velodyne_files(s))]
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
        path = objstore.join(self._sequence_dir(sequence), "velodyne", f"{frame:06d}.bin")
        if i >= len(index.frames) or index.frames[i] != frame:
            raise ArchiveError(f"{path}: frame {frame} is not on disk ({len(index.frames)} frames present)")
        data = read_bytes(path)
        cloud = bin_from_bytes(data, BIN_FIELDS, path)  # (N, 4) float32
        labels = self._labels(sequence, frame, len(cloud))
        T_world_sensor = None if index.T_world_sensor is None else index.T_world_sensor[i]
        timestamp_s = None if index.timestamps_s is None else float(index.timestamps_s[i])
        return build_scan(sequence, frame, data, path, cloud[:, :3], cloud[:, 3], T_world_sensor, labels, timestamp_s)

    def _listing(self, folder: str) -> tuple[list[str], list[str]]:
        """(files, subfolders) of a folder, listed once per archive; empty when it does not exist."""
        if folder not in self._listings:
            try:
                self._listings[folder] = list_folder(folder)
            except ArchiveError:
                self._listings[folder] = ([], [])
        return self._listings[folder]

    def _velodyne_files(self, sequence: str) -> list[str]:
        return self._listing(objstore.join(self._sequences_dir, sequence, "velodyne"))[0]

    def _sequence_dir(self, sequence: str) -> str:
        seq_dir = objstore.join(self._sequences_dir, sequence)
        if sequence not in self._sequence_names or "velodyne" not in self._listing(seq_dir)[1]:
            velodyne = objstore.join(seq_dir, "velodyne")
            raise ArchiveError(f"{velodyne}: no such folder; sequences present: {self.sequences()}")
        return seq_dir

    def _build_index(self, sequence: str) -> SequenceIndex:
        seq_dir = self._sequence_dir(sequence)
        frames = _frame_numbers(objstore.join(seq_dir, "velodyne"), self._velodyne_files(sequence))
        T_world_sensor = None
        poses_path = self._poses_path(sequence)
        if poses_path is not None:
            T_cam0_velo = read_kitti_calib(objstore.join(seq_dir, "calib.txt"))
            T_world_cam0 = _rows_of_frames(read_kitti_poses(poses_path), frames, poses_path)
            T_world_sensor = lidar_poses(T_world_cam0, T_cam0_velo)
        if self.labels:
            self._listing(objstore.join(seq_dir, "labels"))  # with the index, so that loads only read by key
        timestamps = None
        if "times.txt" in self._listing(seq_dir)[0]:
            times_path = objstore.join(seq_dir, "times.txt")
            timestamps = _rows_of_frames(read_kitti_times(times_path), frames, times_path)
        return SequenceIndex(sequence, frames, T_world_sensor, timestamps)

    def _poses_path(self, sequence: str) -> str | None:
        """The ``pose_source``'s pose file if present, else the other one, else None."""
        files = {
            "semantickitti": (self._sequence_dir(sequence), "poses.txt"),
            "kitti": (objstore.join(self.root, "poses"), f"{sequence}.txt"),
        }
        for folder, name in sorted(files.values(), key=lambda f: f != files[self.pose_source]):
            if name in self._listing(folder)[0]:
                return objstore.join(folder, name)
        return None

    def _labels(self, sequence: str, frame: int, n_points: int) -> np.ndarray | None:
        labels_dir = objstore.join(self._sequences_dir, sequence, "labels")
        name = f"{frame:06d}.label"
        if not self.labels or name not in self._listing(labels_dir)[0]:
            return None
        return raw_to_train(read_label(objstore.join(labels_dir, name), n_points))


def lidar_poses(T_world_cam0: np.ndarray, T_cam0_velo: np.ndarray) -> np.ndarray:
    """Camera-0 poses (F, 4, 4) and Tr (4, 4) -> LiDAR poses inv(Tr) @ P @ Tr, (F, 4, 4) float64."""
    return invert(T_cam0_velo) @ T_world_cam0 @ T_cam0_velo


def _frame_numbers(velodyne_dir: str, names: list[str]) -> np.ndarray:
    """(F,) int64 ascending frame numbers of the ``XXXXXX.bin`` names; other ``.bin`` names are an error."""
    frames = []
    for name in names:
        stem = PurePosixPath(name).stem
        if not name.endswith(".bin"):
            continue
        if not (stem.isdigit() and stem == f"{int(stem):06d}"):
            path = objstore.join(velodyne_dir, name)
            raise ArchiveError(f"{path}: KITTI scans are named by six-digit frame number, e.g. 000042.bin")
        frames.append(int(stem))
    return np.array(sorted(frames), dtype=np.int64)


def _rows_of_frames(rows: np.ndarray, frames: np.ndarray, path: str | Path) -> np.ndarray:
    """The rows of a per-frame file (line i = frame i) for the frames present; too few lines is an error."""
    if len(frames) and frames[-1] >= len(rows):
        raise ArchiveError(
            f"{path}: {len(rows)} lines, but frame {frames[-1]} is on disk (needs at least {frames[-1] + 1} lines)"
        )
    return rows[frames]
