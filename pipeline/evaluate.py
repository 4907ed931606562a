"""The registration evaluator: register scan pairs of an archive and report RR per distance bin.

Each scan is described once (a small cache serves the pairs that share it); a pair whose scans cannot be
read becomes a row with its error instead of stopping the run.
"""

from __future__ import annotations

import json
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from tqdm import tqdm

from pipeline.archives.base import Archive, ArchiveError
from pipeline.atomic import atomic_path
from pipeline.metrics import (
    DISTANCE_BINS,
    RRE_MAX_DEG,
    RTE_MAX_M,
    RecallSummary,
    bin_label,
    is_success,
    pose_errors,
    summarize,
)
from pipeline.pairs import bin_index, limit_per_bin
from pipeline.registration import (
    Estimator,
    FeatureExtractor,
    Features,
    FpfhConfig,
    RansacConfig,
    RegistrationResult,
    make_estimator,
    make_features,
)
from schemas.scan import ScanPair


@dataclass(frozen=True)
class PairResult:
    sequence: str
    source: int
    target: int
    distance_m: float | None
    rre_deg: float | None  # None without ground truth or when the pair failed to load
    rte_m: float | None
    success: bool | None
    seconds: float  # registration time (features + estimator) for this pair
    n_inliers: int | None
    T_target_source: list[float] | None  # the estimate, 16 numbers row-major
    error: str | None = None  # why the pair could not be registered
    bin: str | None = None  # the bin the pair counts in ("[5,10)"); None outside every bin


@dataclass(frozen=True)
class EvalReport:
    pairs: tuple[PairResult, ...]
    summary: RecallSummary
    n_errors: int  # pairs left out of the summary because a scan could not be read
    config: dict[str, object]

    def to_json(self) -> dict[str, object]:
        return {
            "summary": asdict(self.summary) | {"n_errors": self.n_errors},
            "config": self.config,
            "pairs": [asdict(p) for p in self.pairs],
        }


class _FeatureCache:
    """Features of recently used scans, least recently used evicted first."""

    def __init__(self, archive: Archive, extractor: FeatureExtractor, size: int) -> None:
        self.archive, self.extractor, self.size = archive, extractor, size
        self._items: OrderedDict[tuple[str, int], tuple[Features, float]] = OrderedDict()

    def get(self, sequence: str, frame: int) -> tuple[Features, float]:
        """(features, seconds spent describing) of one scan; raises ArchiveError on bad input."""
        key = (sequence, frame)
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key][0], 0.0
        scan = self.archive.load(sequence, frame)
        start = time.perf_counter()
        features = self.extractor(scan.points)
        item = (features, time.perf_counter() - start)
        self._items[key] = item
        if len(self._items) > self.size:
            self._items.popitem(last=False)
        return item


def evaluate_pairs(
    archive: Archive,
    pairs: Sequence[ScanPair],
    extractor: FeatureExtractor,
    estimator: Estimator,
    seed: int = 0,
    bins: Sequence[tuple[float, float]] = DISTANCE_BINS,
    config: dict[str, object] | None = None,
    progress: bool = True,
    cache_size: int = 64,
) -> EvalReport:
    """Register every pair and summarise; pair k's estimator is seeded with ``seed + k``."""
    cache = _FeatureCache(archive, extractor, cache_size)
    results: dict[int, PairResult] = {}
    # visit pairs by source frame so that scans shared by nearby pairs stay cached; report in input order
    order = sorted(range(len(pairs)), key=lambda k: (pairs[k].sequence, pairs[k].source, pairs[k].target))
    members = [bin_index(pair, bins) for pair in pairs]
    for k in tqdm(order, desc="registering", unit="pair", disable=not progress):
        label = None if members[k] is None else bin_label(*bins[members[k]])
        results[k] = replace(_register(cache, estimator, pairs[k], seed + k), bin=label)
    rows = tuple(results[k] for k in range(len(pairs)))
    scored = [
        (r.distance_m, r.success, r.rre_deg, r.rte_m, members[k])
        for k, r in enumerate(rows)
        if r.distance_m is not None and r.success is not None and r.rre_deg is not None and r.rte_m is not None
    ]
    summary = summarize(
        [s[0] for s in scored],
        [s[1] for s in scored],
        [s[2] for s in scored],
        [s[3] for s in scored],
        bins,
        assigned=[s[4] for s in scored],
    )
    return EvalReport(rows, summary, len(rows) - len(scored), config or {})


