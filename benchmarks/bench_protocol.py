"""FPFH + RANSAC under the evaluation protocol as EYOC's code runs it, beside the dense sampler, and what RANSAC's
full 4,000,000 iterations cost per pair.

On the test split of a synthetic archive in both layouts (KITTI-like: HDL-64E at 10 Hz; nuScenes-like: HDL-32E
at its 2 Hz key frames), the same FPFH features are registered under three settings:

- ``eyoc``: EYOC's test pairs (``pipeline.pairs.eyoc_evaluation_pairs``), RANSAC with every iteration
  (confidence 1.0, the protocol's stop);
- ``dense``: the dense sampler's pairs, RANSAC with every iteration;
- ``dense, early stop``: the dense sampler's pairs, RANSAC stopping at confidence 0.999 (the settings the loop's
  table is measured with).

RANSAC runs ``--iterations`` iterations (the protocol's 4,000,000 where the machine affords it; a smaller budget
is the same for every row and the result file records it) and each bin keeps at most ``--pairs-per-bin`` pairs,
evenly spaced over its list. EYOC's pairs count in the bin they were drawn for, also those whose distance lies
below it ("off bin"). The means come both ways: over the successful pairs, and EYOC's (RRE over the pairs with
RRE < 5 deg, RTE over those with RTE < 2 m). A second table counts each sampler's pairs per bin before the
per-bin cap and how many of them the other sampler also draws.

Cost: ``--cost-pairs`` pairs of the KITTI-like EYOC set (the first pairs of [5,10) and [20,30)) are registered
with the full 4,000,000 iterations at confidence 1.0 and with the early stop at 0.999, alternately in one process:
the seconds of RANSAC alone per pair and their ratio (a loaded machine slows both alike).

The archive (the test split as KITTI's 08, 09, 10 with the protocol's walk in mind; sequence 00 is the training
split that ``benchmarks/bench_pair_schedule.py`` reads):

    .venv/bin/caesar synth --out runs/protocol/synth --sequences 00:train:300,08:test:400,09:test:300,10:test:300
    .venv/bin/python benchmarks/bench_protocol.py --root runs/protocol/synth [--iterations 200000] [--pairs-per-bin 8]
"""

from __future__ import annotations

import argparse
import hashlib
import time
from pathlib import Path
from typing import Any

from results import ResultFile, add_json_argument  # benchmarks/ is on sys.path when a script runs from there

FULL_ITERATIONS = 4_000_000
LAYOUTS = ("kitti", "nuscenes")


class CachedFeatures:
    """FPFH of each scan once, shared by every row (keyed by the points' bytes)."""

    def __init__(self) -> None:
        from pipeline.registration import Fpfh

        self.fpfh = Fpfh()
        self.cache: dict[bytes, Any] = {}

    def __call__(self, points: Any) -> Any:
        key = hashlib.blake2b(points.tobytes(), digest_size=16).digest()
        if key not in self.cache:
            self.cache[key] = self.fpfh(points)
        return self.cache[key]


def recall_row(layout: str, setting: str, summary: Any) -> dict[str, Any]:
    def pct(x: float | None) -> float | None:
        return None if x is None else round(100 * x, 1)

    def num(x: float | None, digits: int) -> float | None:
        return None if x is None else round(x, digits)

    row: dict[str, Any] = {"layout": layout, "setting": setting, "pairs": summary.n_pairs, "mRR": pct(summary.mrr)}
    for b in summary.per_bin:
        row[f"{b.label} RR (n)"] = f"{'-' if b.rr is None else f'{100 * b.rr:.1f}'} ({b.n_pairs})"
    row["off bin"] = summary.n_off_bin
    row["mean RRE deg (successes)"] = num(summary.mean_rre_deg, 2)
    row["mean RTE m (successes)"] = num(summary.mean_rte_m, 3)
    row["EYOC's mean RRE deg"] = num(summary.eyoc_mean_rre_deg, 2)
    row["EYOC's mean RTE m"] = num(summary.eyoc_mean_rte_m, 3)
    return row


