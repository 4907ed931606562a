"""FolderArchive: flat folders and subfolders of .bin / .ply / .pcd scans with KITTI or TUM poses."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.archives import ArchiveError, open_archive
from pipeline.archives.folder import FolderArchive
from pipeline.archives.formats import content_hash

AV2 = "av2_7fab2350_two_sweeps"
AV2_SWEEPS = ("derived_315966265259836000_xyzi_float32.bin", "derived_315966265360032000_xyzi_float32.bin")


def _kitti_line(T: np.ndarray) -> str:
    return " ".join(f"{v:.17g}" for v in T[:3].ravel()) + "\n"


def _av2_poses(shared_data: Path) -> tuple[np.ndarray, np.ndarray]:
    """(2,) timestamps in s and (2, 4, 4) city_SE3_egovehicle of the two sweeps."""
    rows = np.loadtxt(shared_data / AV2 / "derived_city_SE3_egovehicle_at_sweeps.txt")
    T = np.tile(np.eye(4), (2, 1, 1))
    T[:, :3] = rows[:, 1:].reshape(2, 3, 4)
    return rows[:, 0] * 1e-9, T


def _write_bins(folder: Path, n_scans: int, n_fields: int = 4) -> list[np.ndarray]:
    folder.mkdir(parents=True, exist_ok=True)
    clouds = [np.random.default_rng(i).uniform(-20, 20, (6, n_fields)).astype(np.float32) for i in range(n_scans)]
    for i, cloud in enumerate(clouds):
        cloud.tofile(folder / f"scan_{i:03d}.bin")
    return clouds


def test_av2_bins_with_kitti_poses(shared_data: Path, tmp_path: Path) -> None:
    for name in AV2_SWEEPS:
        shutil.copy(shared_data / AV2 / name, tmp_path)
    _, T_city_ego = _av2_poses(shared_data)
    (tmp_path / "poses.txt").write_text("".join(_kitti_line(T) for T in T_city_ego))
    archive = open_archive("folder", tmp_path, sequence="av2")
    assert archive.sequences() == ["av2"]
    source, target = archive.load("av2", 1), archive.load("av2", 0)
    assert (target.num_points, source.num_points) == (99_229, 99_466)
    assert source.content_hash == content_hash((shared_data / AV2 / AV2_SWEEPS[1]).read_bytes())
    assert source.T_world_sensor is not None and target.T_world_sensor is not None
    T_target_source = np.linalg.inv(target.T_world_sensor) @ source.T_world_sensor
    T_expected = np.loadtxt(shared_data / AV2 / "derived_T_sweep0_sweep1.txt")
    np.testing.assert_allclose(T_target_source, T_expected, atol=2e-6)


def test_av2_folder_as_is_has_no_poses(shared_data: Path) -> None:
    archive = FolderArchive(shared_data / AV2)  # its feather subfolders hold no scans; the .bin copies do
    assert archive.sequences() == [AV2]
    assert archive.index(AV2).T_world_sensor is None
    assert archive.load(AV2, 0).num_points == 99_229


def test_tum_poses_by_suffix_and_option(shared_data: Path, tmp_path: Path) -> None:
    _write_bins(tmp_path, 2)
    timestamps, T_city_ego = _av2_poses(shared_data)
    q_xyzw = Rotation.from_matrix(T_city_ego[:, :3, :3]).as_quat()
    rows = zip(timestamps, T_city_ego[:, :3, 3], q_xyzw, strict=True)
    lines = [" ".join(f"{v:.17g}" for v in [t, *position, *q]) + "\n" for t, position, q in rows]
    (tmp_path / "traj.tum").write_text("".join(lines))
    (tmp_path / "traj.txt").write_text("".join(lines))
    for archive in (
        FolderArchive(tmp_path, poses="traj.tum"),
        FolderArchive(tmp_path, poses="traj.txt", poses_format="tum"),
    ):
        index = archive.index(tmp_path.name)
        assert index.T_world_sensor is not None and index.timestamps_s is not None
        np.testing.assert_allclose(index.T_world_sensor, T_city_ego, atol=2e-6)
        np.testing.assert_allclose(index.timestamps_s, timestamps)
        assert archive.load(tmp_path.name, 1).timestamp_s == pytest.approx(timestamps[1])


def test_ply_and_pcd_folders_give_identical_scans(shared_data: Path, tmp_path: Path) -> None:
    koide = shared_data / "hdl32e_pair_koide"
    shutil.copy(koide / "small_gicp/target.ply", _mkdir(tmp_path / "ply") / "0_target.ply")
    shutil.copy(koide / "small_gicp/source.ply", tmp_path / "ply" / "1_source.ply")
    shutil.copy(koide / "fast_gicp/251370668.pcd", _mkdir(tmp_path / "pcd"))
    shutil.copy(koide / "fast_gicp/251371071.pcd", tmp_path / "pcd")
    archive = FolderArchive(tmp_path)  # subfolders are the sequences
    assert archive.sequences() == ["pcd", "ply"]
    pcd_frames = archive.index("pcd").frames.tolist()
    assert pcd_frames == [251370668, 251371071]  # numeric stems are the frame ids; others number in name order
    assert archive.index("ply").frames.tolist() == [0, 1]
    for frame, pcd_frame, n_points in [(0, pcd_frames[0], 69_088), (1, pcd_frames[1], 69_792)]:
        from_ply, from_pcd = archive.load("ply", frame), archive.load("pcd", pcd_frame)
        assert from_ply.num_points == from_pcd.num_points == n_points
        np.testing.assert_array_equal(from_ply.points, from_pcd.points)
        np.testing.assert_array_equal(from_ply.intensity, from_pcd.intensity)
        assert from_ply.content_hash != from_pcd.content_hash  # hashes are of the files' bytes


def test_pose_count_must_match_scans(tmp_path: Path) -> None:
    _write_bins(tmp_path, 3)
    (tmp_path / "poses.txt").write_text(_kitti_line(np.eye(4)) * 2)
    with pytest.raises(ArchiveError, match=r"poses\.txt: 2 poses for 3 scans"):
        FolderArchive(tmp_path).index(tmp_path.name)
    (tmp_path / "poses.txt").write_text(_kitti_line(np.eye(4)) * 3)
    assert FolderArchive(tmp_path).index(tmp_path.name).T_world_sensor is not None
    with pytest.raises(ArchiveError, match=r"other\.txt: poses file not found"):
        FolderArchive(tmp_path, poses="other.txt").index(tmp_path.name)


def test_bin_fields_and_nan_points(tmp_path: Path) -> None:
    clouds = _write_bins(tmp_path / "seq", 2, n_fields=3)
    clouds[1][2, 1] = np.nan
    clouds[1].tofile(tmp_path / "seq" / "scan_001.bin")
    archive = FolderArchive(tmp_path / "seq", bin_fields=3)
    scan = archive.load("seq", 1)
    assert scan.n_nonfinite_dropped == 1 and scan.num_points == 5
    np.testing.assert_array_equal(scan.points, np.delete(clouds[1], 2, axis=0))
    np.testing.assert_array_equal(scan.intensity, np.zeros(5, np.float32))
    with pytest.raises(ArchiveError, match=r"scan_000\.bin: size 72 bytes is not a multiple of 16"):
        FolderArchive(tmp_path / "seq").load("seq", 0)
    with pytest.raises(ValueError, match="bin_fields must be >= 3"):
        FolderArchive(tmp_path / "seq", bin_fields=2)


def test_errors_and_options(tmp_path: Path) -> None:
    with pytest.raises(ArchiveError, match=r"no scans \(\.bin, \.ply, \.pcd\)"):
        FolderArchive(tmp_path)
    _write_bins(tmp_path / "a", 2)
    _write_bins(tmp_path / "b", 1)
    archive = FolderArchive(tmp_path)
    assert archive.sequences() == ["a", "b"]
    with pytest.raises(ArchiveError, match=r"b: no frame 1; frame ids run 0\.\.0 \(1 scans, ids by name order\)"):
        archive.load("b", 1)
    with pytest.raises(ArchiveError, match="no sequence 'c'; valid: a, b"):
        archive.index("c")
    with pytest.raises(ValueError, match="has no splits"):
        archive.sequences("train")
    with pytest.raises(ValueError, match="holds subfolders"):
        FolderArchive(tmp_path, sequence="x")
    with pytest.raises(ValueError, match="unknown poses_format 'g2o'; valid: kitti, tum"):
        FolderArchive(tmp_path, poses_format="g2o")


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True)
    return path


def test_frames_follow_natural_name_order(tmp_path):
    for i in (10, 9, 1):
        np.full((5, 4), i, dtype=np.float32).tofile(tmp_path / f"{i}.bin")
    archive = FolderArchive(tmp_path)
    (sequence,) = archive.sequences()
    assert archive.index(sequence).frames.tolist() == [1, 9, 10]  # the stems' numbers
    assert [archive.load(sequence, k).points[0, 0] for k in (1, 9, 10)] == [1.0, 9.0, 10.0]
    by_index = FolderArchive(tmp_path, frame_ids="index")  # how such folders were numbered before
    assert [by_index.load(sequence, k).points[0, 0] for k in range(3)] == [1.0, 9.0, 10.0]
    np.full((5, 4), 3, dtype=np.float32).tofile(tmp_path / "scan_3.bin")  # one stem that is no number
    mixed = FolderArchive(tmp_path)
    assert mixed.index(sequence).frames.tolist() == [0, 1, 2, 3]  # natural name order: 1, 9, 10, scan_3
    assert mixed.load(sequence, 3).points[0, 0] == 3.0