def _register(cache: _FeatureCache, estimator: Estimator, pair: ScanPair, seed: int) -> PairResult:
    try:
        source, t_src = cache.get(pair.sequence, pair.source)
        target, t_tgt = cache.get(pair.sequence, pair.target)
    except ArchiveError as error:
        return PairResult(
            pair.sequence, pair.source, pair.target, pair.distance_m, None, None, None, 0.0, None, None, str(error)
        )
    estimator_error = None
    try:
        result = estimator(source, target, seed)
    except ValueError as error:  # degenerate input: the pair counts as failed, with the identity as its estimate
        result = RegistrationResult(np.eye(4), 0, 0.0)
        estimator_error = f"estimator failed: {error}"
    rre = rte = success = None
    if pair.T_target_source is not None:
        rre, rte = pose_errors(result.T_target_source, pair.T_target_source)
        success = is_success(rre, rte)
    return PairResult(
        pair.sequence,
        pair.source,
        pair.target,
        pair.distance_m,
        rre,
        rte,
        success,
        t_src + t_tgt + result.seconds,
        result.n_inliers,
        [float(v) for v in result.T_target_source.ravel()],
        estimator_error,
    )


def write_report(report: EvalReport, path: str | Path) -> None:
    """Write the report as JSON (tmp + replace, so a reader never sees half a file)."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(report.to_json(), indent=1, allow_nan=False))


def format_recall_table(summary: RecallSummary, title: str = "") -> str:
    """A plain-text table: RR per bin, mRR, the mean RRE / RTE both ways, and the pairs outside every bin."""

    def pct(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:5.1f}"

    def num(x: float | None, digits: int) -> str:
        return "-" if x is None else f"{x:.{digits}f}"

    head = " ".join(f"{b.label:>9}" for b in summary.per_bin)
    rows = " ".join(f"{pct(b.rr):>9}" for b in summary.per_bin)
    counts = " ".join(f"{b.n_pairs:>9}" for b in summary.per_bin)
    lines = [
        title,
        f"{'':>10} {'mRR':>6} {head}",
        f"{'RR %':>10} {pct(summary.mrr):>6} {rows}",
        f"{'pairs':>10} {summary.n_pairs:>6} {counts}",
        f"mean RRE {num(summary.mean_rre_deg, 2)} deg, mean RTE {num(summary.mean_rte_m, 3)} m over successful pairs",
        f"EYOC's mean RRE {num(summary.eyoc_mean_rre_deg, 2)} deg over pairs with RRE < {RRE_MAX_DEG:g} deg, "
        f"mean RTE {num(summary.eyoc_mean_rte_m, 3)} m over pairs with RTE < {RTE_MAX_M:g} m",
    ]
    if summary.n_off_bin:
        lines.append(f"{summary.n_off_bin} pair(s) lie outside the bin they were sampled for and count in it (EYOC)")
    if summary.n_outside_bins:
        lines.append(f"{summary.n_outside_bins} pair(s) outside every bin, left out of RR, mRR and the means")
    return "\n".join(line for line in lines if line)


class EvalConfig(BaseModel):
    """What `caesar eval` runs: how the pairs were chosen, features, estimator, and how many pairs."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    sampler: Literal["eyoc", "dense", "list"] = Field(
        "eyoc", description="how the pairs were chosen: EYOC's sampler, the dense one, or a given list"
    )
    features: str = Field("fpfh", description="'fpfh' or the path of an FCGF checkpoint")
    estimator: str = Field("ransac", description="estimator name (pipeline.registration.ESTIMATORS)")
    fpfh: FpfhConfig = FpfhConfig()
    ransac: RansacConfig = RansacConfig()
    max_pairs_per_bin: int | None = Field(None, ge=1, description="evenly subsample each bin (quick runs)")
    device: str = Field("cpu", description="torch device of learned features")
    seed: int = 0


def protocol_line(config: EvalConfig) -> str:
    """How the pairs were chosen and how RANSAC stops, for a table's title: every report names its sampler."""
    pairs = {"eyoc": "EYOC's test pairs", "dense": "dense sampler's pairs", "list": "listed pairs"}[config.sampler]
    if config.estimator != "ransac":
        return pairs
    ransac = config.ransac
    stop = "every iteration" if ransac.confidence == 1.0 else f"early stop at confidence {ransac.confidence:g}"
    return f"{pairs}, RANSAC {ransac.max_iterations:,} iterations ({stop})"


def run_evaluation(
    archive: Archive,
    pairs: Sequence[ScanPair],
    config: EvalConfig,
    progress: bool = True,
    extractor: FeatureExtractor | None = None,
) -> EvalReport:
    """Evaluate (optionally subsampled) pairs with the configured estimator and features (or ``extractor``)."""
    extractor = extractor or make_features(config.features, config.fpfh, config.device)
    estimator = make_estimator(config.estimator, config=config.ransac)
    if config.max_pairs_per_bin is not None:
        pairs = limit_per_bin(pairs, config.max_pairs_per_bin)
    meta = {"archive": type(archive).__name__, "root": str(archive.root)} | config.model_dump()
    return evaluate_pairs(archive, pairs, extractor, estimator, seed=config.seed, config=meta, progress=progress)
