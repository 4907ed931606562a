"""The scan cache: a scan's teacher-independent products (F_sem at the labeler's voxels, the saliency), once.

F_sem is frozen and a scan never changes, so ``VoxelCues`` are a function of (scan content hash, segmenter
hash, voxel size). One entry per scan, an uncompressed ``.npz`` under

    <root>/_cache.json                                             format version (``FORMAT_VERSION``)
    <root>/seg=<hash16>/voxel=<v>/<precision>/_key.json            what the key stands for (``caesar cache stats``)
    <root>/seg=<hash16>/voxel=<v>/<precision>/<aa>/<content_hash>.npz

``precision`` is how embeddings and probabilities are stored: ``float16`` (half the bytes; what it does to s_sem
is measured in ``benchmarks/bench_scan_cache.py``) or ``float32`` (exact: the labels equal those without a cache).
Entries are written whole to a temporary name and moved into place (``pipeline.objstore.write_bytes``), so two
workers filling the same entry leave one complete copy. Every read is verified (format version, key fields,
array names, shapes, dtypes, a blake2b digest of the arrays, and the voxel map against the scan's points,
``is_voxelisation``); an entry that fails any check is recomputed and replaced, never used. A cue returned on a miss
is the stored (rounded) value, so labels never depend on whether the entry was there.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import uuid
import zipfile
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from pipeline import objstore
from pipeline.labeler.dcrm import geometric_saliency
from pipeline.labeler.inputs import VoxelCues
from pipeline.segmentation.base import Segmenter
from pipeline.sparse import voxelize
from pipeline.sparse.voxelize import is_voxelisation
from schemas.scan import Scan

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
MANIFEST = "_cache.json"  # at the root: {"format": FORMAT_NAME, "format_version": FORMAT_VERSION}
KEY_FILE = "_key.json"  # in each key folder
FORMAT_NAME = "caesar.scan_cache"
ENTRY_SUFFIX = ".npz"
SEGMENTER_DIR = "seg={}"  # the first 16 hex digits of the segmenter hash
VOXEL_DIR = "voxel={:g}"  # the voxel edge in metres
Precision = Literal["float16", "float32"]
PRECISIONS: tuple[str, ...] = ("float16", "float32")
ARRAYS = ("voxel_to_point", "sem_embeddings", "sem_probabilities", "saliency")  # digest order
DEFAULT_SALIENCY_NEIGHBOURS = 48  # DcrmConfig.saliency_neighbours' default


class ScanCacheError(ValueError):
    """A cache root that cannot be used (not writable, another format); the message names the root."""


def segmenter_hash(name: str, checkpoint: str | Path | None, options: dict[str, Any] | None = None) -> str:
    """blake2b-128 of the segmenter's name, options and checkpoint file bytes (a folder: its resolved path)."""
    digest = hashlib.blake2b(digest_size=16)
    digest.update(json.dumps({"name": name, "options": options or {}}, sort_keys=True, default=str).encode())
    if checkpoint is not None:
        path = Path(checkpoint)
        if path.is_file():
            with path.open("rb") as handle:
                for block in iter(lambda: handle.read(1 << 20), b""):
                    digest.update(block)
        else:  # e.g. the precomputed segmenter's predictions folder: keyed by where it is
            digest.update(str(path.resolve()).encode())
    return digest.hexdigest()


def check_writable(root: str | Path) -> None:
    """Create ``root`` if needed, prove a file can be written there, check its format version.

    Raises ScanCacheError naming the root; a job calls this before it claims an epoch.
    """
    manifest = objstore.join(root, MANIFEST)
    try:
        if _exists(manifest):
            found = json.loads(_read_bytes(manifest))
            if found.get("format") != FORMAT_NAME or found.get("format_version") != FORMAT_VERSION:
                raise ScanCacheError(
                    f"cache root {root} holds {found}, this version writes format {FORMAT_NAME} "
                    f"version {FORMAT_VERSION}; give another cache root or empty this one"
                )
        else:
            _write_atomic(manifest, json.dumps({"format": FORMAT_NAME, "format_version": FORMAT_VERSION}).encode())
        probe = objstore.join(root, f".probe-{uuid.uuid4().hex}")
        _write_atomic(probe, b"")
        objstore.delete(probe)
    except (OSError, objstore.ObjectIOError, json.JSONDecodeError) as error:
        if isinstance(error, ScanCacheError):
            raise
        raise ScanCacheError(f"cache root {root} cannot be written: {type(error).__name__}: {error}") from None


