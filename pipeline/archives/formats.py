"""Low-level readers for LiDAR point files, labels, poses and calibration.

Every reader returns plain numpy arrays and raises ArchiveError naming the file and the problem. The
``*_from_bytes`` variants parse bytes already read, so an archive reads a point file once for both the
points and its content hash.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline import objstore
from pipeline.archives.base import ArchiveError
from schemas.scan import Scan

RIGID_TOLERANCE = 1e-3  # largest |R R^T - I| entry accepted for a calibration rotation
INTENSITY_FIELDS = ("intensity", "scalar_intensity")  # PLY / PCD field names read as intensity

# PLY property type -> numpy type code (both the PLY 1.0 names and the sized aliases).
_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_PLY_FORMATS = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": ""}
# PCD TYPE + SIZE ("F4") -> numpy type code ("f4").
_PCD_TYPES = {f"{t}{s}": f"{t.lower()}{s}" for t, sizes in (("F", "248"), ("I", "1248"), ("U", "1248")) for s in sizes}

Cloud = tuple[np.ndarray, np.ndarray | None]  # points (N, 3) float32, intensity (N,) float32 or None


def content_hash(data: bytes) -> str:
    """blake2b-128 hex digest of a file's bytes."""
    return hashlib.blake2b(data, digest_size=16).hexdigest()


def read_bytes(path: str | Path) -> bytes:
    """A file's or bucket object's bytes; ArchiveError naming it when it is missing, denied or unreadable.

    A store that stays unreachable through the retries raises ``objstore.ObjectStoreUnavailableError``
    instead: that is no fault of the scan, and the job retries the shard.
    """
    try:
        return objstore.read_bytes(path)
    except FileNotFoundError as e:
        detail = str(e) if objstore.is_remote(path) else f"{path}: file not found"
        raise ArchiveError(detail) from None
    except objstore.ObjectIOError as e:
        raise ArchiveError(str(e)) from None
    except OSError as e:
        raise ArchiveError(f"{path}: cannot read ({e.strerror})") from None


def list_folder(path: str | Path) -> tuple[list[str], list[str]]:
    """(file names, subfolder names) of a folder or bucket prefix, one listing; ArchiveError when it is none."""
    try:
        return objstore.list_dir(path)
    except (FileNotFoundError, NotADirectoryError, objstore.ObjectIOError) as e:
        detail = str(e) if objstore.is_remote(path) else f"{path}: no such folder"
        raise ArchiveError(detail) from None


def read_text(path: str | Path) -> str:
    """A text file's contents; ArchiveError when it is missing, unreadable or not UTF-8."""
    try:
        return read_bytes(path).decode()
    except UnicodeDecodeError as e:
        raise ArchiveError(f"{path}: not a text file ({e})") from None


# --- raw float32 scans and SemanticKITTI labels ---------------------------------------------------------


def bin_from_bytes(data: bytes, n_fields: int, path: str | Path) -> np.ndarray:
    """Parse a raw little-endian float32 point file into (N, n_fields) float32."""
    if n_fields < 1:
        raise ValueError(f"n_fields must be >= 1, got {n_fields}")
    row_bytes = 4 * n_fields
    if len(data) % row_bytes:
        raise ArchiveError(
            f"{path}: size {len(data)} bytes is not a multiple of {row_bytes} (float32 x {n_fields} per point)"
        )
    return np.frombuffer(data, dtype="<f4").reshape(-1, n_fields)


def read_bin(path: str | Path, n_fields: int) -> np.ndarray:
    """Read a raw float32 point file (KITTI ``.bin``: 4 fields, nuScenes ``.pcd.bin``: 5) as (N, n_fields)."""
    return bin_from_bytes(read_bytes(path), n_fields, path)


def read_label(path: str | Path, n_points: int) -> np.ndarray:
    """Read a SemanticKITTI ``.label`` file: (N,) uint32, raw id in the low 16 bits, instance in the high 16."""
    data = read_bytes(path)
    if len(data) % 4:
        raise ArchiveError(f"{path}: size {len(data)} bytes is not a multiple of 4 (one uint32 per point)")
    labels = np.frombuffer(data, dtype="<u4")
    if len(labels) != n_points:
        raise ArchiveError(f"{path}: {len(labels)} labels, but the scan has {n_points} points")
    return labels


