"""Archive writers round-trip through the archive readers: points, intensity, labels, poses, hashes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.archives.formats import content_hash, read_bin, read_kitti_calib, read_label
from pipeline.archives.kitti import KittiArchive
from pipeline.archives.nuscenes import NuScenesArchive
from pipeline.geometry import invert, random_rigid, transform_points
from pipeline.synth.frame import SynthFrame
from pipeline.synth.writers import T_EGO_NUSCLIDAR, write_kitti_sequence, write_nuscenes
from schemas.semantics import RAW_ID, raw_to_train

# KITTI-like Tr (velodyne -> camera 0) and its inverse, the writer's T_velo_cam.
T_CAM0_VELO = np.array([[0, -1, 0, 0.02], [0, 0, -1, -0.07], [1, 0, 0, -0.27], [0, 0, 0, 1]], dtype=float)
T_VELO_CAM = invert(T_CAM0_VELO)


def _frames(n_frames: int, n_points: int = 300, seed: int = 0) -> list[SynthFrame]:
    """Random sweeps 0.5 s apart, far from the world origin, with raw labels and instances."""
    rng = np.random.default_rng(seed)
    raw_ids = np.array(list(RAW_ID.values()), dtype=np.uint32)
    frames = []
    for i in range(n_frames):
        T_world_sensor = random_rigid(rng, max_translation_m=500.0)
        frames.append(
            SynthFrame(
                points=rng.uniform(-60, 60, (n_points, 3)).astype(np.float32),
                intensity=rng.uniform(0, 1, n_points).astype(np.float32),
                ring=rng.integers(0, 64, n_points).astype(np.uint8),
                raw_label=rng.choice(raw_ids, n_points),
                instance=rng.integers(0, 5, n_points).astype(np.uint16),
                T_world_sensor=T_world_sensor,
                timestamp_s=100.0 + 0.5 * i,
            )
        )
    return frames


def _world(T_world_sensor: np.ndarray, points: np.ndarray) -> np.ndarray:
    return transform_points(T_world_sensor, points.astype(np.float64))


def test_kitti_round_trip(tmp_path: Path) -> None:
    frames = _frames(4)
    assert write_kitti_sequence(tmp_path, "03", iter(frames), T_VELO_CAM) == 4
    archive = KittiArchive(tmp_path)
    assert archive.sequences("train") == ["03"]
    np.testing.assert_allclose(read_kitti_calib(tmp_path / "sequences/03/calib.txt"), T_CAM0_VELO, atol=1e-15)
    for i, frame in enumerate(frames):
        scan = archive.load("03", i)
        np.testing.assert_array_equal(scan.points, frame.points)
        np.testing.assert_array_equal(scan.intensity, frame.intensity)
        assert scan.labels is not None
        np.testing.assert_array_equal(scan.labels, raw_to_train(frame.raw_label))
        raw = read_label(tmp_path / f"sequences/03/labels/{i:06d}.label", len(frame.points))
        np.testing.assert_array_equal(raw >> 16, frame.instance)
        assert scan.T_world_sensor is not None
        world_read = _world(scan.T_world_sensor, scan.points)
        np.testing.assert_allclose(world_read, _world(frame.T_world_sensor, frame.points), atol=1e-4)
        assert scan.timestamp_s == frame.timestamp_s


def test_kitti_calib_and_poses_files(tmp_path: Path) -> None:
    write_kitti_sequence(tmp_path, "00", _frames(2), T_VELO_CAM)
    calib = (tmp_path / "sequences/00/calib.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in calib] == ["P0", "P1", "P2", "P3", "Tr"]
    assert all(len(line.split()) == 13 for line in calib)
    assert len((tmp_path / "poses/00.txt").read_text().splitlines()) == 2


def test_nuscenes_round_trip(tmp_path: Path) -> None:
    frames = _frames(5, seed=1)
    scenes = [("scene-a", "train", iter(frames[:3])), ("scene-b", "val", iter(frames[3:]))]
    assert write_nuscenes(tmp_path, scenes, version="v1.0-mini") == 5
    archive = NuScenesArchive(tmp_path)
    assert archive.sequences() == ["scene-a", "scene-b"]
    assert archive.sequences("train") == ["scene-a"] and archive.sequences("val") == ["scene-b"]
    loaded = [archive.load("scene-a", k) for k in range(3)] + [archive.load("scene-b", k) for k in range(2)]
    for scan, frame in zip(loaded, frames, strict=True):
        assert scan.T_world_sensor is not None
        world_read = _world(scan.T_world_sensor, scan.points)
        np.testing.assert_allclose(world_read, _world(frame.T_world_sensor, frame.points), atol=1e-4)
        # nuScenes LiDAR axes: x right (= -left), y forward, z up.
        np.testing.assert_array_equal(scan.points, frame.points[:, [1, 0, 2]] * np.array([-1, 1, 1], np.float32))
        np.testing.assert_array_equal(scan.intensity, frame.intensity)
        np.testing.assert_array_equal(read_bin(scan.path, 5)[:, 4], frame.ring)
        assert scan.timestamp_s == pytest.approx(frame.timestamp_s, abs=1e-6)


def test_nuscenes_tables(tmp_path: Path) -> None:
    write_nuscenes(tmp_path, [("scene-a", "train", _frames(3)), ("scene-b", "val", _frames(2, seed=5))])
    tables = {p.stem: json.loads(p.read_text()) for p in (tmp_path / "v1.0-trainval").glob("*.json")}
    assert set(tables) == {"log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor"}
    tokens = [row["token"] for rows in tables.values() for row in rows]
    assert len(tokens) == len(set(tokens)) == 2 + 2 + 5 + 5 + 5 + 2 + 1
    for calibration in tables["calibrated_sensor"]:
        np.testing.assert_allclose(calibration["translation"], [0.94, 0.0, 1.84])
        np.testing.assert_allclose(calibration["rotation"], [np.sqrt(0.5), 0, 0, -np.sqrt(0.5)], atol=1e-12)
    assert np.allclose(T_EGO_NUSCLIDAR[:3, :3] @ [0, 1, 0], [1, 0, 0])  # LiDAR y (forward) = ego x
    samples = [row for row in tables["sample"] if row["scene_token"] == tables["scene"][0]["token"]]
    assert [row["prev"] for row in samples] == ["", samples[0]["token"], samples[1]["token"]]
    assert [row["next"] for row in samples] == [samples[1]["token"], samples[2]["token"], ""]
    assert tables["scene"][0]["first_sample_token"] == samples[0]["token"]
    assert json.loads((tmp_path / "splits.json").read_text()) == {"train": ["scene-a"], "val": ["scene-b"]}


def test_content_hashes_and_tables_are_deterministic(tmp_path: Path) -> None:
    for root in (tmp_path / "a", tmp_path / "b"):
        write_kitti_sequence(root / "kitti", "00", _frames(2), T_VELO_CAM)
        write_nuscenes(root / "nuscenes", [("scene-a", "train", _frames(2))])
    kitti = [KittiArchive(tmp_path / r / "kitti").load("00", 1) for r in "ab"]
    nuscenes = [NuScenesArchive(tmp_path / r / "nuscenes").load("scene-a", 1) for r in "ab"]
    assert kitti[0].content_hash == kitti[1].content_hash == content_hash(Path(kitti[0].path).read_bytes())
    assert nuscenes[0].content_hash == nuscenes[1].content_hash
    for name in ("sample_data.json", "ego_pose.json"):
        tables = [(tmp_path / r / "nuscenes" / "v1.0-trainval" / name).read_bytes() for r in "ab"]
        assert tables[0] == tables[1]
    assert not list(tmp_path.rglob("*.tmp"))


def test_writer_input_errors(tmp_path: Path) -> None:
    frames = _frames(2)
    with pytest.raises(ValueError, match="scene name 'scene-a' must be non-empty, unique"):
        write_nuscenes(tmp_path, [("scene-a", "train", frames), ("scene-a", "val", frames)])
    with pytest.raises(ValueError, match=r"scene-c frame 1: timestamps must increase strictly"):
        write_nuscenes(tmp_path, [("scene-c", "train", frames[::-1])])
    bad = SynthFrame(**{**frames[0].__dict__, "ring": frames[0].ring[:-1]})
    with pytest.raises(ValueError, match=r"sequence 00 frame 0: ring must be \(300,\)"):
        write_kitti_sequence(tmp_path, "00", [bad], T_VELO_CAM)
    with_instance_bits = SynthFrame(**{**frames[0].__dict__, "raw_label": frames[0].raw_label << 16})
    with pytest.raises(ValueError, match="raw_label must fit 16 bits"):
        write_kitti_sequence(tmp_path, "00", [with_instance_bits], T_VELO_CAM)
    with pytest.raises(ValueError, match="scene-d: no frames"):
        write_nuscenes(tmp_path, [("scene-d", "train", [])])
    with pytest.raises(ValueError, match="T_velo_cam must be 4x4"):
        write_kitti_sequence(tmp_path, "00", frames, np.eye(3))
