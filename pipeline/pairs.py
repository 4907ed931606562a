"""Pair protocols: evaluation pairs by distance bin (EYOC's sampler and a dense one), progressive training pairs,
and explicit pair lists."""

from __future__ import annotations

import csv
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TypeVar

import numpy as np

from pipeline.archives.base import Archive
from pipeline.geometry import relative_pose
from pipeline.metrics import DISTANCE_BINS, bin_label
from schemas.scan import ScanPair, SequenceIndex

T = TypeVar("T")
PAIR_CSV_REQUIRED = ("sequence", "source", "target")
PAIR_CSV_COLUMNS = (*PAIR_CSV_REQUIRED, "distance_m", "overlap", "T_target_source", "sampled_bin")
EYOC_START_STRIDE = 11  # EYOC's training protocol: a pair starts every 11th frame (KITTI, folders)


class PairSelectionError(ValueError):
    """A pair selection that names what is not in the archive, or that yields no pairs; says what was searched."""


def with_ground_truth(index: SequenceIndex, source: int, target: int) -> ScanPair:
    """A pair with its ground-truth relative pose and sensor distance (plain pair when there are no poses)."""
    if index.T_world_sensor is None:
        return ScanPair(index.sequence, source, target)
    T_world_source, T_world_target = index.pose_of(source), index.pose_of(target)
    distance = float(np.linalg.norm(T_world_source[:3, 3] - T_world_target[:3, 3]))
    return ScanPair(index.sequence, source, target, relative_pose(T_world_target, T_world_source), distance)


EVAL_SAMPLERS = ("eyoc", "dense")  # evaluation pair samplers, the protocol's first
EYOC_JUMP = 11  # frames EYOC's walk moves on after keeping a pair


def eyoc_evaluation_pairs(
    indices: Sequence[SequenceIndex],
    bins: Sequence[tuple[float, float]] = DISTANCE_BINS,
    keep_every: int = 3,
    seed: int = 0,
) -> list[ScanPair]:
    """EYOC's test pairs (its KITTI and nuScenes random-distance pair datasets) over drives in their order.

    Per bin [low, high) and per drive, numpy's legacy generator is seeded with ``seed`` (EYOC: 0) and a walk
    starts at the first frame: draw d ~ U[low, high), look at the next ``int(10 * high)`` frames (the start
    included), take the first one farther than d from the start and step back one frame; when that frame is on
    disk keep (start, it) and jump 11 frames, otherwise move one frame. The walk ends at the first frame number
    not on disk. Of a bin's pairs over all drives in order, every ``keep_every``-th is kept. The kept pair's
    distance is not checked: pairs below ``low`` (even a frame paired with itself) count in their bin, which
    ``sampled_bin`` records. Pairs come ordered by bin, then drive, then start frame.
    """
    pairs: list[ScanPair] = []
    for low, high in bins:
        collected: list[ScanPair] = []
        for index in indices:
            collected.extend(_eyoc_walk(index, low, high, seed))
        pairs.extend(collected[::keep_every])
    return pairs


def _eyoc_walk(index: SequenceIndex, low: float, high: float, seed: int) -> list[ScanPair]:
    """One drive's pairs of one bin by EYOC's walk (before the every-third thinning)."""
    rng = np.random.RandomState(seed)  # the legacy stream that np.random.seed(seed); np.random.rand() draws
    frames, positions = index.frames, index.positions
    row = {int(f): k for k, f in enumerate(frames)}
    window = int(10 * high)
    pairs = []
    start = int(frames[0]) if len(frames) else 0
    while start in row:
        d = low + rng.rand() * (high - low)
        k = row[start]
        end = int(np.searchsorted(frames, start + window))  # rows of frame numbers start .. start + window - 1
        beyond = np.flatnonzero(np.linalg.norm(positions[k:end] - positions[k], axis=1) > d)
        if len(beyond) == 0:
            start += 1
            continue
        target = int(frames[k + beyond[0]]) - 1
        if target in row:
            pairs.append(replace(with_ground_truth(index, start, target), sampled_bin=(low, high)))
            start += EYOC_JUMP
        else:
            start += 1
    return pairs


