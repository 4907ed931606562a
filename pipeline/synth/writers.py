"""Write synthetic sweeps as KITTI / SemanticKITTI and nuScenes archives that pipeline.archives reads back.

Each file is written to a temporary name and renamed into place; point files come first and the files that
index them (poses, tables, splits) last, so an interrupted write never indexes a missing scan.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.archives.nuscenes import LIDAR_CHANNEL
from pipeline.atomic import atomic_path
from pipeline.geometry import invert
from pipeline.synth.frame import SynthFrame

# Dummy KITTI camera projections P0..P3 (sequence 00's intrinsics, 0.54 m stereo baseline).
_FOCAL_PX, _CX_PX, _CY_PX, _BASELINE_M = 718.856, 607.1928, 185.2157, 0.54
_CAMERA_OFFSETS_M = {"P0": 0.0, "P1": -_BASELINE_M, "P2": 0.06, "P3": -_BASELINE_M + 0.06}

# SynthFrame sensor axes (x forward, y left, z up) <- nuScenes LiDAR axes (x right, y forward, z up).
T_SENSOR_NUSCLIDAR = np.array([[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
# nuScenes ego frame (x forward, y left, z up, origin under the rear axle) <- LIDAR_TOP: the same rotation,
# mounted 0.94 m forward and 1.84 m up.
T_EGO_NUSCLIDAR = T_SENSOR_NUSCLIDAR.copy()
T_EGO_NUSCLIDAR[:3, 3] = (0.94, 0.0, 1.84)


# --- KITTI --------------------------------------------------------------------------------------------


def write_kitti_sequence(root: str | Path, sequence: str, frames: Iterable[SynthFrame], T_velo_cam: np.ndarray) -> int:
    """Write ``frames`` as sequence ``sequence`` of a KITTI odometry / SemanticKITTI tree; returns the count.

    ``T_velo_cam`` (4, 4) maps camera-0 points into the velodyne frame; calib.txt's ``Tr`` is its inverse
    (velodyne -> camera 0). Poses go to ``ROOT/poses/<sequence>.txt`` as camera-0 poses
    ``Tr @ T_world_sensor @ inv(Tr)``, so the reader's ``inv(Tr) @ P @ Tr`` gives the frames' own poses.
    Existing files of the same frame numbers are replaced.
    """
    root, T_velo_cam = Path(root), np.asarray(T_velo_cam, dtype=np.float64)
    if T_velo_cam.shape != (4, 4):
        raise ValueError(f"T_velo_cam must be 4x4, got {T_velo_cam.shape}")
    T_cam0_velo = invert(T_velo_cam)
    seq_dir = root / "sequences" / sequence
    T_world_cam0, timestamps = [], []
    for i, frame in enumerate(frames):
        _check_frame(frame, f"sequence {sequence} frame {i}")
        _write_atomic(seq_dir / "velodyne" / f"{i:06d}.bin", _kitti_scan_bytes(frame))
        _write_atomic(seq_dir / "labels" / f"{i:06d}.label", _kitti_label_bytes(frame))
        T_world_cam0.append(T_cam0_velo @ frame.T_world_sensor @ T_velo_cam)
        timestamps.append(frame.timestamp_s)
    _write_atomic(seq_dir / "times.txt", "".join(f"{t:.17g}\n" for t in timestamps).encode())
    _write_atomic(seq_dir / "calib.txt", _kitti_calib_text(T_cam0_velo).encode())
    _write_atomic(root / "poses" / f"{sequence}.txt", "".join(_row_3x4(T) for T in T_world_cam0).encode())
    return len(timestamps)


def _kitti_scan_bytes(frame: SynthFrame) -> bytes:
    """x, y, z, intensity as little-endian float32 x4 per point."""
    cloud = np.column_stack([frame.points, frame.intensity]).astype("<f4")
    return cloud.tobytes()


def _kitti_label_bytes(frame: SynthFrame) -> bytes:
    """SemanticKITTI ``.label``: raw id in the low 16 bits, instance id in the high 16."""
    instance_bits = frame.instance.astype(np.uint32) << np.uint32(16)
    return (frame.raw_label.astype(np.uint32) | instance_bits).astype("<u4").tobytes()


def _kitti_calib_text(T_cam0_velo: np.ndarray) -> str:
    lines = [f"{name}: {_numbers(_projection(offset_m).ravel())}\n" for name, offset_m in _CAMERA_OFFSETS_M.items()]
    return "".join(lines) + f"Tr: {_numbers(T_cam0_velo[:3].ravel())}\n"


def _projection(offset_m: float) -> np.ndarray:
    """(3, 4) rectified camera projection of a camera ``offset_m`` along camera 0's x axis."""
    K = np.array([[_FOCAL_PX, 0.0, _CX_PX], [0.0, _FOCAL_PX, _CY_PX], [0.0, 0.0, 1.0]])
    return np.column_stack([K, K @ np.array([offset_m, 0.0, 0.0])])


