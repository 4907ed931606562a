"""Label stores as the service sees them: paths confined to the store roots, listings, and epoch statistics.

Statistics are DuckDB aggregates over the ``pairs`` view of ``workers.store`` (only manifest-listed files, so a
half-written epoch is never counted). They are cached per (store, epoch, manifest) since a committed epoch's
files never change.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

# from 0 m, so training pairs (I_max 1-30 frames: mostly under 5 m at I_max 1) fall in a bin; the evaluation
# protocol's bins from 5 m up; pairs of 50 m and more (or without a distance) are "out_of_range"
DISTANCE_BINS: tuple[tuple[float, float], ...] = ((0, 5), (5, 10), (10, 20), (20, 30), (30, 40), (40, 50))
OUT_OF_RANGE = "out_of_range"
QUANTILES: tuple[float, ...] = (0.05, 0.25, 0.5, 0.75, 0.95)
QUANTILE_COLUMNS = ("gt_inlier_ratio", "ar_before", "ar_after", "n_labels", "confidence")  # over ok pairs
LOW_CONFIDENCE = 0.5  # ok pairs below this label confidence are counted per distance bin
_LIST_DEPTH = 3  # how deep under a store root GET /stores looks for stores

log = logging.getLogger(__name__)


class PathNotAllowed(ValueError):
    """A path outside the configured roots (``..`` or a symlink that escapes), or one that does not exist."""


class StoreNotFound(LookupError):
    """No store of that name, or no such epoch in it."""


def resolve_under(roots: Sequence[Path], value: str, *, must_exist: bool, what: str) -> Path:
    """``value`` resolved (symlinks followed) and checked to lie under one of ``roots``.

    A relative ``value`` is taken relative to each root in turn (the first root that has it, else the first
    root). Raises PathNotAllowed with a message that names ``value`` and the reason only: the resolved path and
    the roots are the server's own and go to its log.
    """
    if "\x00" in value:
        raise PathNotAllowed(f"{what} contains a NUL byte")
    if "://" in value:
        raise PathNotAllowed(f"{what} {value!r}: only local paths under the configured roots are served")
    try:
        given = Path(value).expanduser()
        candidates = [given] if given.is_absolute() else [root / given for root in roots]
        chosen = next((c for c in candidates if c.exists()), candidates[0])
        resolved = chosen.resolve(strict=False)
        exists = resolved.exists()
    except (OSError, RuntimeError) as error:  # ~user of no such user, symlink loops, names too long
        log.info("refused %s %r: cannot be resolved: %s", what, value, error)
        raise PathNotAllowed(
            f"{what} {value!r} cannot be resolved (a symlink loop, an unknown ~user or a name too long)"
        ) from None
    if not any(resolved == root or resolved.is_relative_to(root) for root in roots):
        log.info("refused %s %r: resolves to %s, outside the roots %s", what, value, resolved, [str(r) for r in roots])
        raise PathNotAllowed(f"{what} {value!r} is outside the folders this service serves")
    if must_exist and not exists:
        log.info("refused %s %r: %s does not exist", what, value, resolved)
        raise PathNotAllowed(f"{what} {value!r} does not exist")
    return resolved


def public_message(message: str, path: Path | str, name: str) -> str:
    """``message`` with the server's path of a caller's value (``path``) written as the caller wrote it (``name``)."""
    return message.replace(str(path), name) if str(path) else message


def store_name(roots: Sequence[Path], path: Path) -> str:
    """The name of a store path in the API: its path relative to the first root that holds it."""
    for root in roots:
        if path == root or path.is_relative_to(root):
            return path.relative_to(root).as_posix() or "."
    log.info("store %s is outside the store roots %s", path, [str(r) for r in roots])
    raise PathNotAllowed("the store is outside the folders this service serves")


class StoreSummary(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    path: str
    epochs: list[int]


def _epochs(path: Path) -> list[int] | None:
    """The committed epochs of the store at ``path``; None when it is not a store."""
    from workers.store import open_store

    try:
        return sorted(open_store(str(path)).epochs())
    except Exception:  # not a store (or an unreadable one): leave it out of the listing
        return None


def list_stores(roots: Sequence[Path]) -> list[StoreSummary]:
    """The stores a few folders deep under each root (a store's own folders are not searched)."""
    found: dict[Path, StoreSummary] = {}
    for root in roots:
        level = [root] if root.is_dir() else []
        for _ in range(_LIST_DEPTH):
            following: list[Path] = []
            for folder in level:
                for child in _subfolders(folder):
                    if child in found:
                        continue
                    epochs = _epochs(child)
                    if epochs is None:
                        following.append(child)
                    else:
                        found[child] = StoreSummary(name=store_name(roots, child), path=str(child), epochs=epochs)
            level = following
    return sorted(found.values(), key=lambda s: s.name)


def _subfolders(folder: Path) -> list[Path]:
    try:
        return sorted(p for p in folder.iterdir() if p.is_dir() and not p.is_symlink())
    except OSError:
        return []


# -- statistics ------------------------------------------------------------------------------------------------
class BinCounts(BaseModel):
    model_config = ConfigDict(extra="forbid")
    bin: str  # "5-10", ..., "40-50", or "out_of_range"
    total: int
    by_status: dict[str, int]
    gt_inlier_ratio_median: float | None = None
    confidence_median: float | None = None  # over ok pairs; None for version-1 files (no confidence)
    low_confidence: int = 0  # ok pairs with confidence < LOW_CONFIDENCE


class FailedPair(BaseModel):
    model_config = ConfigDict(extra="forbid")
    pair_id: str
    sequence: str
    source: int
    target: int
    status: str
    error: str


class EpochStats(BaseModel):
    """``GET /stores/{name}/epochs/{E}/stats``."""

    model_config = ConfigDict(extra="forbid")
    store: str
    epoch: int
    teacher_versions: list[str]
    pairs: int
    by_status: dict[str, int]
    by_distance: list[BinCounts]
    quantile_levels: list[float] = Field(default_factory=lambda: list(QUANTILES))
    quantiles: dict[str, list[float] | None]  # column -> values at quantile_levels (None: no values, or NaN ones)
    failed_total: int
    failed_pairs: list[FailedPair]  # the first ``failed_limit`` by pair id
    failed_limit: int
    bytes: int  # the epoch's Parquet files on disk (its manifest's sum)


def _bin_case() -> str:
    cases = " ".join(f"WHEN distance_m >= {lo} AND distance_m < {hi} THEN '{lo}-{hi}'" for lo, hi in DISTANCE_BINS)
    return f"CASE {cases} ELSE '{OUT_OF_RANGE}' END"


_CACHE_SIZE = 64
_cache: OrderedDict[tuple[str, int, str], EpochStats] = OrderedDict()
_cache_lock = threading.Lock()


def epoch_stats(path: Path | str, name: str, epoch: int, failed_limit: int = 100) -> EpochStats:
    """The statistics of one committed epoch at a store path or bucket URI; StoreNotFound when the store or the
    epoch does not exist (or the bucket refuses the request: the message says why)."""
    from workers.store import StoreError, StoreNotFoundError, open_store

    try:
        store = open_store(str(path))
        epochs = store.epochs()
    except StoreNotFoundError:
        raise StoreNotFound(f"no label store {name!r}") from None
    except (StoreError, FileNotFoundError, ValueError) as error:  # a missing bucket, a denied request
        log.info("store %r (%s) cannot be opened: %s", name, path, error)
        raise StoreNotFound(f"no label store {name!r}: {public_message(str(error), path, name)}") from None
    if epoch not in epochs:
        raise StoreNotFound(f"store {name!r} has no committed epoch {epoch}; committed: {epochs}")
    key = (str(path), epoch, f"{failed_limit}:{_manifest_key(store, epoch)}")
    with _cache_lock:
        if key in _cache:
            _cache.move_to_end(key)
            return _cache[key]
    stats = _compute(store, name, epoch, failed_limit)
    with _cache_lock:
        _cache[key] = stats
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    return stats


def _manifest_key(store: Any, epoch: int) -> str:
    """What identifies an epoch's content: its manifest (re-committing an epoch changes it)."""
    manifest = store.epoch(epoch).manifest
    dump = getattr(manifest, "model_dump_json", None)
    return dump() if callable(dump) else repr(manifest)


_STATS_COLUMNS = "pair_id, sequence, source, target, status, error, teacher_version, distance_m, " + ", ".join(
    dict.fromkeys(QUANTILE_COLUMNS)
)


def _compute(store: Any, name: str, epoch: int, failed_limit: int) -> EpochStats:
    db = store.connect()
    try:
        # one scan of the epoch's files into memory (its scalar columns only); every aggregate below reads that
        db.execute(f"CREATE TEMP TABLE e AS SELECT {_STATS_COLUMNS} FROM pairs WHERE epoch = ?", [epoch])
        by_status = dict(db.execute("SELECT status, count(*) FROM e GROUP BY status").fetchall())
        teachers = [str(t) for (t,) in db.execute("SELECT DISTINCT teacher_version FROM e ORDER BY 1").fetchall()]
        rows = db.execute(f"SELECT {_bin_case()} AS bin, status, count(*) FROM e GROUP BY ALL").fetchall()
        per_bin = {
            b: rest
            for b, *rest in db.execute(
                f"SELECT {_bin_case()} AS bin, median(gt_inlier_ratio), median(confidence) FILTER (status = 'ok'), "
                f"count(*) FILTER (status = 'ok' AND confidence < {LOW_CONFIDENCE}) FROM e GROUP BY ALL"
            ).fetchall()
        }
        levels = "[" + ", ".join(str(q) for q in QUANTILES) + "]"
        quantile_sql = ", ".join(f"quantile_cont({c}, {levels})" for c in QUANTILE_COLUMNS)
        values = db.execute(f"SELECT {quantile_sql} FROM e WHERE status = 'ok'").fetchone()
        failed_total_row = db.execute("SELECT count(*) FROM e WHERE status <> 'ok'").fetchone()
        failed = db.execute(
            "SELECT pair_id, sequence, source, target, status, coalesce(error, '') FROM e WHERE status <> 'ok' "
            "ORDER BY pair_id LIMIT ?",
            [failed_limit],
        ).fetchall()
    finally:
        db.close()
    bins = [f"{lo}-{hi}" for lo, hi in DISTANCE_BINS] + [OUT_OF_RANGE]
    by_bin: dict[str, dict[str, int]] = {b: {} for b in bins}
    for bin_name, status, n in rows:
        by_bin[str(bin_name)][str(status)] = int(n)
    quantiles: dict[str, list[float] | None] = {}
    for column, value in zip(QUANTILE_COLUMNS, values or (None,) * len(QUANTILE_COLUMNS), strict=True):
        numbers = None if value is None else [float(v) for v in value]
        quantiles[column] = None if numbers is None or any(math.isnan(v) for v in numbers) else numbers
    return EpochStats(
        store=name,
        epoch=epoch,
        teacher_versions=teachers,
        pairs=sum(int(n) for n in by_status.values()),
        by_status={str(k): int(v) for k, v in by_status.items()},
        by_distance=[
            BinCounts(
                bin=b,
                total=sum(by_bin[b].values()),
                by_status=by_bin[b],
                gt_inlier_ratio_median=_number(per_bin.get(b, [None])[0]),
                confidence_median=_number(per_bin.get(b, [None, None])[1]),
                low_confidence=int(per_bin.get(b, [None, None, 0])[2] or 0),
            )
            for b in bins
        ],
        quantiles=quantiles,
        failed_total=int(failed_total_row[0]) if failed_total_row else 0,
        failed_pairs=[
            FailedPair(pair_id=str(p), sequence=str(s), source=int(a), target=int(b), status=str(st), error=str(e))
            for p, s, a, b, st, e in failed
        ],
        failed_limit=failed_limit,
        bytes=int(store.epoch(epoch).manifest.bytes),
    )


def _number(value: Any) -> float | None:
    return None if value is None else float(value)