def dense_evaluation_pairs(
    index: SequenceIndex,
    bins: Sequence[tuple[float, float]] = DISTANCE_BINS,
    keep_every: int = 3,
    seed: int = 0,
) -> list[ScanPair]:
    """The dense evaluation pairs of one sequence, for archives too short for EYOC's walk.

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


def bin_index(pair: ScanPair, bins: Sequence[tuple[float, float]] = DISTANCE_BINS) -> int | None:
    """The bin a pair counts in: the one it was sampled for (EYOC's rule), else the one holding its distance."""
    if pair.sampled_bin is not None:
        return next((k for k, b in enumerate(bins) if tuple(b) == tuple(pair.sampled_bin)), None)
    if pair.distance_m is None:
        return None
    return next((k for k, (low, high) in enumerate(bins) if low <= pair.distance_m < high), None)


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
    start_every: int = EYOC_START_STRIDE,
    max_distance_m: float | None = None,
    intervals_count_scans: bool = False,
) -> list[ScanPair]:
    """Training pairs: a start frame every ``start_every`` frames, target = start + I with I ~ U{1..i_max}.

    I counts frame numbers (0.1 s on KITTI, one 2 Hz key frame on nuScenes), or with ``intervals_count_scans``
    the scans on disk (folder archives, whose frame ids may be any numbers). Pairs whose target frame is not
    on disk are skipped (partial downloads); pairs farther apart than ``max_distance_m`` are dropped (100 m on
    nuScenes).
    """
    if i_max < 1:
        raise ValueError(f"i_max must be >= 1, got {i_max}")
    frames = index.frames.tolist()
    present = set(frames)
    pairs = []
    for k in range(0, len(frames), start_every):
        step = int(rng.integers(1, i_max + 1))
        source = frames[k]
        target = (frames[k + step] if k + step < len(frames) else -1) if intervals_count_scans else source + step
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
                    "" if p.sampled_bin is None else bin_label(*p.sampled_bin),
                ]
            )


def read_pairs_csv(path: str | Path) -> list[ScanPair]:
    """Read a pair list: columns ``sequence,source,target`` (frame numbers), optional pose columns as written.

    Raises PairSelectionError naming the file, line and column of a bad entry.
    """
    path = Path(path)
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        missing = [c for c in PAIR_CSV_REQUIRED if c not in (reader.fieldnames or [])]
        if missing:
            raise PairSelectionError(
                f"{path}: missing column(s) {', '.join(missing)}; need {','.join(PAIR_CSV_REQUIRED)}"
            )
        pairs = []
        for line, row in enumerate(reader, start=2):
            pairs.append(_pair_from_row(path, line, row))
    return pairs


def _field(path: Path, line: int, row: dict[str, str], column: str, kind: Callable[[str], T]) -> T:
    try:
        return kind(row[column])
    except (TypeError, ValueError):
        raise PairSelectionError(f"{path}:{line}: column {column} must be a number, got {row[column]!r}") from None


def _pair_from_row(path: Path, line: int, row: dict[str, str]) -> ScanPair:
    source, target = _field(path, line, row, "source", int), _field(path, line, row, "target", int)
    distance = _field(path, line, row, "distance_m", float) if row.get("distance_m") else None
    overlap = _field(path, line, row, "overlap", float) if row.get("overlap") else None
    pose = None
    if row.get("T_target_source"):
        values = row["T_target_source"].split()
        if len(values) != 16:
            raise PairSelectionError(f"{path}:{line}: T_target_source needs 16 numbers, got {len(values)}")
        pose = np.array([float(v) for v in values]).reshape(4, 4)
    sampled_bin = _sampled_bin(path, line, row["sampled_bin"]) if row.get("sampled_bin") else None
    return ScanPair(row["sequence"].strip(), source, target, pose, distance, overlap, sampled_bin)


