"""Low-level readers against the real samples and small hand-made files."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from pipeline.archives.base import ArchiveError
from pipeline.archives.formats import (
    content_hash,
    finite_points,
    read_bin,
    read_kitti_calib,
    read_kitti_poses,
    read_kitti_times,
    read_label,
    read_pcd,
    read_ply,
    read_tum_poses,
)
from schemas.semantics import raw_to_train

NUSCENES_SCAN = "single_scans_no_gt/nuscenes/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"

# SOURCE.md's raw-id counts, summed per training id (raw 252 moving-car -> car, 254 moving-person -> person,
# 1 outlier / 52 other-structure / 99 other-object -> unlabeled).
SEMANTICKITTI_TRAIN_COUNTS = {
    0: 4458 + 5 + 809 + 1652,
    1: 544 + 990,
    2: 20,
    6: 23 + 138,
    9: 20975,
    10: 84,
    11: 30092,
    13: 2126,
    14: 531,
    15: 24514,
    16: 3978,
    17: 30925,
    18: 413,
    19: 1112,
}


# --- real samples ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("relative", "n_fields", "n_points"),
    [
        ("semantickitti_scan/000000.bin", 4, 123_389),
        ("single_scans_no_gt/kitti_object/000008.bin", 4, 17_238),
        (NUSCENES_SCAN, 5, 34_688),
        ("av2_7fab2350_two_sweeps/derived_315966265259836000_xyzi_float32.bin", 4, 99_229),
        ("av2_7fab2350_two_sweeps/derived_315966265360032000_xyzi_float32.bin", 4, 99_466),
    ],
)
def test_read_bin_real_scans(shared_data: Path, relative: str, n_fields: int, n_points: int) -> None:
    cloud = read_bin(shared_data / relative, n_fields)
    assert cloud.shape == (n_points, n_fields)
    assert cloud.dtype == np.float32
    assert np.isfinite(cloud).all()


def test_nuscenes_scan_ring_and_intensity(shared_data: Path) -> None:
    cloud = read_bin(shared_data / NUSCENES_SCAN, 5)
    assert set(np.unique(cloud[:, 4])) <= set(range(32))  # HDL-32E ring index
    assert 0 <= cloud[:, 3].min() and cloud[:, 3].max() <= 255


def test_read_label_semantickitti_counts(shared_data: Path) -> None:
    raw = read_label(shared_data / "semantickitti_scan/000000.label", 123_389)
    assert raw.dtype == np.uint32
    assert np.count_nonzero((raw & 0xFFFF) == 252) == 990
    assert len(np.unique(raw >> 16)) == 12  # distinct instance ids, as SOURCE.md counts them
    train = raw_to_train(raw)
    ids, counts = np.unique(train, return_counts=True)
    assert dict(zip(ids.tolist(), counts.tolist(), strict=True)) == SEMANTICKITTI_TRAIN_COUNTS


def test_ply_and_pcd_of_the_same_scan_agree(shared_data: Path) -> None:
    for ply, pcd, n in [("target.ply", "251370668.pcd", 69_088), ("source.ply", "251371071.pcd", 69_792)]:
        ply_points, ply_intensity = read_ply(shared_data / "hdl32e_pair_koide/small_gicp" / ply)
        pcd_points, pcd_intensity = read_pcd(shared_data / "hdl32e_pair_koide/fast_gicp" / pcd)
        assert ply_points.shape == pcd_points.shape == (n, 3)
        np.testing.assert_array_equal(ply_points, pcd_points)
        assert ply_intensity is not None and pcd_intensity is not None
        np.testing.assert_array_equal(ply_intensity, pcd_intensity)


# --- raw files: size checks -----------------------------------------------------------------------------


def test_read_bin_wrong_size_names_file_and_size(tmp_path: Path) -> None:
    path = tmp_path / "000000.bin"
    path.write_bytes(b"\0" * 20)
    with pytest.raises(ArchiveError, match=r"000000\.bin.*20 bytes.*multiple of 16"):
        read_bin(path, 4)
    assert read_bin(path, 5).shape == (1, 5)


def test_read_bin_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ArchiveError, match=r"nope\.bin: file not found"):
        read_bin(tmp_path / "nope.bin", 4)


def test_read_label_count_mismatch(tmp_path: Path) -> None:
    path = tmp_path / "000000.label"
    np.arange(5, dtype="<u4").tofile(path)
    with pytest.raises(ArchiveError, match=r"000000\.label: 5 labels, but the scan has 6 points"):
        read_label(path, 6)
    path.write_bytes(b"\0" * 7)
    with pytest.raises(ArchiveError, match="7 bytes"):
        read_label(path, 1)


# --- PLY / PCD ------------------------------------------------------------------------------------------


def _ply_header(fmt: str, n: int, properties: str, extra: str = "") -> bytes:
    return f"ply\nformat {fmt} 1.0\ncomment made by hand\nelement vertex {n}\n{properties}{extra}end_header\n".encode()


def test_read_ply_binary_with_faces_and_uchar_field(tmp_path: Path) -> None:
    points = np.array([[1, 2, 3], [4, 5, 6]], dtype=np.float32)
    vertex = np.zeros(2, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("intensity", "<f8")])
    vertex["x"], vertex["y"], vertex["z"], vertex["intensity"] = *points.T, [0.25, 0.5]
    properties = "property float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty double intensity\n"
    faces = "element face 1\nproperty list uchar int vertex_indices\n"
    face_bytes = np.array([3], "u1").tobytes() + np.array([0, 1, 1], "<i4").tobytes()
    path = tmp_path / "cloud.ply"
    path.write_bytes(_ply_header("binary_little_endian", 2, properties, faces) + vertex.tobytes() + face_bytes)
    xyz, intensity = read_ply(path)
    np.testing.assert_array_equal(xyz, points)
    assert intensity is not None
    np.testing.assert_array_equal(intensity, np.array([0.25, 0.5], np.float32))


def test_read_ply_ascii_without_intensity(tmp_path: Path) -> None:
    path = tmp_path / "cloud.ply"
    properties = "property float x\nproperty float y\nproperty float z\n"
    path.write_bytes(_ply_header("ascii", 2, properties) + b"1 2 3\n-4.5 5 6e-1\n")
    xyz, intensity = read_ply(path)
    np.testing.assert_array_equal(xyz, np.array([[1, 2, 3], [-4.5, 5, 0.6]], np.float32))
    assert intensity is None


def test_read_ply_errors(tmp_path: Path) -> None:
    path = tmp_path / "bad.ply"
    path.write_bytes(_ply_header("binary_little_endian", 3, "property float x\nproperty float y\n") + b"\0" * 24)
    with pytest.raises(ArchiveError, match=r"bad\.ply: no scalar field z"):
        read_ply(path)
    path.write_bytes(_ply_header("binary_little_endian", 3, "property float x\n") + b"\0" * 8)
    with pytest.raises(ArchiveError, match="truncated"):
        read_ply(path)
    path.write_bytes(b"not a ply\nend_header\n")
    with pytest.raises(ArchiveError, match="not a PLY file"):
        read_ply(path)


def _pcd_header(fields: str, size: str, type_: str, count: str, n: int, data: str) -> bytes:
    lines = [
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION 0.7",
        f"FIELDS {fields}",
        f"SIZE {size}",
        f"TYPE {type_}",
        f"COUNT {count}",
        f"WIDTH {n}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {n}",
        f"DATA {data}",
    ]
    return ("\n".join(lines) + "\n").encode()


def test_read_pcd_binary_honours_size_type_count(tmp_path: Path) -> None:
    # A float64 x, a padding field of 3 bytes, a COUNT 3 normal and a uint16 intensity, in that order.
    dtype = np.dtype([("x", "<f8"), ("_", "u1", (3,)), ("y", "<f4"), ("z", "<f4"), ("n", "<f4", (3,)), ("i", "<u2")])
    table = np.zeros(3, dtype=dtype)
    table["x"], table["y"], table["z"], table["i"] = [1, 2, 3], [4, 5, 6], [7, 8, 9], [10, 20, 30]
    header = _pcd_header("x _ y z normal intensity", "8 1 4 4 4 2", "F U F F F U", "1 3 1 1 3 1", 3, "binary")
    path = tmp_path / "cloud.pcd"
    path.write_bytes(header + table.tobytes())
    xyz, intensity = read_pcd(path)
    np.testing.assert_array_equal(xyz, np.array([[1, 4, 7], [2, 5, 8], [3, 6, 9]], np.float32))
    assert intensity is not None
    np.testing.assert_array_equal(intensity, [10, 20, 30])


def test_read_pcd_ascii_with_nan(tmp_path: Path) -> None:
    path = tmp_path / "cloud.pcd"
    path.write_bytes(
        _pcd_header("x y z rgb", "4 4 4 4", "F F F F", "1 1 1 1", 2, "ascii") + b"1 2 3 0\nnan nan nan 0\n"
    )
    xyz, intensity = read_pcd(path)
    assert intensity is None
    np.testing.assert_array_equal(xyz[0], [1, 2, 3])
    assert np.isnan(xyz[1]).all()


def test_read_pcd_errors(tmp_path: Path) -> None:
    path = tmp_path / "cloud.pcd"
    path.write_bytes(_pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 2, "binary_compressed") + b"\0" * 8)
    with pytest.raises(ArchiveError, match=r"cloud\.pcd: PCD DATA binary_compressed is not supported"):
        read_pcd(path)
    path.write_bytes(_pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 2, "binary") + b"\0" * 20)
    with pytest.raises(ArchiveError, match="truncated"):
        read_pcd(path)
    path.write_bytes(_pcd_header("x y z", "4 4 4", "F X F", "1 1 1", 1, "binary") + b"\0" * 12)
    with pytest.raises(ArchiveError, match=r"TYPE X SIZE 4; valid TYPE\+SIZE: F2, F4"):
        read_pcd(path)


def test_readers_match_open3d_writers(tmp_path: Path) -> None:
    from pipeline.o3d import open3d

    o3d = open3d()
    points = np.random.default_rng(0).uniform(-50, 50, size=(100, 3))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    for name, ascii_ in [("a.ply", True), ("b.ply", False), ("a.pcd", True), ("b.pcd", False)]:
        assert o3d.io.write_point_cloud(str(tmp_path / name), cloud, write_ascii=ascii_)
        reader = read_ply if name.endswith(".ply") else read_pcd
        xyz, _ = reader(tmp_path / name)
        np.testing.assert_allclose(xyz, points, atol=1e-4)  # ascii files keep about 6 digits


# --- poses, times, calibration --------------------------------------------------------------------------


def test_read_kitti_poses(tmp_path: Path) -> None:
    path = tmp_path / "00.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n0 -1 0 1.5 1 0 0 2 0 0 1 -3\n")
    T = read_kitti_poses(path)
    assert T.shape == (2, 4, 4) and T.dtype == np.float64
    np.testing.assert_array_equal(T[0], np.eye(4))
    np.testing.assert_array_equal(T[1], [[0, -1, 0, 1.5], [1, 0, 0, 2], [0, 0, 1, -3], [0, 0, 0, 1]])
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0\n")
    with pytest.raises(ArchiveError, match=r"00\.txt: line 2 has 3 numbers, expected 12"):
        read_kitti_poses(path)


def test_read_tum_poses(tmp_path: Path) -> None:
    path = tmp_path / "poses.tum"
    s = np.sqrt(0.5)
    path.write_text(f"# timestamp tx ty tz qx qy qz qw\n10.5 1 2 3 0 0 {s} {s}\n11.0 0 0 0 0 0 0 2\n")
    timestamps, T = read_tum_poses(path)
    np.testing.assert_array_equal(timestamps, [10.5, 11.0])
    expected = np.array([[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]], dtype=float)  # 90 deg yaw
    np.testing.assert_allclose(T[0], expected, atol=1e-12)
    np.testing.assert_allclose(T[1], np.eye(4), atol=1e-12)  # unnormalised identity quaternion
    path.write_text("0 0 0 0 0 0 0 0\n")
    with pytest.raises(ArchiveError, match="zero or non-finite norm"):
        read_tum_poses(path)


def test_read_kitti_times(tmp_path: Path) -> None:
    path = tmp_path / "times.txt"
    path.write_text("0.000000e+00\n1.037359e-01\n")
    np.testing.assert_array_equal(read_kitti_times(path), [0.0, 0.1037359])


@pytest.mark.parametrize("key", ["Tr", "Tr_velo_to_cam"])
def test_read_kitti_calib(tmp_path: Path, key: str) -> None:
    path = tmp_path / "calib.txt"
    path.write_text(f"P0: 7 0 6 0 0 7 1 0 0 0 1 0\n{key}: 0 -1 0 0.1 0 0 -1 0.2 1 0 0 0.3\n")
    np.testing.assert_array_equal(
        read_kitti_calib(path), [[0, -1, 0, 0.1], [0, 0, -1, 0.2], [1, 0, 0, 0.3], [0, 0, 0, 1]]
    )


def test_read_kitti_calib_refuses_a_non_rigid_tr(tmp_path: Path) -> None:
    path = tmp_path / "calib.txt"
    path.write_text("Tr: 0 -1 0 0.1 0 0 -1 0.2 1 0 0.03 0.3\n")  # third row not unit length
    with pytest.raises(ArchiveError, match="not a rigid transform"):
        read_kitti_calib(path)


def test_read_kitti_calib_without_tr(tmp_path: Path) -> None:
    path = tmp_path / "calib.txt"
    path.write_text("P0: 7 0 6 0 0 7 1 0 0 0 1 0\n")
    with pytest.raises(ArchiveError, match=r"calib\.txt: no 'Tr:'.*keys: P0"):
        read_kitti_calib(path)


# --- hashing, finite points -----------------------------------------------------------------------------


def test_content_hash_is_blake2b_128() -> None:
    assert content_hash(b"") == "cae66941d9efbd404e4d88758ea67670"
    assert content_hash(b"scan") == hashlib.blake2b(b"scan", digest_size=16).hexdigest()


def test_finite_points_drops_and_counts() -> None:
    points = np.array([[0, 0, 0], [np.nan, 0, 0], [1, np.inf, 1], [2, 2, 2]], dtype=np.float32)
    intensity = np.array([0.1, 0.2, 0.3, np.nan], dtype=np.float32)
    labels = np.array([1, 2, 3, 4], dtype=np.uint8)
    kept_points, kept_intensity, kept_labels, n_dropped = finite_points(points, intensity, labels, path="x.bin")
    assert n_dropped == 3
    np.testing.assert_array_equal(kept_points, [[0, 0, 0]])
    np.testing.assert_array_equal(kept_intensity, np.array([0.1], np.float32))
    assert kept_labels is not None and kept_labels.tolist() == [1]


def test_finite_points_empty_scans() -> None:
    with pytest.raises(ArchiveError, match=r"x\.bin: empty scan \(no points\)"):
        finite_points(np.zeros((0, 3), np.float32), np.zeros(0, np.float32), path="x.bin")
    with pytest.raises(ArchiveError, match=r"x\.bin: empty scan \(all 2 points are NaN/Inf\)"):
        finite_points(np.full((2, 3), np.nan, np.float32), np.zeros(2, np.float32), path="x.bin")
