"""A user's own folder archive through the ``caesar`` CLI: frame ids by file stem, pose files (KITTI, TUM),
explicit pair lists, intensity in [0, 1], and every bad input answered in one line with exit code 2."""

from __future__ import annotations

import csv
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from pipeline.archives import open_archive
from pipeline.geometry import relative_pose
from service.cli import app

runner = CliRunner()
KOIDE_PCD = ("251370668.pcd", "251371071.pcd")  # the HDL-32E pair's target and source scans, 0-255 intensity


def caesar(*args: object) -> tuple[int, str]:
    result = runner.invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


def _kitti_line(T: np.ndarray) -> str:
    return " ".join(f"{v:.17g}" for v in T[:3].ravel()) + "\n"


def _tum_line(timestamp: float, T: np.ndarray) -> str:
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    return " ".join(f"{v:.17g}" for v in (timestamp, *T[:3, 3], x, y, z, w)) + "\n"


def _poses(n: int) -> np.ndarray:
    """(n, 4, 4) T_world_lidar: a drive along x at 1.5 m per frame with a slow yaw."""
    T = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        T[k, :3, :3] = Rotation.from_euler("z", 2.0 * k, degrees=True).as_matrix()
        T[k, :3, 3] = (1.5 * k, 0.2 * k, 0.0)
    return T


def _write_pcd(path: Path, points: np.ndarray, intensity: np.ndarray) -> None:
    header = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        f"WIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\nDATA binary\n"
    )
    body = np.column_stack([points, intensity]).astype("<f4").tobytes()
    path.write_bytes(header.encode() + body)


def _write_ply(path: Path, points: np.ndarray, intensity: np.ndarray) -> None:
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\nproperty float x\n"
        "property float y\nproperty float z\nproperty float intensity\nend_header\n"
    )
    path.write_bytes(header.encode() + np.column_stack([points, intensity]).astype("<f4").tobytes())


def _synthetic_folder(folder: Path, stems: list[str], writer: str) -> list[np.ndarray]:
    """Scans of one random scene seen from ``_poses``, 0-255 intensity; returns the points per scan."""
    folder.mkdir(parents=True)
    rng = np.random.default_rng(3)
    world = rng.uniform(-30, 30, (2000, 3))
    poses = _poses(len(stems))
    clouds = []
    for stem, T in zip(stems, poses, strict=True):
        points = (world - T[:3, 3]) @ T[:3, :3]  # world -> lidar: R^T (p - t)
        intensity = rng.integers(0, 256, len(points)).astype(np.float32)
        write = _write_pcd if writer == "pcd" else _write_ply
        write(folder / f"{stem}.{writer}", points, intensity)
        clouds.append(points)
    return clouds


@pytest.fixture
def koide_pcd(shared_data: Path, tmp_path: Path) -> Path:
    """The real HDL-32E pair as PCD files named by number, their KITTI poses in the target's frame."""
    sample = shared_data / "hdl32e_pair_koide"
    folder = tmp_path / "hdl32e"
    folder.mkdir()
    for name in KOIDE_PCD:
        shutil.copy(sample / "fast_gicp" / name, folder / name)
    T_target_source = np.loadtxt(sample / "small_gicp" / "T_target_source.txt")
    (folder / "poses.txt").write_text(_kitti_line(np.eye(4)) + _kitti_line(T_target_source))
    return folder


def test_frame_ids_are_file_stems_in_pairs_and_label_pair(koide_pcd: Path, tmp_path: Path) -> None:
    pairs = tmp_path / "pairs.csv"
    code, output = caesar(
        "pairs", "--dataset", "folder", "--root", koide_pcd, "--out", pairs, "--protocol", "train", "--stride", "1"
    )
    assert code == 0, output
    rows = list(csv.DictReader(pairs.open()))
    assert [(r["source"], r["target"]) for r in rows] == [("251370668", "251371071")]
    code, output = caesar("label-pair", "hdl32e/1", "hdl32e/0", "--dataset", "folder", "--root", koide_pcd, "--small")
    assert code == 2 and "no frame 1 in sequence hdl32e (frames 251370668, 251371071)" in output, output