def _sampled_bin(path: Path, line: int, text: str) -> tuple[float, float]:
    """``[5,10)`` as written by ``bin_label`` -> (5.0, 10.0)."""
    match = re.fullmatch(r"\s*\[([^,\]]+),([^,)]+)\)\s*", text)
    try:
        if match is None:
            raise ValueError
        low, high = float(match[1]), float(match[2])
    except ValueError:
        raise PairSelectionError(f"{path}:{line}: column sampled_bin must look like [5,10), got {text!r}") from None
    return low, high


def limit_per_bin(
    pairs: Sequence[ScanPair], max_per_bin: int, bins: Sequence[tuple[float, float]] = DISTANCE_BINS
) -> list[ScanPair]:
    """At most ``max_per_bin`` pairs of each bin (``bin_index``), evenly spaced over the bin's list (quick runs).

    Pairs outside every bin are kept as they are, so that the evaluation counts them apart.
    """
    kept: list[ScanPair] = [p for p in pairs if bin_index(p, bins) is None]
    for k in range(len(bins)):
        in_bin = [p for p in pairs if bin_index(p, bins) == k]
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
    stride: int | None = None,
    sampler: str = "eyoc",
) -> list[ScanPair]:
    """Evaluation ("eval", drawn by ``sampler``: "eyoc" or "dense") or training ("train") pairs of the sequences.

    ``stride``: training pairs start every this many frames (default: the archive's, EYOC's 11 on KITTI and
    folders, 8 key frames on nuScenes).
    """
    if sampler not in EVAL_SAMPLERS:
        raise ValueError(f"unknown evaluation sampler {sampler!r}; valid: {', '.join(EVAL_SAMPLERS)}")
    rng = np.random.default_rng(seed)
    pairs: list[ScanPair] = []
    drives: list[SequenceIndex] = []  # EYOC's sampler walks every drive before it thins a bin's pairs
    for k, sequence in enumerate(sequences):
        index = archive.index(sequence)
        if protocol == "eval":
            if index.T_world_sensor is None:
                raise PairSelectionError(f"sequence {sequence} has no poses: evaluation pairs need them (give --pairs)")
            if sampler == "eyoc":
                drives.append(index)
            else:
                pairs.extend(dense_evaluation_pairs(index, seed=seed + k))
        elif protocol == "train":
            start_every = stride or archive.train_start_every
            by_scan = archive.train_intervals_count_scans
            pairs.extend(training_pairs(index, i_max, rng, start_every, archive.train_max_distance_m, by_scan))
        else:
            raise ValueError(f"unknown pair protocol {protocol!r}; valid: eval, train")
    return eyoc_evaluation_pairs(drives, seed=seed) if drives else pairs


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


def check_listed_pairs(archive: Archive, pairs: Sequence[ScanPair], where: str) -> None:
    """Refuse a pair list naming a sequence or frame the archive does not have (``where``: the list's name).

    A listed frame id is the archive's (a folder's file-stem number); one that is absent is a mistake in the
    list, not a scan that failed to read.
    """
    if not pairs:
        raise PairSelectionError(f"{where}: no pairs listed")
    sequences = set(archive.sequences())
    frames: dict[str, set[int]] = {}
    for k, pair in enumerate(pairs, start=1):
        if pair.sequence not in sequences:
            valid = ", ".join(sorted(sequences))
            raise PairSelectionError(
                f"{where}: pair {k} ({pair.pair_id}): no sequence {pair.sequence!r}; valid: {valid}"
            )
        if pair.sequence not in frames:
            frames[pair.sequence] = set(archive.index(pair.sequence).frames.tolist())
        absent = [f for f in (pair.source, pair.target) if f not in frames[pair.sequence]]
        if absent:
            present = sorted(frames[pair.sequence])
            raise PairSelectionError(
                f"{where}: pair {k} ({pair.pair_id}): no frame {absent[0]} in sequence {pair.sequence} "
                f"(frames {_span(present)})"
            )


def _span(frames: list[int]) -> str:
    """A short description of a frame list: ``0..8`` when contiguous, else the first few."""
    if frames == list(range(frames[0], frames[0] + len(frames))):
        return f"{frames[0]}..{frames[-1]}"
    head = ", ".join(map(str, frames[:6]))
    return head + (f", ... ({len(frames)} frames)" if len(frames) > 6 else "")
