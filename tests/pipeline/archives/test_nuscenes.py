"""NuScenesArchive on hand-written tables with known quaternions, around the real LIDAR_TOP sample."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.archives import ArchiveError, open_archive
from pipeline.archives.formats import content_hash
from pipeline.archives.nuscenes import NuScenesArchive

REAL_SCAN = "single_scans_no_gt/nuscenes/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
C45 = float(np.cos(np.pi / 4))

# LIDAR_TOP mount: yaw -90 deg (nuScenes' LiDAR x points right), 0.94 m forward, 1.84 m up.
CALIB = {"rotation": [C45, 0, 0, -C45], "translation": [0.94, 0.0, 1.84]}
# (timestamp us, ego rotation w x y z, ego translation, expected T_world_sensor by hand).
KEY_FRAMES_A = [
    # yaw +90 deg: rotations cancel; t = Rz(90) (0.94, 0, 1.84) + (10, 20, 0.5).
    (1_000_000, [C45, 0, 0, C45], [10, 20, 0.5], [[1, 0, 0, 10], [0, 1, 0, 20.94], [0, 0, 1, 2.34]]),
    # 180 deg about x: R = diag(1, -1, -1) Rz(-90); t = (0.94, 0, -1.84) + (1, 2, 3).
    (1_500_000, [0, 1, 0, 0], [1, 2, 3], [[0, 1, 0, 1.94], [1, 0, 0, 2], [0, 0, -1, 1.16]]),
    # identity ego: T = calibrated_sensor.
    (2_000_000, [1, 0, 0, 0], [0, 0, 0], [[0, 1, 0, 0.94], [-1, 0, 0, 0], [0, 0, 1, 1.84]]),
]


def _expected(rows: list[list[float]]) -> np.ndarray:
    return np.vstack([np.array(rows, dtype=float), [0, 0, 0, 1]])


def _dump(path: Path, rows: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows))


def _make_nuscenes(root: Path, shared_data: Path, version: str = "v1.0-mini", missing: tuple[str, ...] = ()) -> None:
    """scene-0001: three LIDAR_TOP key frames (the real sample first) listed out of time order, a non-key sweep
    and a camera frame; scene-0002: one key frame. Files named in ``missing`` are left off the disk."""
    tables: dict[str, list[dict[str, Any]]] = {
        "sensor": [{"token": "s-lidar", "channel": "LIDAR_TOP"}, {"token": "s-cam", "channel": "CAM_FRONT"}],
        "calibrated_sensor": [
            {"token": "c-lidar", "sensor_token": "s-lidar", **CALIB},
            {"token": "c-cam", "sensor_token": "s-cam", "rotation": [1, 0, 0, 0], "translation": [1, 0, 1.5]},
        ],
        "scene": [{"token": "sc1", "name": "scene-0001"}, {"token": "sc2", "name": "scene-0002"}],
        "sample": [],
        "sample_data": [],
        "ego_pose": [],
    }
    frames = [("sc1", k, *key_frame) for k, key_frame in enumerate(KEY_FRAMES_A)]
    frames.append(("sc2", 0, 5_000_000, [1, 0, 0, 0], [7, 7, 7], []))
    for scene, k, timestamp, rotation, translation, _ in reversed(frames):
        token = f"{scene}-{k}"
        tables["sample"].append({"token": token, "timestamp": timestamp, "scene_token": scene})
        tables["ego_pose"].append({"token": f"e-{token}", "rotation": rotation, "translation": translation})
        filename = f"samples/LIDAR_TOP/{token}__LIDAR_TOP__{timestamp}.pcd.bin"
        tables["sample_data"].append(_sample_data(token, timestamp, "c-lidar", filename, key=True))
        tables["sample_data"].append(_sample_data(token, timestamp + 50_000, "c-lidar", "sweeps/x.pcd.bin", key=False))
        tables["sample_data"].append(_sample_data(token, timestamp, "c-cam", "samples/CAM_FRONT/x.jpg", key=True))
        if token in missing:
            continue
        if token == "sc1-0":
            shutil.copy(shared_data / REAL_SCAN, _mkparent(root / filename))
        else:
            np.random.default_rng(k).uniform(-5, 5, (4, 5)).astype("<f4").tofile(_mkparent(root / filename))
    for name, rows in tables.items():
        _dump(root / version / f"{name}.json", rows)


def _sample_data(sample: str, timestamp: int, calib: str, filename: str, key: bool) -> dict[str, Any]:
    return {
        "token": f"sd-{sample}-{calib}-{key}",
        "sample_token": sample,
        "ego_pose_token": f"e-{sample}",
        "calibrated_sensor_token": calib,
        "timestamp": timestamp,
        "is_key_frame": key,
        "filename": filename,
    }


def _mkparent(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def test_poses_match_hand_computation(tmp_path: Path, shared_data: Path) -> None:
    _make_nuscenes(tmp_path, shared_data)
    index = open_archive("nuscenes", tmp_path).index("scene-0001")
    np.testing.assert_array_equal(index.frames, [0, 1, 2])  # ordered by timestamp, not table order
    assert index.T_world_sensor is not None and index.timestamps_s is not None
    for T, (_, _, _, rows) in zip(index.T_world_sensor, KEY_FRAMES_A, strict=True):
        np.testing.assert_allclose(T, _expected(rows), atol=1e-12)
    np.testing.assert_allclose(index.timestamps_s, [1.0, 1.5, 2.0])


def test_load_real_lidar_top_sample(tmp_path: Path, shared_data: Path) -> None:
    _make_nuscenes(tmp_path, shared_data)
    scan = NuScenesArchive(tmp_path).load("scene-0001", 0)
    assert scan.num_points == 34_688 and scan.n_nonfinite_dropped == 0
    assert scan.content_hash == content_hash((shared_data / REAL_SCAN).read_bytes())
    assert scan.labels is None and scan.timestamp_s == 1.0
    assert scan.T_world_sensor is not None
    np.testing.assert_allclose(scan.T_world_sensor, _expected(KEY_FRAMES_A[0][3]), atol=1e-12)
    assert scan.intensity.max() <= 255


def test_partial_download(tmp_path: Path, shared_data: Path) -> None:
    _make_nuscenes(tmp_path, shared_data, missing=("sc1-1", "sc2-0"))
    archive = NuScenesArchive(tmp_path)
    assert archive.sequences() == ["scene-0001"]
    index = archive.index("scene-0001")
    np.testing.assert_array_equal(index.frames, [0, 2])  # frame numbers stay those of the full scene
    np.testing.assert_allclose(index.pose_of(2), _expected(KEY_FRAMES_A[2][3]), atol=1e-12)
    with pytest.raises(ArchiveError, match=r"sc1-1__LIDAR_TOP__1500000\.pcd\.bin: file not found"):
        archive.load("scene-0001", 1)
    with pytest.raises(ArchiveError, match=r"scene scene-0001: no key frame 3; valid: 0\.\.2"):
        archive.load("scene-0001", 3)
    with pytest.raises(ArchiveError, match="no scene named 'scene-9999'"):
        archive.index("scene-9999")


def test_splits_from_root_file_and_option(tmp_path: Path, shared_data: Path) -> None:
    _make_nuscenes(tmp_path, shared_data)
    _dump(tmp_path / "splits.json", {"train": ["scene-0001"], "val": ["scene-0002", "scene-0500"]})
    archive = NuScenesArchive(tmp_path)
    assert archive.sequences("train") == ["scene-0001"]
    assert archive.sequences("val") == ["scene-0002"]
    with pytest.raises(ValueError, match="unknown nuScenes split 'test'; valid: train, val"):
        archive.sequences("test")
    _dump(tmp_path / "mine.json", {"test": ["scene-0001", "scene-0002"]})
    assert NuScenesArchive(tmp_path, split_file=tmp_path / "mine.json").sequences("test") == [
        "scene-0001",
        "scene-0002",
    ]
    _dump(tmp_path / "bad.json", {"test": "scene-0001"})
    with pytest.raises(ArchiveError, match=r"bad\.json: expected a JSON object"):
        NuScenesArchive(tmp_path, split_file=tmp_path / "bad.json").sequences("test")


def test_no_split_definition(tmp_path: Path, shared_data: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _make_nuscenes(tmp_path, shared_data)
    monkeypatch.setitem(sys.modules, "nuscenes.utils.splits", None)  # the devkit is not importable
    archive = NuScenesArchive(tmp_path)
    assert archive.sequences() == ["scene-0001", "scene-0002"]
    with pytest.raises(ArchiveError, match=r"split_file=.*splits\.json.*nuscenes-devkit"):
        archive.sequences("train")


def test_version_resolution(tmp_path: Path, shared_data: Path) -> None:
    with pytest.raises(ArchiveError, match=r"expected one v1\.0-\* table folder, found none"):
        NuScenesArchive(tmp_path)
    _make_nuscenes(tmp_path, shared_data, version="v1.0-mini")
    _make_nuscenes(tmp_path, shared_data, version="v1.0-trainval")
    with pytest.raises(ArchiveError, match=r"found v1\.0-mini, v1\.0-trainval; pass version="):
        NuScenesArchive(tmp_path)
    assert NuScenesArchive(tmp_path, version="v1.0-trainval").sequences() == ["scene-0001", "scene-0002"]
    with pytest.raises(ArchiveError, match=r"v1\.0-test: no such table folder"):
        NuScenesArchive(tmp_path, version="v1.0-test")


def test_missing_or_malformed_tables(tmp_path: Path, shared_data: Path) -> None:
    _make_nuscenes(tmp_path, shared_data)
    (tmp_path / "v1.0-mini" / "ego_pose.json").unlink()
    with pytest.raises(ArchiveError, match=r"ego_pose\.json: file not found"):
        NuScenesArchive(tmp_path).sequences()
    _dump(tmp_path / "v1.0-mini" / "ego_pose.json", [{"token": "e-sc1-0"}])
    with pytest.raises(ArchiveError, match=r"malformed nuScenes tables.*'rotation'"):
        NuScenesArchive(tmp_path).sequences()
