"""KittiArchive on hand-made trees (poses, partial downloads, errors) and on the real SemanticKITTI scan."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.archives import ArchiveError, open_archive
from pipeline.archives.formats import content_hash
from pipeline.archives.kitti import KittiArchive

# Tr = T_cam0_velo: camera x = -velo y, camera y = -velo z, camera z = velo x, plus a small offset.
TR = np.array([[0, -1, 0, 0.1], [0, 0, -1, -0.05], [1, 0, 0, -0.3], [0, 0, 0, 1]], dtype=float)
# Camera-0 poses: identity; 2 m along the camera's z (forward); 90 deg about the camera's y (down).
P = np.array(
    [
        np.eye(4),
        [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]],
        [[0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]],
    ],
    dtype=float,
)
# inv(Tr) @ P @ Tr by hand: frame 1 drives 2 m along LiDAR x; frame 2 turns -90 deg about LiDAR z (the camera's
# y points down), and the lever arm of Tr's offset moves the LiDAR to R^T (Ry - I) t_Tr = (0.2, 0.4, 0).
T_WORLD_LIDAR = np.array(
    [
        np.eye(4),
        [[1, 0, 0, 2], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
        [[0, 1, 0, 0.2], [-1, 0, 0, 0.4], [0, 0, 1, 0], [0, 0, 0, 1]],
    ],
    dtype=float,
)


def _poses_text(P: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.17g}" for v in T[:3].ravel()) + "\n" for T in P)


def _write_scan(seq_dir: Path, frame: int, cloud: np.ndarray) -> Path:
    path = seq_dir / "velodyne" / f"{frame:06d}.bin"
    path.parent.mkdir(parents=True, exist_ok=True)
    cloud.astype("<f4").tofile(path)
    return path


def _make_kitti(root: Path, frames: list[int], n_poses: int | None = 3, calib: bool = True, seq: str = "00") -> Path:
    """A sequence with the given frames on disk (5 points each), ``n_poses`` lines of P in ROOT/poses."""
    seq_dir = root / "sequences" / seq
    rng = np.random.default_rng(frames[0] if frames else 0)
    for frame in frames:
        _write_scan(seq_dir, frame, rng.uniform(-10, 10, size=(5, 4)))
    if calib:
        (seq_dir / "calib.txt").write_text("P0: 7 0 6 0 0 7 1 0 0 0 1 0\nTr: " + _poses_text(TR[None]))
    if n_poses is not None:
        (root / "poses").mkdir(exist_ok=True)
        (root / "poses" / f"{seq}.txt").write_text(_poses_text(P[:n_poses]))
    return seq_dir


def test_lidar_poses_match_hand_computation(tmp_path: Path) -> None:
    _make_kitti(tmp_path, [0, 1, 2])
    index = KittiArchive(tmp_path).index("00")
    np.testing.assert_array_equal(index.frames, [0, 1, 2])
    assert index.T_world_sensor is not None
    np.testing.assert_allclose(index.T_world_sensor, T_WORLD_LIDAR, atol=1e-12)


def test_partial_download_lists_frames_present(tmp_path: Path) -> None:
    _make_kitti(tmp_path, [0, 2])
    archive = open_archive("kitti", tmp_path)
    index = archive.index("00")
    np.testing.assert_array_equal(index.frames, [0, 2])
    np.testing.assert_allclose(index.pose_of(2), T_WORLD_LIDAR[2], atol=1e-12)
    scan = archive.load("00", 2)
    assert scan.scan_id == "00/000002" and scan.num_points == 5
    assert scan.T_world_sensor is not None
    np.testing.assert_allclose(scan.T_world_sensor, T_WORLD_LIDAR[2], atol=1e-12)
    with pytest.raises(ArchiveError, match=r"000001\.bin: frame 1 is not on disk"):
        archive.load("00", 1)


def test_fewer_pose_lines_than_frames(tmp_path: Path) -> None:
    _make_kitti(tmp_path, [0, 2, 5])
    with pytest.raises(ArchiveError, match=r"poses/00\.txt: 3 lines, but frame 5 is on disk"):
        KittiArchive(tmp_path).index("00")


def test_missing_calib_with_poses(tmp_path: Path) -> None:
    _make_kitti(tmp_path, [0], calib=False)
    with pytest.raises(ArchiveError, match=r"00/calib\.txt: file not found"):
        KittiArchive(tmp_path).index("00")


def test_semantickitti_poses_location(tmp_path: Path) -> None:
    seq_dir = _make_kitti(tmp_path, [0, 1, 2], n_poses=None)
    (seq_dir / "poses.txt").write_text(_poses_text(P))
    (seq_dir / "times.txt").write_text("0.0\n0.1\n0.2\n0.3\n")
    index = KittiArchive(tmp_path).index("00")
    assert index.T_world_sensor is not None and index.timestamps_s is not None
    np.testing.assert_allclose(index.T_world_sensor, T_WORLD_LIDAR, atol=1e-12)
    np.testing.assert_array_equal(index.timestamps_s, [0.0, 0.1, 0.2])
    assert KittiArchive(tmp_path).load("00", 1).timestamp_s == 0.1


def test_pose_source_picks_the_file_where_both_exist(tmp_path: Path) -> None:
    """SemanticKITTI's sequences/NN/poses.txt by default (EYOC reads it), KITTI's poses/NN.txt on request."""
    seq_dir = _make_kitti(tmp_path, [0, 1, 2])  # poses/00.txt: P
    moved = P.copy()
    moved[:, 2, 3] += 5.0  # 5 m further along the camera's z: LiDAR x moves 5 m
    (seq_dir / "poses.txt").write_text(_poses_text(moved))
    semantic = KittiArchive(tmp_path).index("00").T_world_sensor
    kitti = KittiArchive(tmp_path, pose_source="kitti").index("00").T_world_sensor
    assert semantic is not None and kitti is not None
    np.testing.assert_allclose(kitti, T_WORLD_LIDAR, atol=1e-12)
    np.testing.assert_allclose(semantic[:, 0, 3] - kitti[:, 0, 3], 5.0, atol=1e-12)
    (tmp_path / "poses" / "00.txt").unlink()  # only one file: read whichever exists
    only = KittiArchive(tmp_path, pose_source="kitti").index("00").T_world_sensor
    assert only is not None
    np.testing.assert_allclose(only, semantic, atol=1e-12)
    with pytest.raises(ValueError, match="unknown pose source 'suma'; valid: semantickitti, kitti"):
        KittiArchive(tmp_path, pose_source="suma")


def test_sequences_without_poses_still_load(tmp_path: Path) -> None:
    _make_kitti(tmp_path, [0, 1], seq="00")
    _make_kitti(tmp_path, [3], n_poses=None, calib=False, seq="11")
    archive = KittiArchive(tmp_path)
    assert archive.sequences() == ["00", "11"]
    assert archive.index("11").T_world_sensor is None
    scan = archive.load("11", 3)
    assert scan.T_world_sensor is None and scan.labels is None and scan.timestamp_s is None


def test_splits(tmp_path: Path) -> None:
    for seq in ("00", "05", "06", "08", "10", "13"):
        _make_kitti(tmp_path, [0], n_poses=None, seq=seq)
    archive = KittiArchive(tmp_path)
    assert archive.sequences("train") == ["00", "05"]
    assert archive.sequences("val") == ["06"]
    assert archive.sequences("test") == ["08", "10"]
    assert archive.sequences() == ["00", "05", "06", "08", "10", "13"]
    with pytest.raises(ValueError, match="unknown KITTI split 'dev'; valid: train, val, test"):
        archive.sequences("dev")


def test_wrong_size_bin_names_the_file(tmp_path: Path) -> None:
    seq_dir = _make_kitti(tmp_path, [0], n_poses=None)
    (seq_dir / "velodyne" / "000000.bin").write_bytes(b"\0" * 18)
    with pytest.raises(ArchiveError, match=r"sequences/00/velodyne/000000\.bin: size 18 bytes"):
        KittiArchive(tmp_path).load("00", 0)


def test_nan_points_dropped_and_counted_with_their_labels(tmp_path: Path) -> None:
    seq_dir = tmp_path / "sequences" / "00"
    cloud = np.array([[1, 2, 3, 0.5], [np.nan, 0, 0, 0.1], [4, 5, 6, 0.7], [0, np.inf, 0, 0.2]], dtype=np.float32)
    _write_scan(seq_dir, 0, cloud)
    (seq_dir / "labels").mkdir()
    np.array([40, 10, 252 | (7 << 16), 50], dtype="<u4").tofile(seq_dir / "labels" / "000000.label")
    scan = KittiArchive(tmp_path).load("00", 0)
    assert scan.n_nonfinite_dropped == 2
    np.testing.assert_array_equal(scan.points, cloud[[0, 2], :3])
    np.testing.assert_array_equal(scan.intensity, cloud[[0, 2], 3])
    assert scan.labels is not None and scan.labels.tolist() == [9, 1]  # road, (moving) car
    assert KittiArchive(tmp_path, labels=False).load("00", 0).labels is None


def test_badly_named_scan(tmp_path: Path) -> None:
    seq_dir = _make_kitti(tmp_path, [0], n_poses=None)
    _write_scan(seq_dir, 0, np.zeros((1, 4))).rename(seq_dir / "velodyne" / "12.bin")
    with pytest.raises(ArchiveError, match=r"12\.bin: KITTI scans are named by six-digit frame number"):
        KittiArchive(tmp_path).index("00")


def test_unknown_sequence_and_missing_root(tmp_path: Path) -> None:
    _make_kitti(tmp_path, [0], n_poses=None)
    with pytest.raises(ArchiveError, match=r"sequences/07/velodyne: no such folder; sequences present: \['00'\]"):
        KittiArchive(tmp_path).index("07")
    with pytest.raises(ArchiveError, match="sequences: no such folder"):
        KittiArchive(tmp_path / "elsewhere")


def test_real_semantickitti_scan(shared_data: Path, tmp_path: Path) -> None:
    seq_dir = tmp_path / "sequences" / "08"
    (seq_dir / "velodyne").mkdir(parents=True)
    (seq_dir / "labels").mkdir()
    shutil.copy(shared_data / "semantickitti_scan/000000.bin", seq_dir / "velodyne")
    shutil.copy(shared_data / "semantickitti_scan/000000.label", seq_dir / "labels")
    archive = KittiArchive(tmp_path)
    assert archive.sequences("test") == ["08"]
    scan = archive.load("08", 0)
    assert scan.num_points == 123_389 and scan.n_nonfinite_dropped == 0
    assert scan.content_hash == content_hash((shared_data / "semantickitti_scan/000000.bin").read_bytes())
    assert scan.labels is not None and scan.labels.dtype == np.uint8
    counts = np.bincount(scan.labels, minlength=20)
    assert counts[9] == 20975  # raw 40 road
    assert counts[1] == 544 + 990  # raw 10 car + raw 252 moving-car
    assert counts[0] == 4458 + 5 + 809 + 1652  # unlabeled, outlier, other-structure, other-object
    assert scan.points.min(axis=0)[0] == pytest.approx(-79.6, abs=0.05)


def test_real_cropped_kitti_object_scan(shared_data: Path, tmp_path: Path) -> None:
    velodyne = tmp_path / "sequences" / "00" / "velodyne"
    velodyne.mkdir(parents=True)
    shutil.copy(shared_data / "single_scans_no_gt/kitti_object/000008.bin", velodyne)
    scan = KittiArchive(tmp_path).load("00", 8)
    assert scan.num_points == 17_238
    assert scan.points[:, 0].min() >= 2.8  # cropped to the camera's view