def finite_points(
    points: np.ndarray, intensity: np.ndarray, labels: np.ndarray | None = None, *, path: str | Path
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, int]:
    """Drop rows whose coordinates or intensity are NaN/Inf.

    points (N, 3), intensity (N,), labels (N,) or None -> (points (M, 3) float32 contiguous,
    intensity (M,) float32, labels (M,) or None, N - M). ArchiveError naming ``path`` when M == 0.
    """
    finite = np.isfinite(points).all(axis=1) & np.isfinite(intensity)
    n_dropped = int(len(finite) - np.count_nonzero(finite))
    if n_dropped == len(finite):
        detail = "no points" if n_dropped == 0 else f"all {n_dropped} points are NaN/Inf"
        raise ArchiveError(f"{path}: empty scan ({detail})")
    if n_dropped:
        points, intensity = points[finite], intensity[finite]
        labels = None if labels is None else labels[finite]
    kept_points = np.ascontiguousarray(points, dtype=np.float32)
    return kept_points, np.ascontiguousarray(intensity, dtype=np.float32), labels, n_dropped


def build_scan(
    sequence: str,
    frame: int,
    data: bytes,
    path: str | Path,
    points: np.ndarray,
    intensity: np.ndarray | None,
    T_world_sensor: np.ndarray | None,
    labels: np.ndarray | None = None,
    timestamp_s: float | None = None,
) -> Scan:
    """The Scan of a point file's parsed contents: non-finite points dropped and counted, bytes hashed.

    ``intensity`` None (a format without it) becomes zeros.
    """
    if intensity is None:
        intensity = np.zeros(len(points), dtype=np.float32)
    points, intensity, labels, n_dropped = finite_points(points, intensity, labels, path=path)
    return Scan(
        scan_id=f"{sequence}/{frame:06d}",
        sequence=sequence,
        frame=frame,
        points=points,
        intensity=intensity,
        T_world_sensor=T_world_sensor,
        content_hash=content_hash(data),
        labels=labels,
        timestamp_s=timestamp_s,
        n_nonfinite_dropped=n_dropped,
        path=str(path),
    )


# --- PLY ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _PlyElement:
    name: str
    count: int
    properties: tuple[tuple[str, str], ...]  # (name, numpy type code); "" marks a list property


def _split_header(data: bytes, end_marker: bytes, path: str | Path) -> tuple[list[str], int]:
    """Header lines up to and including the line starting with ``end_marker``, and the body's byte offset."""
    start = data.find(b"\n" + end_marker)
    if start < 0:
        raise ArchiveError(f"{path}: no {end_marker.decode()!r} line; not a valid header")
    newline = data.find(b"\n", start + 1)
    body = len(data) if newline < 0 else newline + 1
    try:
        lines = data[:body].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise ArchiveError(f"{path}: header is not ASCII") from None
    return [line.strip() for line in lines if line.strip()], body


def _ply_header(lines: list[str], path: str | Path) -> tuple[str, list[_PlyElement]]:
    """PLY header lines -> (byte-order prefix or "" for ascii, elements in file order)."""
    if not lines or lines[0] != "ply":
        raise ArchiveError(f"{path}: not a PLY file (first line must be 'ply')")
    fmt: str | None = None
    elements: list[_PlyElement] = []
    for line in lines[1:]:
        words = line.split()
        if words[0] == "format":
            if len(words) < 2 or words[1] not in _PLY_FORMATS:
                raise ArchiveError(f"{path}: unknown PLY format {line!r}; valid: {', '.join(_PLY_FORMATS)}")
            fmt = _PLY_FORMATS[words[1]]
        elif words[0] == "element" and len(words) == 3:
            elements.append(_PlyElement(words[1], _header_int(words[2], line, path), ()))
        elif words[0] == "property":
            if not elements or len(words) < 3:
                raise ArchiveError(f"{path}: malformed PLY header line {line!r}")
            prop = (words[-1], "" if words[1] == "list" else _ply_type(words[1], path))
            last = elements[-1]
            elements[-1] = _PlyElement(last.name, last.count, (*last.properties, prop))
    if fmt is None:
        raise ArchiveError(f"{path}: PLY header has no 'format' line")
    return fmt, elements


def _ply_type(name: str, path: str | Path) -> str:
    if name not in _PLY_TYPES:
        raise ArchiveError(f"{path}: unknown PLY property type {name!r}; valid: {', '.join(_PLY_TYPES)}")
    return _PLY_TYPES[name]