@dataclass
class CacheCounters:
    """What a cache did; every ``cues`` call is exactly one of hit, miss (no entry) or replaced (a bad entry)."""

    hits: int = 0
    misses: int = 0
    replaced: int = 0
    bytes_written: int = 0
    bytes_read: int = 0

    def minus(self, earlier: CacheCounters) -> CacheCounters:
        """The counts since ``earlier`` (a copy taken before)."""
        return CacheCounters(**{f.name: getattr(self, f.name) - getattr(earlier, f.name) for f in fields(self)})

    def copy(self) -> CacheCounters:
        return CacheCounters(**{f.name: getattr(self, f.name) for f in fields(self)})

    @property
    def lookups(self) -> int:
        return self.hits + self.misses + self.replaced


class ScanCache:
    """``cues(scan)``: a scan's VoxelCues from its verified entry, or computed with ``segmenter``, stored, returned."""

    def __init__(
        self,
        root: str | Path,
        segmenter: Segmenter,
        segmenter_hash: str,
        voxel_size: float,
        saliency_neighbours: int = DEFAULT_SALIENCY_NEIGHBOURS,
        precision: Precision = "float16",
    ) -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        if voxel_size <= 0:
            raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
        self.root = objstore.normalize(root)
        self.segmenter, self.segmenter_hash = segmenter, segmenter_hash
        self.voxel_size, self.saliency_neighbours, self.precision = float(voxel_size), saliency_neighbours, precision
        self.key_dir = objstore.join(
            self.root, SEGMENTER_DIR.format(segmenter_hash[:16]), VOXEL_DIR.format(self.voxel_size), precision
        )
        self.counters = CacheCounters()
        self._key_written = False

    def check_writable(self) -> None:
        check_writable(self.root)

    def entry_path(self, content_hash: str) -> str:
        return objstore.join(self.key_dir, content_hash[:2], content_hash + ENTRY_SUFFIX)

    def cues(self, scan: Scan, voxel_to_point: np.ndarray | None = None) -> VoxelCues:
        """The scan's cues at ``voxelize(scan.points, voxel_size)``; a bad entry is logged, recomputed, replaced.

        ``voxel_to_point`` (M,) int64: that voxelisation's map, when the caller has it (the labeler's runner
        voxelises every scan for the teacher). An entry's map is then compared with it, not checked against the
        points (``is_voxelisation``, about 2 ms at KITTI size), and a miss computes at it.
        """
        if not scan.content_hash:
            raise ValueError(f"{scan.scan_id}: a scan without a content hash cannot be cached")
        path = self.entry_path(scan.content_hash)
        data = _read_bytes(path) if _exists(path) else None
        if data is not None:
            cues, problem = self._decode(data, scan, voxel_to_point)
            if cues is not None:
                self.counters.hits += 1
                self.counters.bytes_read += len(data)
                return cues
            log.warning("scan cache: replacing %s (%s): %s", path, scan.scan_id, problem)
            self.counters.replaced += 1
        else:
            self.counters.misses += 1
        if voxel_to_point is None:
            voxel_to_point = voxelize(scan.points, self.voxel_size).voxel_to_point.numpy()
        cues = self._compute(scan, voxel_to_point)
        data = self._encode(cues, scan)
        self._write_key_file()
        _write_atomic(path, data)
        self.counters.bytes_written += len(data)
        return cues

    # --- computing and the entry format ---------------------------------------------------------------------

    def _compute(self, scan: Scan, voxel_to_point: np.ndarray) -> VoxelCues:
        """F_sem and rho at the voxel representatives, rounded to the stored precision."""
        semantics = self.segmenter(scan)
        if semantics.num_points != scan.num_points:
            raise ValueError(f"segmenter output has {semantics.num_points} points, the scan {scan.num_points}")
        positions = torch.from_numpy(scan.points[voxel_to_point].astype(np.float32))
        stored = np.dtype(self.precision)
        return VoxelCues(
            voxel_to_point=voxel_to_point.astype(np.int64),
            sem_embeddings=semantics.embeddings[voxel_to_point].astype(stored).astype(np.float32),
            sem_probabilities=semantics.probabilities()[voxel_to_point].astype(stored).astype(np.float32),
            saliency=geometric_saliency(positions, self.saliency_neighbours).numpy(),
            saliency_neighbours=self.saliency_neighbours,
        )

    def _meta(self, scan: Scan) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION,
            "content_hash": scan.content_hash,
            "segmenter_hash": self.segmenter_hash,
            "voxel_size": self.voxel_size,
            "saliency_neighbours": self.saliency_neighbours,
            "precision": self.precision,
            "num_points": scan.num_points,
        }

    def _stored_arrays(self, cues: VoxelCues) -> dict[str, np.ndarray]:
        stored = np.dtype(self.precision)
        return {
            "voxel_to_point": cues.voxel_to_point.astype(np.int32),
            "sem_embeddings": cues.sem_embeddings.astype(stored),
            "sem_probabilities": cues.sem_probabilities.astype(stored),
            "saliency": cues.saliency.astype(np.float32),
        }

    def _encode(self, cues: VoxelCues, scan: Scan) -> bytes:
        arrays = self._stored_arrays(cues)
        meta = self._meta(scan) | {"digest": _digest(arrays)}
        buffer = io.BytesIO()
        np.savez(buffer, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)  # type: ignore[arg-type]
        return buffer.getvalue()

    def _decode(self, data: bytes, scan: Scan, voxelisation: np.ndarray | None = None) -> tuple[VoxelCues | None, str]:
        """(cues, "") when the entry passes every check, else (None, what failed); ``voxelisation``: the scan's
        voxel map when known (see ``cues``)."""
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as entry:
                if set(entry.files) != {"meta", *ARRAYS}:
                    return None, f"arrays {sorted(entry.files)}, expected {sorted(['meta', *ARRAYS])}"
                meta = json.loads(entry["meta"].tobytes())
                arrays = {name: entry[name] for name in ARRAYS}
        except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError, UnicodeDecodeError) as error:
            return None, f"unreadable: {type(error).__name__}: {error}"
        expected = self._meta(scan)
        if not isinstance(meta, dict):
            return None, f"meta is {type(meta).__name__}, expected a JSON object"
        differing = {k: meta.get(k) for k, v in expected.items() if meta.get(k) != v}
        if differing:
            return None, f"key fields {differing}, expected {expected}"
        num_voxels = len(arrays["voxel_to_point"])
        stored = np.dtype(self.precision)
        shapes = {
            "voxel_to_point": ((num_voxels,), np.dtype(np.int32)),
            "sem_embeddings": ((num_voxels, self.segmenter.embedding_dim), stored),
            "sem_probabilities": ((num_voxels, self.segmenter.num_classes), stored),
            "saliency": ((num_voxels,), np.dtype(np.float32)),
        }
        for name, (shape, dtype) in shapes.items():
            if arrays[name].shape != shape or arrays[name].dtype != dtype:
                return None, f"{name} is {arrays[name].shape} {arrays[name].dtype}, expected {shape} {dtype}"
        if meta.get("digest") != _digest(arrays):
            return None, "digest mismatch (the arrays' bytes changed)"
        voxel_to_point = arrays["voxel_to_point"].astype(np.int64)
        if not (
            is_voxelisation(scan.points, self.voxel_size, voxel_to_point)
            if voxelisation is None
            else np.array_equal(voxel_to_point, voxelisation)
        ):
            return None, f"its voxel map is not this scan's voxelisation at {self.voxel_size} m"
        cues = VoxelCues(
            voxel_to_point=voxel_to_point,
            sem_embeddings=arrays["sem_embeddings"].astype(np.float32),
            sem_probabilities=arrays["sem_probabilities"].astype(np.float32),
            saliency=arrays["saliency"],
            saliency_neighbours=self.saliency_neighbours,
        )
        return cues, ""

    def _write_key_file(self) -> None:
        """The root's manifest (checked) and ``_key.json`` (what ``cache_stats`` reports), once per instance."""
        if self._key_written:
            return
        check_writable(self.root)
        key = {
            "format_version": FORMAT_VERSION,
            "segmenter": self.segmenter.name,
            "segmenter_hash": self.segmenter_hash,
            "embedding_dim": self.segmenter.embedding_dim,
            "num_classes": self.segmenter.num_classes,
            "voxel_size": self.voxel_size,
            "saliency_neighbours": self.saliency_neighbours,
            "precision": self.precision,
        }
        _write_atomic(objstore.join(self.key_dir, KEY_FILE), json.dumps(key, indent=1).encode())
        self._key_written = True


