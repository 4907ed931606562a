"""Folder archives: a fleet's own scans as ``.bin``, ``.ply`` or ``.pcd`` files plus a poses file.

Layout: either ROOT holds the scans itself (one sequence, named after ROOT) or ROOT holds subfolders of scans
(one sequence per subfolder). Within a sequence, frame k is the k-th scan file in natural name order, and line k of
the poses file is its LiDAR pose T_world_sensor: KITTI style (12 numbers, row-major 3x4) or TUM
(``timestamp tx ty tz qx qy qz qw``). ROOT may be a bucket URI: its folders are listed once, scans read by key.
"""

from __future__ import annotations

import re
from pathlib import Path, PurePosixPath

import numpy as np

from pipeline import objstore
from pipeline.archives.base import ArchiveError, archive_root, register_archive
from pipeline.archives.formats import (
    Cloud,
    bin_from_bytes,
    build_scan,
    list_folder,
    pcd_from_bytes,
    ply_from_bytes,
    read_bytes,
    read_kitti_poses,
    read_tum_poses,
)
from schemas.scan import Scan, SequenceIndex

SCAN_SUFFIXES = (".bin", ".ply", ".pcd")
POSE_FORMATS = ("kitti", "tum")
DEFAULT_POSES = "poses.txt"


@register_archive("folder")
class FolderArchive:
    """Scans in a folder (or in subfolders, one sequence each) with optional poses.

    Options: ``bin_fields`` floats per point in ``.bin`` files (default 4: x, y, z, intensity; 3: no intensity);
    ``poses`` the poses file, relative to each sequence folder or absolute (default ``poses.txt`` when present;
    a named file must exist); ``poses_format`` "kitti" or "tum" (default: "tum" for a ``.tum`` file, else
    "kitti"); ``sequence`` the name of a flat folder's single sequence (default: the folder's name).
    """

    has_splits = False
    train_start_every = 11
    train_max_distance_m: float | None = None

    def __init__(
        self,
        root: str | Path,
        *,
        bin_fields: int = 4,
        poses: str | Path | None = None,
        poses_format: str | None = None,
        sequence: str | None = None,
    ) -> None:
        self.root = archive_root(root)
        if bin_fields < 3:
            raise ValueError(f"bin_fields must be >= 3 (x, y, z first), got {bin_fields}")
        if poses_format is not None and poses_format not in POSE_FORMATS:
            raise ValueError(f"unknown poses_format {poses_format!r}; valid: {', '.join(POSE_FORMATS)}")
        self.bin_fields = bin_fields
        self.poses = poses
        self.poses_format = poses_format
        self._scans = _discover(self.root, sequence)
        self._indices: dict[str, SequenceIndex] = {}

    def sequences(self, split: str | None = None) -> list[str]:
        """The sequence names; a folder archive has no splits, so ``split`` must be None."""
        if split is not None:
            raise ValueError(f"folder archive {self.root} has no splits; got split={split!r}, valid: None")
        return sorted(self._scans)

    def index(self, sequence: str) -> SequenceIndex:
        """Frames 0..F-1 with poses (and TUM timestamps) when the sequence has a poses file."""
        if sequence not in self._indices:
            self._indices[sequence] = self._build_index(sequence)
        return self._indices[sequence]

    def load(self, sequence: str, frame: int) -> Scan:
        """Read the ``frame``-th scan file of a sequence."""
        paths, index = self._scan_paths(sequence), self.index(sequence)
        if not 0 <= frame < len(paths):
            raise ArchiveError(f"{objstore.parent(paths[0])}: no frame {frame}; valid: 0..{len(paths) - 1}")
        path = paths[frame]
        data = read_bytes(path)
        points, intensity = self._parse(data, path)
        T_world_sensor = None if index.T_world_sensor is None else index.T_world_sensor[frame]
        timestamp_s = None if index.timestamps_s is None else float(index.timestamps_s[frame])
        return build_scan(sequence, frame, data, path, points, intensity, T_world_sensor, None, timestamp_s)

    def _scan_paths(self, sequence: str) -> list[str]:
        if sequence not in self._scans:
            raise ArchiveError(f"{self.root}: no sequence {sequence!r}; valid: {', '.join(sorted(self._scans))}")
        return self._scans[sequence]

    def _parse(self, data: bytes, path: str) -> Cloud:
        suffix = PurePosixPath(path).suffix.lower()
        if suffix == ".ply":
            return ply_from_bytes(data, path)
        if suffix == ".pcd":
            return pcd_from_bytes(data, path)
        cloud = bin_from_bytes(data, self.bin_fields, path)  # (N, bin_fields) float32
        return cloud[:, :3], cloud[:, 3] if self.bin_fields > 3 else None

    def _build_index(self, sequence: str) -> SequenceIndex:
        paths = self._scan_paths(sequence)
        frames = np.arange(len(paths), dtype=np.int64)
        sequence_dir = objstore.parent(paths[0])
        poses_path = self._poses_path(sequence_dir)
        if poses_path is None:
            return SequenceIndex(sequence, frames, None)
        timestamps, T_world_sensor = self._read_poses(poses_path)
        if len(T_world_sensor) != len(paths):
            raise ArchiveError(
                f"{poses_path}: {len(T_world_sensor)} poses for {len(paths)} scans in {sequence_dir}; "
                "line k must be the pose of the k-th scan in natural name order"
            )
        return SequenceIndex(sequence, frames, T_world_sensor, timestamps)

    def _poses_path(self, sequence_dir: str) -> str | None:
        poses = str(self.poses or DEFAULT_POSES)
        path = poses if objstore.is_remote(poses) or Path(poses).is_absolute() else objstore.join(sequence_dir, poses)
        if objstore.exists(path):
            return path
        if self.poses is not None:
            raise ArchiveError(f"{path}: poses file not found (poses={str(self.poses)!r})")
        return None

    def _read_poses(self, path: str) -> tuple[np.ndarray | None, np.ndarray]:
        """(timestamps (F,) or None, T_world_sensor (F, 4, 4)) in the configured or inferred format."""
        fmt = self.poses_format or ("tum" if path.lower().endswith(".tum") else "kitti")
        if fmt == "tum":
            return read_tum_poses(path)
        return None, read_kitti_poses(path)


def _scan_files(folder: str, names: list[str]) -> list[str]:
    """The scan files among a folder's file names, in natural name order (``9.bin`` before ``10.bin``)."""
    scans = [n for n in names if PurePosixPath(n).suffix.lower() in SCAN_SUFFIXES]
    scans.sort(key=lambda n: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", n)])
    return [objstore.join(folder, n) for n in scans]


def _discover(root: str, sequence: str | None) -> dict[str, list[str]]:
    """Sequence name -> its scan files: ROOT itself if it holds scans, else each subfolder holding scans."""
    files, folders = list_folder(root)
    flat = _scan_files(root, files)
    if flat:
        return {sequence or objstore.name(root): flat}
    nested = {d: _scan_files(objstore.join(root, d), list_folder(objstore.join(root, d))[0]) for d in folders}
    nested = {name: paths for name, paths in nested.items() if paths}
    if not nested:
        raise ArchiveError(f"{root}: no scans ({', '.join(SCAN_SUFFIXES)}) in the folder or its subfolders")
    if sequence is not None:
        raise ValueError(f"sequence={sequence!r} names a flat folder's sequence, but {root} holds subfolders")
    return nested