def _row_3x4(T: np.ndarray) -> str:
    return _numbers(T[:3].ravel()) + "\n"


def _numbers(values: np.ndarray) -> str:
    """Space-separated, with enough digits to read back the same float64."""
    return " ".join(f"{v:.17g}" for v in values)


# --- nuScenes -----------------------------------------------------------------------------------------


def write_nuscenes(
    root: str | Path,
    scenes: Iterable[tuple[str, str, Iterable[SynthFrame]]],
    version: str = "v1.0-trainval",
) -> int:
    """Write (scene name, split name, frames) as a nuScenes tree; every frame becomes a LIDAR_TOP key frame.

    Pass frames 0.5 s apart for nuScenes' 2 Hz key frames; timestamps must increase within a scene. Points are
    rotated into nuScenes' LiDAR axes (x right, y forward, z up); calibrated_sensor holds T_EGO_NUSCLIDAR and
    ego_pose ``T_world_sensor @ T_SENSOR_NUSCLIDAR @ inv(T_EGO_NUSCLIDAR)``, so the reader's
    ego_pose @ calibrated_sensor is the frame's pose composed with that rotation and world points agree.
    Tokens are hashes of scene name and frame number. The tables and ROOT/splits.json are replaced, not merged.
    Returns the number of key frames written.
    """
    root = Path(root)
    tables: dict[str, list[dict[str, Any]]] = {
        name: [] for name in ("log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor")
    }
    tables["sensor"] = [{"token": _token("sensor", LIDAR_CHANNEL), "channel": LIDAR_CHANNEL, "modality": "lidar"}]
    splits: dict[str, list[str]] = {}
    for scene, split, frames in scenes:
        if not scene or "/" in scene or any(scene in names for names in splits.values()):
            raise ValueError(f"scene name {scene!r} must be non-empty, unique and free of '/'")
        _write_scene(root, scene, frames, tables)
        splits.setdefault(split, []).append(scene)
    for name, rows in tables.items():
        _write_atomic(root / version / f"{name}.json", json.dumps(rows, indent=0).encode())
    _write_atomic(root / "splits.json", json.dumps(splits, indent=2).encode())
    return len(tables["sample_data"])