@pytest.mark.slow
def test_label_pair_names_the_scans_by_their_stems(koide_pcd: Path) -> None:
    code, output = caesar(
        "label-pair", "hdl32e/251371071", "hdl32e/251370668", "--dataset", "folder", "--root", koide_pcd,
        "--labeler", "nn", "--small",
    )  # fmt: skip
    assert code == 0, output
    assert "hdl32e/251371071-251370668 with the nn labeler: ok" in output and "tIR" in output


def test_intensity_0_255_is_read_in_0_1(koide_pcd: Path) -> None:
    archive = open_archive("folder", koide_pcd)
    scan = archive.load("hdl32e", 251370668)
    assert scan.intensity.max() == pytest.approx(215 / 255)  # the real PCD's intensity runs 0-215
    raw = open_archive("folder", koide_pcd, intensity_scale=1.0).load("hdl32e", 251370668)
    np.testing.assert_allclose(scan.intensity * 255, raw.intensity, rtol=1e-6)


@pytest.mark.parametrize("writer", ["pcd", "ply"])
def test_kitti_and_tum_poses_give_the_same_pairs(tmp_path: Path, writer: str) -> None:
    stems = [f"{k:06d}" for k in range(0, 40, 2)]  # every other frame on disk: ids 0, 2, ..., 38
    clouds = _synthetic_folder(tmp_path / "drive", stems, writer)
    poses = _poses(len(stems))
    (tmp_path / "drive" / "poses.txt").write_text("".join(_kitti_line(T) for T in poses))
    (tmp_path / "drive" / "trajectory.tum").write_text("".join(_tum_line(0.1 * k, T) for k, T in enumerate(poses)))
    out = {}
    for name, extra in {"kitti": (), "tum": ("--poses", "trajectory.tum", "--poses-format", "tum")}.items():
        out[name] = tmp_path / f"{name}.csv"
        drive = tmp_path / "drive"  # 20 frames: too short for EYOC's test pairs, so the dense sampler
        code, output = caesar(
            "pairs", "--dataset", "folder", "--root", drive, "--sampler", "dense", "--out", out[name], *extra
        )
        assert code == 0, output
    kitti, tum = (list(csv.DictReader(out[n].open())) for n in ("kitti", "tum"))
    assert kitti and [(r["source"], r["target"]) for r in kitti] == [(r["source"], r["target"]) for r in tum]
    assert all(int(r["source"]) % 2 == 0 for r in kitti)  # stem numbers, not positions
    row = kitti[0]
    k_src, k_tgt = stems.index(f"{int(row['source']):06d}"), stems.index(f"{int(row['target']):06d}")
    T = np.array(row["T_target_source"].split(), float).reshape(4, 4)
    np.testing.assert_allclose(T, relative_pose(poses[k_tgt], poses[k_src]), atol=1e-6)
    moved = clouds[k_src] @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(moved, clouds[k_tgt], atol=1e-3)  # the pose maps the same world points


BAD_POSES = [
    ("not rigid", lambda T: _kitti_line(T[0]) + _kitti_line(2 * T[1]) + _kitti_line(T[2]), "poses.txt: line 2 is not"),
    ("count", lambda T: _kitti_line(T[0]) + _kitti_line(T[1]), "poses.txt: 2 poses for 3 scans"),
    ("tum as kitti", lambda T: "".join(_tum_line(k, t) for k, t in enumerate(T)), "--poses-format tum"),
]


@pytest.mark.parametrize("case, text, message", BAD_POSES, ids=[c[0] for c in BAD_POSES])
def test_bad_pose_files_are_refused_naming_file_and_line(tmp_path: Path, case: str, text, message: str) -> None:
    _synthetic_folder(tmp_path / "drive", ["a", "b", "c"], "pcd")
    (tmp_path / "drive" / "poses.txt").write_text(text(_poses(3)))
    code, output = caesar("pairs", "--dataset", "folder", "--root", tmp_path / "drive", "--protocol", "train")
    assert code == 2 and message in output, output
    assert "Traceback" not in output and len(output.strip().splitlines()) == 1
    code, output = caesar(
        "--debug", "pairs", "--dataset", "folder", "--root", tmp_path / "drive", "--protocol", "train"
    )
    assert code == 2 and "Traceback" in output and message in output


