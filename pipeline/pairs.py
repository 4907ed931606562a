"""Pair protocols: evaluation pairs by distance bin, progressive training pairs, and explicit pair lists."""

from __future__ import annotations

import csv
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TypeVar

import numpy as np

from pipeline.archives.base import Archive
from pipeline.geometry import relative_pose
from pipeline.metrics import DISTANCE_BINS
from schemas.scan import ScanPair, SequenceIndex

T = TypeVar("T")
PAIR_CSV_REQUIRED = ("sequence", "source", "target")
PAIR_CSV_COLUMNS = (*PAIR_CSV_REQUIRED, "distance_m", "overlap", "T_target_source")


def with_ground_truth(index: SequenceIndex, source: int, target: int) -> ScanPair:
    """A pair with its ground-truth relative pose and sensor distance (plain pair when there are no poses)."""
    if index.T_world_sensor is None:
        return ScanPair(index.sequence, source, target)
    T_world_source, T_world_target = index.pose_of(source), index.pose_of(target)
    distance = float(np.linalg.norm(T_world_source[:3, 3] - T_world_target[:3, 3]))
    return ScanPair(index.sequence, source, target, relative_pose(T_world_target, T_world_source), distance)


def evaluation_pairs(
    index: SequenceIndex,
    bins: Sequence[tuple[float, float]] = DISTANCE_BINS,
    keep_every: int = 3,
    seed: int = 0,
) -> list[ScanPair]:
    """The EYOC / CAESAR evaluation pairs of one sequence.

    For each bin [low, high) and each start frame i: draw d ~ U[low, high), walk forward to the last frame
    j before the sensor first moves d or more away from frame i, and keep (i, j) if its distance lies in the
    bin. Of the pairs a bin collects, every ``keep_every``-th is kept (the first, fourth, ...). Pairs come
    ordered by bin, then start frame; deterministic from ``seed``.
    """
    rng = np.random.default_rng(seed)
    positions = index.positions
    frames = index.frames
    pairs: list[ScanPair] = []
    for low, high in bins:
        collected: list[tuple[int, int]] = []
        for i in range(len(frames)):
            d = rng.uniform(low, high)
            found = _first_at_least(positions, i, d)
            if found is None:  # the sequence ends before moving d away
                continue
            j, before = found[0] - 1, found[1]  # the frame just before the first one at >= d, and its distance
            if j > i and before is not None and low <= before < high:
                collected.append((i, j))
        pairs.extend(with_ground_truth(index, int(frames[i]), int(frames[j])) for i, j in collected[::keep_every])
    return pairs


def _first_at_least(positions: np.ndarray, i: int, d: float) -> tuple[int, float | None] | None:
    """The first frame k > i at distance >= d from frame i, with the distance of frame k - 1 (None when k - 1 is
    i); None when there is none. Searched in windows that double, so a drive costs O(frames to reach d)."""
    start, window = i + 1, 64
    previous: float | None = None
    while start < len(positions):
        dist = np.linalg.norm(positions[start : start + window] - positions[i], axis=1)
        beyond = np.flatnonzero(dist >= d)
        if len(beyond):
            k = int(beyond[0])
            return start + k, float(dist[k - 1]) if k > 0 else previous
        previous = float(dist[-1])
        start, window = start + window, window * 2
    return None


def i_max_schedule(epoch: int, num_epochs: int, i_end: int) -> int:
    """Progressive training: I_max grows linearly from 1 at epoch 0 to ``i_end`` at the last epoch.

    EYOC's rule ``int(29 * epoch / (max_epoch - 1)) + 1`` is the case i_end = 30.
    """
    if not 0 <= epoch < num_epochs:
        raise ValueError(f"epoch must be in [0, {num_epochs}), got {epoch}")
    if num_epochs == 1:
        return i_end
    return int((i_end - 1) * epoch / (num_epochs - 1)) + 1


def training_pairs(
    index: SequenceIndex,
    i_max: int,
    rng: np.random.Generator,
    start_every: int = 11,
    max_distance_m: float | None = None,
) -> list[ScanPair]:
    """Training pairs: a start frame every ``start_every`` frames, target = start + I with I ~ U{1..i_max}.

    I counts frame numbers (0.1 s on KITTI, one 2 Hz key frame on nuScenes). Pairs whose target frame is
    not on disk are skipped (partial downloads); pairs farther apart than ``max_distance_m`` are dropped
    (100 m on nuScenes).
    """
    if i_max < 1:
        raise ValueError(f"i_max must be >= 1, got {i_max}")
    present = set(index.frames.tolist())
    pairs = []
    for source in index.frames[::start_every].tolist():
        target = source + int(rng.integers(1, i_max + 1))
        if target not in present:
            continue
        pair = with_ground_truth(index, source, target)
        if max_distance_m is not None and pair.distance_m is not None and pair.distance_m > max_distance_m:
            continue
        pairs.append(pair)
    return pairs