def count_rows(layout: str, drawn: dict[str, list[Any]]) -> list[dict[str, Any]]:
    """Pairs per bin of each sampler before the cap, and how many the other sampler draws too."""
    from pipeline.metrics import DISTANCE_BINS, bin_label
    from pipeline.pairs import bin_index

    rows = []
    for sampler, other in (("eyoc", "dense"), ("dense", "eyoc")):
        theirs = {p.pair_id for p in drawn[other]}
        row: dict[str, Any] = {"layout": layout, "sampler": sampler, "pairs": len(drawn[sampler])}
        for k, (low, high) in enumerate(DISTANCE_BINS):
            row[bin_label(low, high)] = sum(bin_index(p) == k for p in drawn[sampler])
        row["below their bin"] = sum(p.distance_m < p.sampled_bin[0] for p in drawn[sampler] if p.sampled_bin)
        row[f"also drawn by {other}"] = sum(p.pair_id in theirs for p in drawn[sampler])
        rows.append(row)
    return rows


def measure_cost(archive: Any, pairs: list[Any], features: CachedFeatures) -> list[dict[str, Any]]:
    """RANSAC alone with the full 4 M iterations (confidence 1.0) and with the early stop, alternately."""
    from pipeline.metrics import is_success, pose_errors
    from pipeline.registration import Ransac, RansacConfig

    rows = []
    for pair in pairs:
        source = features(archive.load(pair.sequence, pair.source).points)
        target = features(archive.load(pair.sequence, pair.target).points)
        row: dict[str, Any] = {"pair": pair.pair_id, "distance m": round(pair.distance_m, 1)}
        for name, confidence in (("every iteration", 1.0), ("early stop 0.999", 0.999)):
            start = time.perf_counter()
            result = Ransac(RansacConfig(max_iterations=FULL_ITERATIONS, confidence=confidence))(source, target, 0)
            row[f"{name} s"] = round(time.perf_counter() - start, 1)
            row[f"{name} success"] = is_success(*pose_errors(result.T_target_source, pair.T_target_source))
        row["ratio"] = round(row["every iteration s"] / max(row["early stop 0.999 s"], 1e-3), 1)
        rows.append(row)
        print(row, flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, required=True, help="caesar synth output (kitti/ and nuscenes/)")
    parser.add_argument("--iterations", type=int, default=200_000, help="RANSAC iterations of the recall rows")
    parser.add_argument("--pairs-per-bin", type=int, default=8, help="at most this many pairs per bin and row")
    parser.add_argument("--cost-pairs", type=int, default=2, choices=(0, 1, 2), help="pairs timed at 4 M iterations")
    add_json_argument(parser, "bench_protocol")
    args = parser.parse_args()
    result = ResultFile.start("bench_protocol", vars(args))

    from pipeline.archives import open_archive
    from pipeline.evaluate import EvalConfig, format_recall_table, protocol_line, run_evaluation
    from pipeline.pairs import limit_per_bin, pairs_of_archive
    from pipeline.registration import RansacConfig

    features = CachedFeatures()
    recall, counts, cost = [], [], []
    for layout in LAYOUTS:
        archive = open_archive(layout, args.root / layout)
        test = archive.sequences("test")
        drawn = {s: pairs_of_archive(archive, test, "eval", sampler=s) for s in ("eyoc", "dense")}
        counts.extend(count_rows(layout, drawn))
        for setting, sampler, confidence in (
            ("eyoc", "eyoc", 1.0),
            ("dense", "dense", 1.0),
            ("dense, early stop", "dense", 0.999),
        ):
            config = EvalConfig(
                sampler=sampler,
                ransac=RansacConfig(max_iterations=args.iterations, confidence=confidence),
                max_pairs_per_bin=args.pairs_per_bin,
            )
            start = time.perf_counter()
            report = run_evaluation(archive, drawn[sampler], config, progress=False, extractor=features)
            title = f"\n{layout} test split ({', '.join(test)}), {protocol_line(config)}"
            print(format_recall_table(report.summary, title), f"\n[{time.perf_counter() - start:.0f} s]", flush=True)
            recall.append(recall_row(layout, setting, report.summary))
        if layout == "kitti" and args.cost_pairs:
            eyoc = limit_per_bin(drawn["eyoc"], 1)
            cost = measure_cost(
                archive, [p for p in eyoc if p.sampled_bin in ((5, 10), (20, 30))][: args.cost_pairs], features
            )
    result.write({"recall": recall, "pairs": counts, "cost_4m": cost}, args.json)


if __name__ == "__main__":
    main()