def _digest(arrays: dict[str, np.ndarray]) -> str:
    digest = hashlib.blake2b(digest_size=16)
    for name in ARRAYS:
        digest.update(np.ascontiguousarray(arrays[name]).tobytes())
    return digest.hexdigest()


def embeddings_at(cues: VoxelCues, raw_index: np.ndarray) -> np.ndarray | None:
    """F_sem (K, d_sem) of raw points ``raw_index`` (K,) that are voxel representatives of ``cues``.

    None when any of them is not one (e.g. indices of another voxel size): the caller runs the segmenter then.
    """
    order = np.argsort(cues.voxel_to_point, kind="stable")
    representatives = cues.voxel_to_point[order]
    if len(representatives) == 0:
        return None if len(raw_index) else cues.sem_embeddings[:0]
    slots = np.minimum(np.searchsorted(representatives, raw_index), len(representatives) - 1)
    if not np.array_equal(representatives[slots], raw_index):
        return None
    return cues.sem_embeddings[order[slots]]


# --- the cache's file IO: the object-IO layer (local paths now, bucket URIs through the same calls) -------------


def _read_bytes(path: str) -> bytes:
    return objstore.read_bytes(path)


def _write_atomic(path: str, data: bytes) -> None:
    objstore.write_bytes(path, data)  # a unique temporary beside it, fsynced, then os.replace