def _ply_vertex_columns(
    data: bytes, body: int, fmt: str, elements: list[_PlyElement], path: str | Path
) -> dict[str, np.ndarray]:
    """The vertex element's properties as name -> (N,) arrays."""
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise ArchiveError(f"{path}: PLY has no 'vertex' element (elements: {', '.join(names) or 'none'})")
    before, vertex = elements[: names.index("vertex")], elements[names.index("vertex")]
    if any(code == "" for e in [*before, vertex] for _, code in e.properties):
        raise ArchiveError(f"{path}: list properties in or before the PLY vertex element are not supported")
    if fmt == "":
        return _ply_ascii_columns(data[body:], sum(e.count for e in before), vertex, path)
    dtype = np.dtype([(name, fmt + code) for name, code in vertex.properties])
    offset = body + sum(e.count * np.dtype([("", fmt + c) for _, c in e.properties]).itemsize for e in before)
    if len(data) < offset + vertex.count * dtype.itemsize:
        raise ArchiveError(f"{path}: truncated; {vertex.count} vertices need {vertex.count * dtype.itemsize} bytes")
    table = np.frombuffer(data, dtype=dtype, count=vertex.count, offset=offset)
    return {name: table[name] for name in dtype.names or ()}


def _ply_ascii_columns(body: bytes, skip_lines: int, vertex: _PlyElement, path: str | Path) -> dict[str, np.ndarray]:
    lines = body.decode("ascii", errors="replace").splitlines()[skip_lines : skip_lines + vertex.count]
    n_props = len(vertex.properties)
    values = _parse_floats(" ".join(lines), path)
    if len(lines) != vertex.count or len(values) != vertex.count * n_props:
        raise ArchiveError(f"{path}: expected {vertex.count} vertex lines of {n_props} values")
    table = values.reshape(vertex.count, n_props)
    return {name: table[:, i] for i, (name, _) in enumerate(vertex.properties)}


def ply_from_bytes(data: bytes, path: str | Path) -> Cloud:
    """Parse a PLY file (ascii or binary) into points (N, 3) float32 and intensity (N,) float32 or None."""
    lines, body = _split_header(data, b"end_header", path)
    fmt, elements = _ply_header(lines, path)
    return _cloud_from_columns(_ply_vertex_columns(data, body, fmt, elements, path), path)


def read_ply(path: str | Path) -> Cloud:
    """Read a PLY point cloud: x, y, z and, when present, ``intensity`` or ``scalar_intensity``."""
    return ply_from_bytes(read_bytes(path), path)


# --- PCD ----------------------------------------------------------------------------------------------


def _pcd_header(lines: list[str], path: str | Path) -> dict[str, list[str]]:
    header = {line.split()[0].upper(): line.split()[1:] for line in lines if not line.startswith("#")}
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if key not in header:
            raise ArchiveError(f"{path}: PCD header has no {key} line")
    n_fields = len(header["FIELDS"])
    header.setdefault("COUNT", ["1"] * n_fields)
    if any(len(header[key]) != n_fields for key in ("SIZE", "TYPE", "COUNT")):
        raise ArchiveError(f"{path}: PCD FIELDS, SIZE, TYPE and COUNT must have {n_fields} entries each")
    return header


def _pcd_dtype(header: dict[str, list[str]], path: str | Path) -> np.dtype:
    """Structured little-endian dtype of one PCD point; repeated names (``_`` padding) are made unique."""
    fields = []
    for i, (name, size, kind, count) in enumerate(
        zip(header["FIELDS"], header["SIZE"], header["TYPE"], header["COUNT"], strict=True)
    ):
        if kind + size not in _PCD_TYPES:
            valid = ", ".join(_PCD_TYPES)
            raise ArchiveError(f"{path}: PCD field {name!r} has TYPE {kind} SIZE {size}; valid TYPE+SIZE: {valid}")
        unique = name if name not in header["FIELDS"][:i] else f"{name}_{i}"
        shape = () if count == "1" else (_header_int(count, f"COUNT of {name}", path),)
        fields.append((unique, "<" + _PCD_TYPES[kind + size], shape))
    return np.dtype(fields)


def _pcd_point_count(header: dict[str, list[str]], path: str | Path) -> int:
    if header.get("POINTS"):
        return _header_int(header["POINTS"][0], "POINTS", path)
    if header.get("WIDTH") and header.get("HEIGHT"):
        return _header_int(header["WIDTH"][0], "WIDTH", path) * _header_int(header["HEIGHT"][0], "HEIGHT", path)
    raise ArchiveError(f"{path}: PCD header has neither POINTS nor WIDTH and HEIGHT")


