"""Folder archives: a fleet's own scans as ``.bin``, ``.ply`` or ``.pcd`` files plus a poses file.

Layout: either ROOT holds the scans itself (one sequence, named after ROOT) or ROOT holds subfolders of scans
(one sequence per subfolder). A frame's id is its file stem's number where every stem of the sequence is a
number (``000012.pcd`` is frame 12, as in KITTI), else its index in natural name order. Line k of the poses
file is the LiDAR pose T_world_lidar of the k-th scan in natural name order: KITTI style (12 numbers, row-major
3x4) or TUM (``timestamp tx ty tz qx qy qz qw``). Intensity is brought to [0, 1] (the segmenter's range).
ROOT may be a bucket URI: its folders are listed once, scans read by key.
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
DEFAULT_POSES = ("poses.txt", "poses.tum")  # looked for in this order when no pose file is named
FRAME_IDS = ("stem", "index")
INTENSITY_RANGES = (1.0, 255.0, 65535.0)  # the automatic rule: the first range holding a scan's largest intensity


@register_archive("folder")
class FolderArchive:
    """Scans in a folder (or in subfolders, one sequence each) with optional poses.

    Options: ``bin_fields`` floats per point in ``.bin`` files (default 4: x, y, z, intensity; 3: no intensity);
    ``poses`` the poses file, relative to each sequence folder or absolute (default ``poses.txt``, else
    ``poses.tum``, when present; a named file must exist); ``poses_format`` "kitti" or "tum" (default: "tum" for a
    ``.tum`` file, else "kitti"); ``intensity_scale`` the divisor that brings intensity to [0, 1] (default: per
    scan, the first of 1, 255 and 65535 that its largest intensity does not exceed); ``frame_ids`` "stem" (file
    stem numbers where every stem is a number) or "index" (natural-order indices, how archives were numbered
    before stems counted); ``sequence`` the name of a flat folder's single sequence (default: the folder's name).
    """

    has_splits = False
    train_start_every = 11
    train_intervals_count_scans = True  # I counts scans on disk: a folder's frame ids may be any numbers
    train_max_distance_m: float | None = None

    def __init__(
        self,
        root: str | Path,
        *,
        bin_fields: int = 4,
        poses: str | Path | None = None,
        poses_format: str | None = None,
        intensity_scale: float | None = None,
        frame_ids: str = "stem",
        sequence: str | None = None,
    ) -> None:
        self.root = archive_root(root)
        if bin_fields < 3:
            raise ValueError(f"bin_fields must be >= 3 (x, y, z first), got {bin_fields}")
        if poses_format is not None and poses_format not in POSE_FORMATS:
            raise ValueError(f"unknown poses_format {poses_format!r}; valid: {', '.join(POSE_FORMATS)}")
        if frame_ids not in FRAME_IDS:
            raise ValueError(f"unknown frame_ids {frame_ids!r}; valid: {', '.join(FRAME_IDS)}")
        if intensity_scale is not None and not intensity_scale > 0:
            raise ValueError(f"intensity_scale must be > 0, got {intensity_scale}")
        self.bin_fields = bin_fields
        self.intensity_scale = intensity_scale
        self.frame_ids = frame_ids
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
        """Frame ids (stem numbers or indices) with poses (and TUM timestamps) when the sequence has a poses file."""
        if sequence not in self._indices:
            self._indices[sequence] = self._build_index(sequence)
        return self._indices[sequence]

    def load(self, sequence: str, frame: int) -> Scan:
        """Read the scan file of frame id ``frame`` of a sequence."""
        paths, index = self._scan_paths(sequence), self.index(sequence)
        k = int(np.searchsorted(index.frames, frame))
        if k >= len(index.frames) or index.frames[k] != frame:
            raise ArchiveError(
                f"{objstore.parent(paths[0])}: no frame {frame}; frame ids run {index.frames[0]}..{index.frames[-1]}"
                f" ({len(paths)} scans, ids by {self._id_rule(paths)})"
            )
        path = paths[k]
        data = read_bytes(path)
        points, intensity = self._parse(data, path)
        if intensity is not None:
            intensity = _unit_intensity(intensity, self.intensity_scale, path)
        T_world_sensor = None if index.T_world_sensor is None else index.T_world_sensor[k]
        timestamp_s = None if index.timestamps_s is None else float(index.timestamps_s[k])
        return build_scan(sequence, frame, data, path, points, intensity, T_world_sensor, None, timestamp_s)

    def _id_rule(self, paths: list[str]) -> str:
        return "file stem" if self.frame_ids == "stem" and _stem_numbers(paths) is not None else "name order"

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
        stems = _stem_numbers(paths) if self.frame_ids == "stem" else None
        frames = np.arange(len(paths), dtype=np.int64) if stems is None else stems
        sequence_dir = objstore.parent(paths[0])
        poses_path = self._poses_path(sequence_dir)
        if poses_path is None:
            return SequenceIndex(sequence, frames, None)
        timestamps, T_world_sensor = self._read_poses(poses_path)
        if len(T_world_sensor) != len(paths):
            where = (
                f"line {len(paths) + 1} onwards have no scan"
                if len(T_world_sensor) > len(paths)
                else f"the scans from {PurePosixPath(paths[len(T_world_sensor)]).name} on have no pose line"
            )
            raise ArchiveError(
                f"{poses_path}: {len(T_world_sensor)} poses for {len(paths)} scans in {sequence_dir} ({where}); "
                "pose line k is the pose of the k-th scan in natural name order"
            )
        return SequenceIndex(sequence, frames, T_world_sensor, timestamps)

    def _poses_path(self, sequence_dir: str) -> str | None:
        if self.poses is None:
            defaults = (objstore.join(sequence_dir, name) for name in DEFAULT_POSES)
            return next((path for path in defaults if objstore.exists(path)), None)
        poses = str(self.poses)
        path = poses if objstore.is_remote(poses) or Path(poses).is_absolute() else objstore.join(sequence_dir, poses)
        if not objstore.exists(path):
            raise ArchiveError(f"{path}: poses file not found (poses={poses!r})")
        return path

    def _read_poses(self, path: str) -> tuple[np.ndarray | None, np.ndarray]:
        """(timestamps (F,) or None, T_world_sensor (F, 4, 4)) in the configured or inferred format."""
        fmt = self.poses_format or ("tum" if path.lower().endswith(".tum") else "kitti")
        if fmt == "tum":
            return read_tum_poses(path)
        return None, read_kitti_poses(path)


def _stem_numbers(paths: list[str]) -> np.ndarray | None:
    """(F,) int64 file stem numbers when every stem is a number and no two are equal, else None."""
    stems = [PurePosixPath(p).stem for p in paths]
    if not all(stem.isdigit() for stem in stems):
        return None
    numbers = np.array([int(stem) for stem in stems], dtype=np.int64)
    # natural name order of digit stems is numeric order, unless two stems name one number (7.bin, 007.pcd)
    return numbers if bool(np.all(np.diff(numbers) > 0)) else None


def _unit_intensity(intensity: np.ndarray, scale: float | None, path: str) -> np.ndarray:
    """(N,) intensity divided by ``scale``, or by the automatic rule's range when ``scale`` is None."""
    if scale is None:
        finite = intensity[np.isfinite(intensity)]
        largest = float(finite.max()) if len(finite) else 0.0
        scale = next((r for r in INTENSITY_RANGES if largest <= r), None)
        if scale is None:
            raise ArchiveError(
                f"{path}: intensity up to {largest:g} is beyond the automatic rule's ranges "
                f"({', '.join(f'0-{r:g}' for r in INTENSITY_RANGES)}); give the divisor (intensity_scale)"
            )
    return intensity if scale == 1.0 else (intensity / np.float32(scale)).astype(np.float32)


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