def test_bad_input_is_one_line_with_exit_code_2(koide_pcd: Path, tmp_path: Path) -> None:
    listed = tmp_path / "listed.csv"
    listed.write_text("sequence,source,target\nhdl32e,0,1\n")  # positions where ids are stem numbers
    store = tmp_path / "store"
    label = ("label", "--local", "--dataset", "folder", "--archive-root", koide_pcd, "--store", store)
    cases = [
        (("eval", "--dataset", "folder", "--root", koide_pcd), "no eval pairs (distance bins 5-50 m)"),
        (("pairs", "--dataset", "kitti", "--root", koide_pcd, "--poses", "p.txt"), "--poses: options of folder"),
        (("pairs", "--dataset", "folder", "--root", koide_pcd, "--poses", "none.txt"), "none.txt: poses file not"),
        (("eval", "--dataset", "folder", "--root", koide_pcd, "--pairs", listed), "no frame 0 in sequence hdl32e"),
        ((*label, "--teacher-version", "t", "--labeler", "nn", "--split", "train"), "folder archives have no splits"),
        ((*label, "--teacher-version", "t", "--labeler", "nn", "--pairs", listed), "no frame 0 in sequence hdl32e"),
        (("pairs", "--dataset", "folder", "--root", koide_pcd, "--intensity-scale", "x"), "--intensity-scale"),
    ]
    for args, message in cases:
        code, output = caesar(*args)
        assert code == 2 and message in output, (args, output)
        assert len(output.strip().splitlines()) == 1 and "Traceback" not in output, output
    assert not store.exists()  # refused before anything was written
    code, output = caesar("store")  # a group without its command still shows its help
    assert "Usage: caesar store [OPTIONS] COMMAND" in output and "stats" in output


@pytest.mark.slow
def test_label_lists_exactly_the_pairs_and_a_truncated_scan_is_a_failed_row(koide_pcd: Path, tmp_path: Path) -> None:
    """``caesar label --local --pairs`` in a subprocess on the real HDL-32E pair plus a truncated scan: exit 3."""
    data = (koide_pcd / KOIDE_PCD[0]).read_bytes()
    (koide_pcd / "251371500.pcd").write_bytes(data[: len(data) // 2])  # cut mid-body
    (koide_pcd / "poses.txt").write_text((koide_pcd / "poses.txt").read_text() + _kitti_line(np.eye(4)))
    listed = tmp_path / "listed.csv"
    listed.write_text("sequence,source,target\nhdl32e,251371071,251370668\nhdl32e,251370668,251371500\n")
    store = tmp_path / "store"
    command = [
        str(Path(sys.executable).with_name("caesar")), "label", "--local", "--dataset", "folder",
        "--archive-root", str(koide_pcd), "--store", str(store), "--teacher-version", "t0", "--labeler", "nn",
        "--small", "--pairs", str(listed), "--max-pairs", "5", "--workers", "1", "--shard-size", "2",
    ]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=600, env=_one_cpu_env())
    output = done.stdout + done.stderr
    assert done.returncode == 3, output
    assert "1 of 2 pairs failed; first reasons:" in output and "251371500.pcd: truncated" in output, output
    assert "fewer than --max-pairs 5" in output
    assert "Token authentication" not in output and "Started a local Ray" not in output  # in the log, not here
    from workers.store import open_store

    rows = open_store(str(store)).connect().sql("SELECT source, target, status FROM pairs ORDER BY source DESC")
    assert rows.fetchall() == [(251371071, 251370668, "ok"), (251370668, 251371500, "failed")]


def _one_cpu_env() -> dict[str, str]:
    import os

    return os.environ | {"CAESAR_RAY_NUM_CPUS": "1"}