def _pcd_ascii_columns(body: bytes, dtype: np.dtype, n_points: int, path: str | Path) -> dict[str, np.ndarray]:
    widths = [int(np.prod(dtype[name].shape)) for name in dtype.names or ()]
    values = _parse_floats(body.decode("ascii", errors="replace"), path)
    if len(values) != n_points * sum(widths):
        raise ArchiveError(f"{path}: {len(values)} ascii values, expected {n_points} points x {sum(widths)}")
    table = values.reshape(n_points, sum(widths))
    starts = np.cumsum([0, *widths[:-1]])
    return {name: table[:, start] for name, start in zip(dtype.names or (), starts, strict=True)}


def pcd_from_bytes(data: bytes, path: str | Path) -> Cloud:
    """Parse a PCD v0.7 file (DATA ascii or binary) into points (N, 3) float32 and intensity (N,) or None."""
    lines, body = _split_header(data, b"DATA", path)
    header = _pcd_header(lines, path)
    dtype, n_points, encoding = _pcd_dtype(header, path), _pcd_point_count(header, path), header["DATA"][0]
    if encoding == "ascii":
        return _cloud_from_columns(_pcd_ascii_columns(data[body:], dtype, n_points, path), path)
    if encoding == "binary_compressed":
        raise ArchiveError(f"{path}: PCD DATA binary_compressed is not supported; re-save it as binary or ascii")
    if encoding != "binary":
        raise ArchiveError(f"{path}: unknown PCD DATA {encoding!r}; valid: ascii, binary")
    if len(data) < body + n_points * dtype.itemsize:
        raise ArchiveError(f"{path}: truncated; {n_points} points need {n_points * dtype.itemsize} bytes of data")
    table = np.frombuffer(data, dtype=dtype, count=n_points, offset=body)
    return _cloud_from_columns({name: table[name] for name in dtype.names or ()}, path)


def read_pcd(path: str | Path) -> Cloud:
    """Read a PCD v0.7 point cloud: x, y, z and, when present, ``intensity``."""
    return pcd_from_bytes(read_bytes(path), path)


def _cloud_from_columns(columns: dict[str, np.ndarray], path: str | Path) -> Cloud:
    missing = [axis for axis in "xyz" if axis not in columns or columns[axis].ndim != 1]
    if missing:
        raise ArchiveError(f"{path}: no scalar field {', '.join(missing)} (fields: {', '.join(columns)})")
    points = np.stack([columns[axis] for axis in "xyz"], axis=1).astype(np.float32)
    name = next((n for n in INTENSITY_FIELDS if n in columns and columns[n].ndim == 1), None)
    return points, None if name is None else columns[name].astype(np.float32)


def _header_int(word: str, where: str, path: str | Path) -> int:
    if not word.isdigit():
        raise ArchiveError(f"{path}: header {where!r} needs a non-negative integer, got {word!r}")
    return int(word)


def _parse_floats(text: str, path: str | Path) -> np.ndarray:
    try:
        return np.array(text.split(), dtype=np.float64)
    except ValueError as e:
        raise ArchiveError(f"{path}: non-numeric value ({e})") from None


# --- poses, timestamps, calibration -------------------------------------------------------------------


def _numeric_rows(path: str | Path, n_columns: int, hints: dict[int, str] | None = None) -> np.ndarray:
    """Whitespace-separated numbers, ``n_columns`` per non-blank, non-# line -> (N, n_columns) float64.

    ``hints``: for a line of another count of numbers, what that count suggests (said after the error).
    """
    rows, _ = _numbered_rows(path, n_columns, hints)
    return rows


def _numbered_rows(
    path: str | Path, n_columns: int, hints: dict[int, str] | None = None
) -> tuple[np.ndarray, list[int]]:
    """``_numeric_rows`` and the 1-based file line of each row."""
    rows, line_numbers = [], []
    for line_no, line in enumerate(read_text(path).splitlines(), start=1):
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        if len(words) != n_columns:
            hint = (hints or {}).get(len(words))
            raise ArchiveError(
                f"{path}: line {line_no} has {len(words)} numbers, expected {n_columns}" + (f"; {hint}" if hint else "")
            )
        rows.append(_parse_floats(line, f"{path}: line {line_no}"))
        line_numbers.append(line_no)
    return np.array(rows, dtype=np.float64).reshape(-1, n_columns), line_numbers