def write_pairs_csv(path: str | Path, pairs: Iterable[ScanPair]) -> None:
    """Write pairs as CSV; ``T_target_source`` is 16 space-separated numbers in row-major order."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(PAIR_CSV_COLUMNS)
        for p in pairs:
            pose = "" if p.T_target_source is None else " ".join(f"{v:.9g}" for v in p.T_target_source.ravel())
            writer.writerow(
                [
                    p.sequence,
                    p.source,
                    p.target,
                    "" if p.distance_m is None else f"{p.distance_m:.4f}",
                    "" if p.overlap is None else f"{p.overlap:.4f}",
                    pose,
                ]
            )


def read_pairs_csv(path: str | Path) -> list[ScanPair]:
    """Read a pair list: columns ``sequence,source,target`` (frame numbers), optional pose columns as written.

    Raises ValueError naming the file, line and column of a bad entry.
    """
    path = Path(path)
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in PAIR_CSV_REQUIRED if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: missing column(s) {', '.join(missing)}; need {','.join(PAIR_CSV_REQUIRED)}")
        pairs = []
        for line, row in enumerate(reader, start=2):
            pairs.append(_pair_from_row(path, line, row))
    return pairs


def _field(path: Path, line: int, row: dict[str, str], column: str, kind: Callable[[str], T]) -> T:
    try:
        return kind(row[column])
    except (TypeError, ValueError):
        raise ValueError(f"{path}:{line}: column {column} must be a number, got {row[column]!r}") from None


def _pair_from_row(path: Path, line: int, row: dict[str, str]) -> ScanPair:
    source, target = _field(path, line, row, "source", int), _field(path, line, row, "target", int)
    distance = _field(path, line, row, "distance_m", float) if row.get("distance_m") else None
    overlap = _field(path, line, row, "overlap", float) if row.get("overlap") else None
    pose = None
    if row.get("T_target_source"):
        values = row["T_target_source"].split()
        if len(values) != 16:
            raise ValueError(f"{path}:{line}: T_target_source needs 16 numbers, got {len(values)}")
        pose = np.array([float(v) for v in values]).reshape(4, 4)
    return ScanPair(row["sequence"].strip(), source, target, pose, distance, overlap)


def limit_per_bin(
    pairs: Sequence[ScanPair], max_per_bin: int, bins: Sequence[tuple[float, float]] = DISTANCE_BINS
) -> list[ScanPair]:
    """At most ``max_per_bin`` pairs of each distance bin, evenly spaced over the bin's list (quick runs)."""
    kept: list[ScanPair] = []
    for low, high in bins:
        in_bin = [p for p in pairs if p.distance_m is not None and low <= p.distance_m < high]
        if len(in_bin) > max_per_bin:
            picks = np.linspace(0, len(in_bin) - 1, max_per_bin).round().astype(int)
            in_bin = [in_bin[i] for i in picks]
        kept.extend(in_bin)
    return kept


def pairs_of_archive(
    archive: Archive,
    sequences: Sequence[str],
    protocol: str = "eval",
    seed: int = 0,
    i_max: int = 1,
) -> list[ScanPair]:
    """Evaluation ("eval") or training ("train") pairs of the given sequences of an archive."""
    rng = np.random.default_rng(seed)
    pairs: list[ScanPair] = []
    for k, sequence in enumerate(sequences):
        index = archive.index(sequence)
        if protocol == "eval":
            if index.T_world_sensor is None:
                raise ValueError(f"sequence {sequence} has no poses: evaluation pairs need them (give --pairs)")
            pairs.extend(evaluation_pairs(index, seed=seed + k))
        elif protocol == "train":
            pairs.extend(training_pairs(index, i_max, rng, archive.train_start_every, archive.train_max_distance_m))
        else:
            raise ValueError(f"unknown pair protocol {protocol!r}; valid: eval, train")
    return pairs


def attach_ground_truth(archive: Archive, pairs: Iterable[ScanPair]) -> list[ScanPair]:
    """Fill in pose and distance from the archive where a listed pair lacks them and both frames have poses.

    Pairs that reference frames absent from disk are kept as they are: reading them fails later, per pair.
    """
    indices: dict[str, tuple[SequenceIndex, set[int]]] = {}
    out = []
    for pair in pairs:
        if pair.T_target_source is None:
            if pair.sequence not in indices:
                index = archive.index(pair.sequence)
                indices[pair.sequence] = index, set(index.frames.tolist())
            index, present = indices[pair.sequence]
            if index.T_world_sensor is not None and {pair.source, pair.target} <= present:
                pair = with_ground_truth(index, pair.source, pair.target)
        out.append(pair)
    return out