def _write_scene(root: Path, scene: str, frames: Iterable[SynthFrame], tables: dict[str, list[dict[str, Any]]]) -> None:
    """Write a scene's point files as the frames stream in, then append its rows to ``tables``."""
    samples: list[dict[str, Any]] = []
    sample_data: list[dict[str, Any]] = []
    for i, frame in enumerate(frames):
        _check_frame(frame, f"scene {scene} frame {i}")
        timestamp_us = round(frame.timestamp_s * 1e6)
        if samples and timestamp_us <= samples[-1]["timestamp"]:
            raise ValueError(f"scene {scene} frame {i}: timestamps must increase strictly (µs), got {timestamp_us}")
        filename = f"samples/{LIDAR_CHANNEL}/synth-{scene}__{LIDAR_CHANNEL}__{timestamp_us}.pcd.bin"
        _write_atomic(root / filename, _nuscenes_scan_bytes(frame))
        T_world_nusclidar = frame.T_world_sensor @ T_SENSOR_NUSCLIDAR
        ego = _pose_record(_token("ego_pose", scene, str(i)), T_world_nusclidar @ invert(T_EGO_NUSCLIDAR))
        tables["ego_pose"].append({**ego, "timestamp": timestamp_us})
        samples.append(_linked("sample", scene, i, timestamp=timestamp_us, scene_token=_token("scene", scene)))
        sample_data.append(
            _linked(
                "sample_data",
                scene,
                i,
                sample_token=samples[-1]["token"],
                ego_pose_token=ego["token"],
                calibrated_sensor_token=_token("calibrated_sensor", scene),
                timestamp=timestamp_us,
                fileformat="pcd",
                is_key_frame=True,
                height=0,
                width=0,
                filename=filename,
            )
        )
    if not samples:
        raise ValueError(f"scene {scene}: no frames")
    samples[-1]["next"] = sample_data[-1]["next"] = ""  # the last key frame links to nothing
    tables["sample"] += samples
    tables["sample_data"] += sample_data
    tables["scene"].append(_scene_record(scene, samples))
    tables["log"].append({"token": _token("log", scene), "logfile": f"synth-{scene}", "vehicle": "synth"})
    calibration = _pose_record(_token("calibrated_sensor", scene), T_EGO_NUSCLIDAR)
    tables["calibrated_sensor"].append({**calibration, "sensor_token": _token("sensor", LIDAR_CHANNEL)})


def _linked(table: str, scene: str, i: int, **fields: Any) -> dict[str, Any]:
    """A record of the i-th key frame with its token and prev/next tokens (next fixed up for the last one)."""
    prev = _token(table, scene, str(i - 1)) if i else ""
    return {"token": _token(table, scene, str(i)), "prev": prev, "next": _token(table, scene, str(i + 1)), **fields}


def _scene_record(scene: str, samples: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "token": _token("scene", scene),
        "log_token": _token("log", scene),
        "name": scene,
        "description": "synthetic",
        "nbr_samples": len(samples),
        "first_sample_token": samples[0]["token"],
        "last_sample_token": samples[-1]["token"],
    }


def _nuscenes_scan_bytes(frame: SynthFrame) -> bytes:
    """x, y, z (nuScenes LiDAR axes), intensity, ring as little-endian float32 x5 per point."""
    points_nusclidar = frame.points.astype(np.float64) @ T_SENSOR_NUSCLIDAR[:3, :3]  # p_l = R^T p_s, row-wise
    cloud = np.column_stack([points_nusclidar, frame.intensity, frame.ring]).astype("<f4")
    return cloud.tobytes()


def _pose_record(token: str, T: np.ndarray) -> dict[str, Any]:
    """nuScenes pose fields: translation and rotation as a (w, x, y, z) quaternion."""
    q_wxyz = Rotation.from_matrix(T[:3, :3]).as_quat(canonical=True, scalar_first=True)  # w >= 0
    return {"token": token, "translation": T[:3, 3].tolist(), "rotation": q_wxyz.tolist()}


def _token(*parts: str) -> str:
    """A deterministic 32-hex nuScenes-style token."""
    return hashlib.blake2b("/".join(parts).encode(), digest_size=16).hexdigest()


# --- shared -------------------------------------------------------------------------------------------


def _check_frame(frame: SynthFrame, where: str) -> None:
    n = len(frame.points)
    if frame.points.shape != (n, 3):
        raise ValueError(f"{where}: points must be (N, 3), got {frame.points.shape}")
    for name in ("intensity", "ring", "raw_label", "instance"):
        if getattr(frame, name).shape != (n,):
            raise ValueError(f"{where}: {name} must be ({n},), got {getattr(frame, name).shape}")
    if n and frame.raw_label.max() > 0xFFFF:
        raise ValueError(f"{where}: raw_label must fit 16 bits (instance ids go in `instance`)")
    if frame.T_world_sensor.shape != (4, 4):
        raise ValueError(f"{where}: T_world_sensor must be 4x4, got {frame.T_world_sensor.shape}")


def _write_atomic(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