def pose_matrices(rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations and (N, 3) translations -> (N, 4, 4) float64 rigid transforms."""
    T = np.tile(np.eye(4), (len(rotations), 1, 1))
    T[:, :3, :3] = rotations
    T[:, :3, 3] = translations
    return T


def rotations_from_quaternions(q_wxyz: np.ndarray, path: str | Path) -> np.ndarray:
    """(N, 4) Hamilton quaternions (w, x, y, z), normalised here -> (N, 3, 3) rotation matrices."""
    q_wxyz = np.asarray(q_wxyz, dtype=np.float64).reshape(-1, 4)
    if len(q_wxyz) == 0:
        return np.zeros((0, 3, 3))
    norms = np.linalg.norm(q_wxyz, axis=1)
    if not np.all(np.isfinite(norms) & (norms > 1e-12)):
        bad = int(np.argmin(np.where(np.isfinite(norms), norms, -1.0)))
        raise ArchiveError(f"{path}: quaternion {bad} ({q_wxyz[bad].tolist()}) has zero or non-finite norm")
    return Rotation.from_quat(q_wxyz, scalar_first=True).as_matrix()


TUM_HINT = "a TUM trajectory has 8 (timestamp tx ty tz qx qy qz qw): read it with poses_format tum (--poses-format tum)"
KITTI_HINT = "a KITTI pose line has 12 (row-major 3x4): read it with poses_format kitti (--poses-format kitti)"


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI pose file: one row-major 3x4 matrix (12 numbers) per line -> (N, 4, 4) float64.

    A row whose 3x3 part is not a rotation (R R^T off I by more than 1e-3, or a reflection) is refused,
    naming its line.
    """
    rows, line_numbers = _numbered_rows(path, 12, {8: TUM_HINT})
    matrices = rows.reshape(-1, 3, 4)
    R = matrices[:, :, :3]
    deviation = np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).reshape(len(R), 9).max(axis=1, initial=0.0)
    determinant = np.linalg.det(R) if len(R) else np.zeros(0)
    bad = np.flatnonzero(~(deviation <= RIGID_TOLERANCE) | (determinant < 0))  # NaN deviations are bad too
    if len(bad):
        k = int(bad[0])
        raise ArchiveError(
            f"{path}: line {line_numbers[k]} is not a rigid transform (R R^T deviates from I by "
            f"{deviation[k]:.3g}, det R {determinant[k]:.3g}); a pose line is T_world_lidar, rotation then "
            "translation per row"
        )
    return pose_matrices(R, matrices[:, :, 3])


def read_tum_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory: ``timestamp tx ty tz qx qy qz qw`` per line -> timestamps (N,) float64, (N, 4, 4)."""
    rows = _numeric_rows(path, 8, {12: KITTI_HINT})
    q_wxyz = rows[:, [7, 4, 5, 6]]
    return rows[:, 0], pose_matrices(rotations_from_quaternions(q_wxyz, path), rows[:, 1:4])


def read_kitti_times(path: str | Path) -> np.ndarray:
    """KITTI ``times.txt``: one timestamp in seconds per line -> (N,) float64."""
    return _numeric_rows(path, 1)[:, 0]


def read_kitti_calib(path: str | Path) -> np.ndarray:
    """KITTI ``calib.txt`` -> T_cam0_velo (4, 4) float64, from its ``Tr:`` (or ``Tr_velo_to_cam:``) line."""
    entries: dict[str, list[str]] = {}
    for line in read_text(path).splitlines():
        name, sep, values = line.partition(":")
        if sep:
            entries[name.strip()] = values.split()
    key = next((k for k in ("Tr", "Tr_velo_to_cam") if k in entries), None)
    if key is None:
        raise ArchiveError(f"{path}: no 'Tr:' or 'Tr_velo_to_cam:' line (keys: {', '.join(entries) or 'none'})")
    if len(entries[key]) != 12:
        raise ArchiveError(f"{path}: {key} has {len(entries[key])} numbers, expected 12 (row-major 3x4)")
    rows = _parse_floats(" ".join(entries[key]), f"{path}: {key}").reshape(1, 3, 4)
    R = rows[0, :, :3]
    # a wrong Tr silently bends every pose: refuse one that is not a rotation (KITTI's are to ~1e-7)
    if np.abs(R @ R.T - np.eye(3)).max() > RIGID_TOLERANCE or np.linalg.det(R) < 0:
        raise ArchiveError(f"{path}: {key} is not a rigid transform (R R^T deviates from I by more than 1e-3)")
    return pose_matrices(rows[:, :, :3], rows[:, :, 3])[0]
