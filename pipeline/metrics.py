"""Registration metrics of the EYOC / CAESAR protocol (Table 1) and correspondence diagnostics."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pipeline.geometry import transform_points

# Distance bins [low, high) in metres between the two LiDAR positions.
DISTANCE_BINS: tuple[tuple[float, float], ...] = ((5, 10), (10, 20), (20, 30), (30, 40), (40, 50))
RRE_MAX_DEG = 5.0
RTE_MAX_M = 2.0


@dataclass(frozen=True)
class RecallIntervals:
    """Bootstrap percentile intervals (low, high) of the rows' recalls on the same pairs; None for an empty bin."""

    mrr: tuple[tuple[float, float], ...]  # per row
    per_bin: tuple[tuple[tuple[float, float] | None, ...], ...]  # per row, per bin
    mrr_difference: tuple[tuple[float, float], ...]  # per row: mRR(row) - mRR(row 0), paired over the pairs


def bootstrap_recall(
    distances_m: Sequence[float],
    success: np.ndarray,
    bins: Sequence[tuple[float, float]] = DISTANCE_BINS,
    resamples: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> RecallIntervals:
    """Stratified bootstrap over pairs of RR per bin and mRR for several rows evaluated on the same pairs.

    success (R, N) bool: row r's outcome on pair n. Each resample draws, within every bin, as many pairs as the
    bin holds, with replacement, the same draw for every row, so the difference to row 0 is paired. mRR averages
    the non-empty bins, as ``summarize`` does.
    """
    outcome = np.asarray(success, dtype=np.float64)
    d = np.asarray(distances_m, dtype=np.float64)
    if outcome.ndim != 2 or outcome.shape[1] != len(d):
        raise ValueError(f"success must be (rows, {len(d)} pairs), got {outcome.shape}")
    rng = np.random.default_rng(seed)
    tails = (100 * (1 - level) / 2, 100 * (1 + level) / 2)
    bin_draws: list[np.ndarray | None] = []  # (R, resamples) RR of each bin's resamples
    for low, high in bins:
        members = np.flatnonzero((d >= low) & (d < high))
        if len(members) == 0:
            bin_draws.append(None)
            continue
        draw = members[rng.integers(0, len(members), size=(resamples, len(members)))]
        bin_draws.append(outcome[:, draw].mean(axis=2))
    filled = [draws for draws in bin_draws if draws is not None]
    if not filled:
        raise ValueError("no pair falls in any bin")
    mrr = np.mean(filled, axis=0)  # (R, resamples)

    def interval(values: np.ndarray) -> tuple[float, float]:
        low, high = np.percentile(values, tails)
        return float(low), float(high)

    return RecallIntervals(
        mrr=tuple(interval(row) for row in mrr),
        per_bin=tuple(
            tuple(None if draws is None else interval(draws[r]) for draws in bin_draws) for r in range(len(outcome))
        ),
        mrr_difference=tuple(interval(row - mrr[0]) for row in mrr),
    )


def rre_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Relative rotation error arccos((trace(R_est^T R_gt) - 1) / 2) in degrees."""
    cos = (np.trace(R_est.T @ R_gt) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def rte_m(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Relative translation error ||t_est - t_gt|| in metres."""
    return float(np.linalg.norm(np.asarray(t_est) - np.asarray(t_gt)))


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(RRE deg, RTE m) of an estimated 4x4 pose against the ground truth."""
    return rre_deg(T_est[:3, :3], T_gt[:3, :3]), rte_m(T_est[:3, 3], T_gt[:3, 3])


def is_success(rre: float, rte: float, rre_max_deg: float = RRE_MAX_DEG, rte_max_m: float = RTE_MAX_M) -> bool:
    """A pair succeeds when RRE < 5 deg and RTE < 2 m."""
    return bool(rre < rre_max_deg and rte < rte_max_m)


def bin_label(low: float, high: float) -> str:
    return f"[{low:g},{high:g})"


def bin_of(distance_m: float, bins: Sequence[tuple[float, float]] = DISTANCE_BINS) -> str | None:
    """The label of the bin holding a distance, or None outside every bin."""
    for low, high in bins:
        if low <= distance_m < high:
            return bin_label(low, high)
    return None


@dataclass(frozen=True)
class BinRecall:
    label: str
    n_pairs: int
    rr: float | None  # success rate in [0, 1]; None for an empty bin


@dataclass(frozen=True)
class RecallSummary:
    n_pairs: int  # pairs in a bin: those the recalls and the means are over
    rr: float | None  # success rate over the pairs in a bin
    mrr: float | None  # mean of RR over the non-empty bins
    per_bin: tuple[BinRecall, ...]
    mean_rre_deg: float | None  # over successful pairs only
    mean_rte_m: float | None  # over successful pairs only
    empty_bins: tuple[str, ...]  # bins without pairs, left out of mRR
    eyoc_mean_rre_deg: float | None = None  # EYOC's: over the pairs with RRE < 5 deg, successful or not
    eyoc_mean_rte_m: float | None = None  # EYOC's: over the pairs with RTE < 2 m, successful or not
    n_outside_bins: int = 0  # pairs in no bin, left out of every figure above
    n_off_bin: int = 0  # pairs counted in the bin they were sampled for although their distance lies outside it


def summarize(
    distances_m: Sequence[float],
    success: Sequence[bool],
    rre: Sequence[float],
    rte: Sequence[float],
    bins: Sequence[tuple[float, float]] = DISTANCE_BINS,
    assigned: Sequence[int | None] | None = None,
) -> RecallSummary:
    """RR per bin, mRR and the mean errors both ways, over the pairs that fall in a bin.

    A pair's bin is ``assigned[n]`` (an index into ``bins``, or None for no bin; EYOC's pairs count in the bin
    they were sampled for) or, without ``assigned``, the bin holding its distance. Pairs in no bin are counted
    in ``n_outside_bins`` and left out of every figure. mRR averages the bins that hold pairs; an empty bin is
    listed in ``empty_bins`` rather than counted as 0. The means come both ways: over the successful pairs, and
    as EYOC's test script averages them, RTE over the pairs with RTE < 2 m and RRE over those with RRE < 5 deg.
    """
    d = np.asarray(distances_m, dtype=np.float64)
    if assigned is None:
        assigned = [next((k for k, (low, high) in enumerate(bins) if low <= x < high), None) for x in d]
    member = np.array([-1 if k is None else k for k in assigned], dtype=np.int64)
    binned = member >= 0
    ok = np.asarray(success, dtype=bool)[binned]
    rre_in = np.asarray(rre, dtype=np.float64)[binned]
    rte_in = np.asarray(rte, dtype=np.float64)[binned]
    member, d_in = member[binned], d[binned]
    per_bin = []
    off_bin = 0
    for k, (low, high) in enumerate(bins):
        in_bin = member == k
        n = int(in_bin.sum())
        off_bin += int(np.sum(in_bin & ((d_in < low) | (d_in >= high))))
        per_bin.append(BinRecall(bin_label(low, high), n, float(ok[in_bin].mean()) if n else None))
    filled = [b.rr for b in per_bin if b.rr is not None]
    near_rre = rre_in[rre_in < RRE_MAX_DEG]
    near_rte = rte_in[rte_in < RTE_MAX_M]
    return RecallSummary(
        n_pairs=len(ok),
        rr=float(ok.mean()) if len(ok) else None,
        mrr=float(np.mean(filled)) if filled else None,
        per_bin=tuple(per_bin),
        mean_rre_deg=_mean(rre_in[ok]),
        mean_rte_m=_mean(rte_in[ok]),
        empty_bins=tuple(b.label for b in per_bin if b.rr is None),
        eyoc_mean_rre_deg=_mean(near_rre),
        eyoc_mean_rte_m=_mean(near_rte),
        n_outside_bins=int(np.sum(~binned)),
        n_off_bin=off_bin,
    )


def _mean(values: np.ndarray) -> float | None:
    return float(values.mean()) if len(values) else None


def inlier_ratio(
    points_src: np.ndarray,
    points_tgt: np.ndarray,
    idx_src: np.ndarray,
    idx_tgt: np.ndarray,
    T_target_source: np.ndarray,
    threshold_m: float = 0.6,
) -> float:
    """Fraction of correspondences (idx_src[i], idx_tgt[i]) closer than ``threshold_m`` under the pose.

    0.6 m is the KITTI inlier threshold of SC2-PCR and the usual outdoor choice. An empty set has ratio 0.
    """
    if len(idx_src) != len(idx_tgt):
        raise ValueError(f"idx_src has {len(idx_src)} entries but idx_tgt has {len(idx_tgt)}")
    if len(idx_src) == 0:
        return 0.0
    residual = transform_points(T_target_source, points_src[idx_src].astype(np.float64)) - points_tgt[idx_tgt]
    return float(np.mean(np.linalg.norm(residual, axis=1) < threshold_m))


def feature_match_recall(
    points_src: np.ndarray,
    points_tgt: np.ndarray,
    feats_src: np.ndarray,
    feats_tgt: np.ndarray,
    T_target_source: np.ndarray,
    ks: Sequence[int] = (1, 5),
    tau_m: float = 0.3,
    max_points: int | None = None,
    seed: int = 0,
) -> dict[int, float]:
    """rho_K: share of overlapping source points whose true match is among their K feature-space neighbours.

    The overlap region holds the source points with a target point within ``tau_m`` under the ground truth;
    for each, a hit means one of its K nearest target features lies within ``tau_m`` of the transformed point
    (the paper's supplement, eq. rho_K). Features are compared by Euclidean distance. ``max_points`` estimates
    rho_K on that many random overlapping source points (seeded), for quick monitoring.
    """
    src_in_tgt = transform_points(T_target_source, points_src.astype(np.float64))
    tree = cKDTree(points_tgt)
    near, _ = tree.query(src_in_tgt, k=1, distance_upper_bound=tau_m)
    overlap = np.flatnonzero(np.isfinite(near))
    if max_points is not None and len(overlap) > max_points:
        overlap = np.sort(np.random.default_rng(seed).choice(overlap, max_points, replace=False))
    if len(overlap) == 0:
        return {k: 0.0 for k in ks}
    k_max = max(ks)
    if len(feats_tgt) < k_max:
        raise ValueError(f"top-{k_max} recall needs at least {k_max} target features, got {len(feats_tgt)}")
    f_src = feats_src[overlap].astype(np.float64)
    f_tgt = feats_tgt.astype(np.float64)
    # squared feature distances, chunked over source points
    topk = np.empty((len(overlap), k_max), dtype=np.int64)
    for start in range(0, len(overlap), 4096):
        chunk = f_src[start : start + 4096]
        d2 = (chunk**2).sum(1, keepdims=True) - 2 * chunk @ f_tgt.T + (f_tgt**2).sum(1)[None]
        part = np.argpartition(d2, kth=k_max - 1, axis=1)[:, :k_max]
        order = np.take_along_axis(d2, part, axis=1).argsort(axis=1)
        topk[start : start + 4096] = np.take_along_axis(part, order, axis=1)
    dist = np.linalg.norm(points_tgt[topk].astype(np.float64) - src_in_tgt[overlap][:, None, :], axis=2)
    hit = dist < tau_m
    return {k: float(hit[:, :k].any(axis=1).mean()) for k in ks}
