"""nuScenes archives: LIDAR_TOP key frames of each scene, with poses from the JSON tables.

Layout::

    ROOT/samples/LIDAR_TOP/*.pcd.bin   float32 x5 (x, y, z, intensity, ring), nuScenes LiDAR frame
    ROOT/<version>/{scene,sample,sample_data,ego_pose,calibrated_sensor,sensor}.json
    ROOT/splits.json                   optional {split name: [scene names]}

Sequences are scene names; frame k is the scene's k-th LIDAR_TOP key frame by timestamp (2 Hz), counted over
the tables, so frame numbers stay the same when only some point files are on disk.
T_world_sensor = ego_pose @ calibrated_sensor (quaternions are w, x, y, z). ROOT may be a bucket URI: the
tables are read once, each point folder is listed once, and sweeps are read by key.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import objstore
from pipeline.archives.base import ArchiveError, archive_root, register_archive
from pipeline.archives.formats import (
    bin_from_bytes,
    build_scan,
    list_folder,
    pose_matrices,
    read_bytes,
    read_text,
    rotations_from_quaternions,
)
from schemas.scan import Scan, SequenceIndex

LIDAR_CHANNEL = "LIDAR_TOP"
BIN_FIELDS = 5  # x, y, z, intensity, ring


@dataclass(frozen=True)
class KeyFrame:
    """One LIDAR_TOP key frame of a scene, as the tables describe it."""

    filename: str  # relative to the archive root
    timestamp_us: int
    T_world_sensor: np.ndarray  # (4, 4) float64


@register_archive("nuscenes")
class NuScenesArchive:
    """A nuScenes tree (full, mini or partially downloaded).

    Options: ``version`` names the table folder (default: the single ``v1.0-*`` folder in ROOT);
    ``split_file`` is a JSON file {split name: [scene names]} (default: ROOT/splits.json, else
    nuscenes-devkit's ``create_splits_scenes()``).
    """

    has_splits = True
    train_start_every = 8
    train_intervals_count_scans = False
    train_max_distance_m: float | None = 100.0

    def __init__(self, root: str | Path, *, version: str | None = None, split_file: str | Path | None = None) -> None:
        self.root = archive_root(root)
        root_files, root_folders = list_folder(self.root)
        tables = version or _single_version(self.root, root_folders)
        self.tables_dir = objstore.join(self.root, tables)
        if tables not in root_folders:
            raise ArchiveError(f"{self.tables_dir}: no such table folder (version={version!r})")
        self.split_file = None if split_file is None else str(split_file)
        self._has_splits_json = "splits.json" in root_files
        self._listings: dict[str, frozenset[str]] = {}
        self._indices: dict[str, SequenceIndex] = {}

    @cached_property
    def key_frames(self) -> dict[str, list[KeyFrame]]:
        """Scene name -> its LIDAR_TOP key frames ordered by timestamp (all of them, on disk or not)."""
        return _load_key_frames(self.tables_dir)

    @cached_property
    def splits(self) -> dict[str, list[str]]:
        """Split name -> scene names, from ``split_file``, ROOT/splits.json or nuscenes-devkit."""
        if self.split_file is not None:
            return _read_splits(self.split_file)
        if self._has_splits_json:
            return _read_splits(objstore.join(self.root, "splits.json"))
        try:
            from nuscenes.utils.splits import create_splits_scenes
        except ImportError:
            raise ArchiveError(
                f"{self.root}: no nuScenes split definition; pass split_file=<JSON {{split: [scene names]}}>, "
                f"add {objstore.join(self.root, 'splits.json')}, or install nuscenes-devkit"
            ) from None
        return {name: list(scenes) for name, scenes in create_splits_scenes().items()}

    def sequences(self, split: str | None = None) -> list[str]:
        """Scene names with at least one key-frame point file on disk, optionally only those of a split."""
        present = [name for name in sorted(self.key_frames) if len(self.index(name).frames)]
        if split is None:
            return present
        if split not in self.splits:
            raise ValueError(f"unknown nuScenes split {split!r}; valid: {', '.join(sorted(self.splits))}")
        wanted = set(self.splits[split])
        return [name for name in present if name in wanted]

    def index(self, sequence: str) -> SequenceIndex:
        """Key frames whose point file is on disk, with sensor poses and timestamps."""
        if sequence not in self._indices:
            self._indices[sequence] = self._build_index(sequence)
        return self._indices[sequence]

    def load(self, sequence: str, frame: int) -> Scan:
        """Read one key frame's LIDAR_TOP sweep."""
        key_frame = self._key_frame(sequence, frame)
        path = objstore.join(self.root, key_frame.filename)
        data = read_bytes(path)
        cloud = bin_from_bytes(data, BIN_FIELDS, path)  # (N, 5) float32
        return build_scan(
            sequence,
            frame,
            data,
            path,
            cloud[:, :3],
            cloud[:, 3],
            key_frame.T_world_sensor,
            timestamp_s=key_frame.timestamp_us * 1e-6,
        )

    def _scene(self, sequence: str) -> list[KeyFrame]:
        if sequence not in self.key_frames:
            raise ArchiveError(f"{objstore.join(self.tables_dir, 'scene.json')}: no scene named {sequence!r}")
        return self.key_frames[sequence]

    def _key_frame(self, sequence: str, frame: int) -> KeyFrame:
        key_frames = self._scene(sequence)
        if not 0 <= frame < len(key_frames):
            raise ArchiveError(f"scene {sequence}: no key frame {frame}; valid: 0..{len(key_frames) - 1}")
        return key_frames[frame]

    def _build_index(self, sequence: str) -> SequenceIndex:
        key_frames = self._scene(sequence)
        frames = np.array([k for k, kf in enumerate(key_frames) if self._on_disk(kf.filename)], dtype=np.int64)
        T_world_sensor = np.array([key_frames[k].T_world_sensor for k in frames]).reshape(-1, 4, 4)
        timestamps = np.array([key_frames[k].timestamp_us * 1e-6 for k in frames], dtype=np.float64)
        return SequenceIndex(sequence, frames, T_world_sensor, timestamps)

    def _on_disk(self, filename: str) -> bool:
        """Whether a file exists, from one listing per folder (cheaper than a stat per key frame)."""
        path = objstore.join(self.root, filename)
        folder = objstore.parent(path)
        if folder not in self._listings:
            try:
                names = list_folder(folder)[0]
            except ArchiveError:
                names = []
            self._listings[folder] = frozenset(names)
        return objstore.name(path) in self._listings[folder]


def _single_version(root: str, folders: list[str]) -> str:
    versions = sorted(name for name in folders if name.startswith("v1.0-"))
    if len(versions) != 1:
        found = ", ".join(versions) if versions else "none"
        raise ArchiveError(f"{root}: expected one v1.0-* table folder, found {found}; pass version=<folder name>")
    return versions[0]


def _table(tables_dir: str, name: str) -> list[dict[str, Any]]:
    path = objstore.join(tables_dir, f"{name}.json")
    try:
        rows = json.loads(read_text(path))
    except json.JSONDecodeError as e:
        raise ArchiveError(f"{path}: invalid JSON ({e})") from None
    if not isinstance(rows, list):
        raise ArchiveError(f"{path}: expected a JSON list of records, got {type(rows).__name__}")
    return rows


def _poses_by_token(rows: list[dict[str, Any]], path: str) -> dict[str, np.ndarray]:
    """Records with ``rotation`` (w, x, y, z) and ``translation`` -> token -> (4, 4) float64."""
    if not rows:
        return {}
    q_wxyz = np.array([r["rotation"] for r in rows], dtype=np.float64)
    translations = np.array([r["translation"] for r in rows], dtype=np.float64)
    T = pose_matrices(rotations_from_quaternions(q_wxyz, path), translations)
    return {r["token"]: T[i] for i, r in enumerate(rows)}


def _load_key_frames(tables_dir: str) -> dict[str, list[KeyFrame]]:
    """Read each table once and keep only what the LIDAR_TOP key frames need."""
    try:
        return _key_frames_from_tables(tables_dir)
    except ArchiveError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise ArchiveError(f"{tables_dir}: malformed nuScenes tables ({type(e).__name__}: {e})") from None


def _key_frames_from_tables(tables_dir: str) -> dict[str, list[KeyFrame]]:
    lidar_sensors = {r["token"] for r in _table(tables_dir, "sensor") if r["channel"] == LIDAR_CHANNEL}
    calibrations = [r for r in _table(tables_dir, "calibrated_sensor") if r["sensor_token"] in lidar_sensors]
    T_ego_sensor = _poses_by_token(calibrations, objstore.join(tables_dir, "calibrated_sensor.json"))
    lidar_rows = [
        r
        for r in _table(tables_dir, "sample_data")
        if r["is_key_frame"] and r["calibrated_sensor_token"] in T_ego_sensor
    ]
    ego_tokens = {r["ego_pose_token"] for r in lidar_rows}
    ego_rows = [r for r in _table(tables_dir, "ego_pose") if r["token"] in ego_tokens]
    T_world_ego = _poses_by_token(ego_rows, objstore.join(tables_dir, "ego_pose.json"))
    scene_of_sample = {r["token"]: r["scene_token"] for r in _table(tables_dir, "sample")}
    scene_names = {r["token"]: r["name"] for r in _table(tables_dir, "scene")}
    key_frames: dict[str, list[KeyFrame]] = {name: [] for name in scene_names.values()}
    for r in lidar_rows:
        T_world_sensor = T_world_ego[r["ego_pose_token"]] @ T_ego_sensor[r["calibrated_sensor_token"]]
        scene = scene_names[scene_of_sample[r["sample_token"]]]
        key_frames[scene].append(KeyFrame(r["filename"], int(r["timestamp"]), T_world_sensor))
    for frames in key_frames.values():
        frames.sort(key=lambda kf: kf.timestamp_us)
    return key_frames


def _read_splits(path: str) -> dict[str, list[str]]:
    try:
        splits = json.loads(read_text(path))
    except json.JSONDecodeError as e:
        raise ArchiveError(f"{path}: invalid JSON ({e})") from None
    valid = isinstance(splits, dict) and all(
        isinstance(v, list) and all(isinstance(s, str) for s in v) for v in splits.values()
    )
    if not valid:
        raise ArchiveError(f"{path}: expected a JSON object {{split name: [scene names]}}")
    return splits