def _exists(path: str) -> bool:
    return objstore.exists(path)


# --- statistics ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CacheKeyStats:
    """One (segmenter, voxel size, precision) folder of a cache root."""

    folder: str  # relative to the root
    segmenter: str
    segmenter_hash: str
    voxel_size: float
    precision: str
    entries: int
    bytes: int

    @property
    def bytes_per_entry(self) -> float:
        return self.bytes / self.entries if self.entries else 0.0


def cache_stats(root: str | Path) -> list[CacheKeyStats]:
    """Entries and bytes per key folder of a local cache root (its ``_key.json``), sorted by folder."""
    base = Path(objstore.normalize(root))
    if not (base / MANIFEST).is_file():
        raise ScanCacheError(f"{root} is not a scan cache root (no {MANIFEST})")
    found = []
    for key_file in sorted(base.glob(f"seg=*/voxel=*/*/{KEY_FILE}")):
        key = json.loads(key_file.read_text())
        sizes = [e.stat().st_size for e in key_file.parent.glob(f"*/*{ENTRY_SUFFIX}")]
        found.append(
            CacheKeyStats(
                folder=key_file.parent.relative_to(base).as_posix(),
                segmenter=str(key.get("segmenter", "?")),
                segmenter_hash=str(key.get("segmenter_hash", "?")),
                voxel_size=float(key.get("voxel_size", float("nan"))),
                precision=str(key.get("precision", "?")),
                entries=len(sizes),
                bytes=sum(sizes),
            )
        )
    return found


@dataclass(frozen=True)
class PruneResult:
    removed: int  # entries deleted
    bytes_removed: int
    bytes_left: int  # entry bytes under the root afterwards


def prune_cache(root: str | Path, max_bytes: int) -> PruneResult:
    """Bring a local cache root's entries (every key folder) under ``max_bytes``, least recently used first.

    An entry's last use is the later of its access and modification times (Linux's default ``relatime`` updates
    the access time on the first read after a write and then at most once a day, so the order is by day of
    last use). Removing an entry is always safe: the next lookup of that scan computes it again.
    """
    if max_bytes < 0:
        raise ValueError(f"max_bytes must be >= 0, got {max_bytes}")
    base = Path(objstore.normalize(root))
    if not (base / MANIFEST).is_file():
        raise ScanCacheError(f"{root} is not a scan cache root (no {MANIFEST})")
    entries = []
    for path in base.glob(f"seg=*/voxel=*/*/*/*{ENTRY_SUFFIX}"):
        try:
            stat = path.stat()
        except FileNotFoundError:  # removed meanwhile (another prune, a replaced entry)
            continue
        entries.append((max(stat.st_atime, stat.st_mtime), stat.st_size, path))
    total = sum(size for _, size, _ in entries)
    removed = freed = 0
    for _, size, path in sorted(entries, key=lambda e: (e[0], str(e[2]))):
        if total - freed <= max_bytes:
            break
        path.unlink(missing_ok=True)
        removed, freed = removed + 1, freed + size
    return PruneResult(removed, freed, total - freed)


__all__ = [
    "FORMAT_VERSION",
    "CacheCounters",
    "CacheKeyStats",
    "PruneResult",
    "ScanCache",
    "ScanCacheError",
    "cache_stats",
    "check_writable",
    "embeddings_at",
    "prune_cache",
    "segmenter_hash",
]
