"""SC2-PCR (pipeline.labeler.sc2pcr) against today's implementation and Open3D RANSAC on one pair, CPU.

The pair: the real SemanticKITTI HDL-64E scan 000000 as source; the target is the same scan moved by a known
random rigid transform, with 2 cm noise and a random 70 % of its points (as tests/pipeline/test_registration.py
does), so the ground truth is exact. Both estimators get the same FPFH features (0.3 m voxels) and the same
protocol: N random keypoints per cloud, feature nearest neighbours source -> target without mutual filter
(N correspondences), then SC2-PCR with its KITTI defaults or Open3D RANSAC with the protocol's settings but its
stop (``--ransac-iterations`` at most, the protocol's 4,000,000, with the early stop at confidence 0.999; the
protocol itself runs every iteration, docs/concepts/evaluation-protocol.md).

"core" is ``sc2pcr`` alone on the N correspondences (no matching); "today" is the implementation before the
int8 / shared-distance rewrite and the numba kernels, kept below as ``reference_sc2pcr`` (dense cdist blocks, a
float32 SC2 product, a second distance pass for NMS, local compatibilities recomputed, inliers counted on the
(H, N) consensus mask). Both run alternately in one process, so a
loaded machine slows both alike; "today/core" is the ratio of their medians and "max |dT|" the largest
difference between their poses' entries.

Every (estimator, N) runs in a fresh process with ``--threads`` torch and OpenMP threads: "time" is the median of
``--repeats`` runs after a first (cold) run, "peak MB" the growth of the process's peak RSS
(``resource.getrusage(...).ru_maxrss``) over the cold run, i.e. what the call needed above what was already
resident (features, imports).

``--inliers S`` makes a random share S of the core's correspondences true matches (the target under the true pose,
2 cm noise), as a trained teacher's proposals are: then most of hard is set and SC2 takes its dense path.

    .venv/bin/python benchmarks/bench_sc2pcr.py [--threads 2] [--repeats 3] [--sizes 1000 4000 8000] [--no-ransac]
        [--inliers 0.5]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.labeler.sc2pcr import (
    Hypotheses,
    Sc2PcrConfig,
    Sc2PcrResult,
    _subsample,
    check_correspondences,
    consensus,
    leading_eigenvector,
    refine,
    sc2pcr,
    weighted_svd,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for the real samples
from tests.samples import SAMPLES

SCAN = SAMPLES / "semantickitti_scan" / "000000.bin"


# --- today's SC2-PCR hypotheses (before the int8 / shared-distance rewrite), the reference of the ratio --------
# Kept verbatim apart from names: dense cdist blocks of 1024 rows, a float32 copy of hard_tight for the SC2
# product, NMS by a second pass of source distances, local compatibilities recomputed from the sets' points.
_EXACT = "donot_use_mm_for_euclid_dist"


def reference_compatibility(src: torch.Tensor, tgt: torch.Tensor, d: float, chunk: int = 1024):
    src32 = (src - src.mean(dim=0)).float()
    tgt32 = (tgt - tgt.mean(dim=0)).float()
    n = len(src32)
    sc = torch.empty((n, n), dtype=torch.float32)
    hard = torch.empty((n, n), dtype=torch.bool)
    tight = torch.empty((n, n), dtype=torch.bool)
    for first in range(0, n, chunk):
        rows = slice(first, first + chunk)
        cross = torch.cdist(src32[rows], src32, compute_mode=_EXACT)
        cross.sub_(torch.cdist(tgt32[rows], tgt32, compute_mode=_EXACT)).abs_()
        torch.lt(cross, d, out=hard[rows])
        torch.lt(cross, d / 2, out=tight[rows])
        torch.mul(cross, cross, out=sc[rows])
        sc[rows].mul_(-1.0 / d**2).add_(1.0).clamp_(min=0.0)
    return sc, hard, tight


def reference_pick_seeds(src, scores, radius_m: float, max_seeds: int, chunk: int = 1024):
    src32 = (src - src.mean(dim=0)).float()
    is_max = torch.empty(len(src32), dtype=torch.bool)
    for first in range(0, len(src32), chunk):
        rows = slice(first, first + chunk)
        near = torch.cdist(src32[rows], src32, compute_mode=_EXACT) < radius_m
        beaten = near & (scores[None, :] > scores[rows, None])
        is_max[rows] = ~beaten.any(dim=1)
    return torch.argsort(scores * is_max, descending=True, stable=True)[:max_seeds]


def reference_second_order(hard, hard_tight, rows, chunk: int = 1024):
    tight = hard_tight.float()
    blocks = [(tight[rows[f : f + chunk]] @ tight) * hard[rows[f : f + chunk]] for f in range(0, len(rows), chunk)]
    return torch.cat(blocks) if blocks else tight.new_zeros((0, tight.shape[1]))


def _local_cross(src_sets, tgt_sets):
    return (
        torch.cdist(src_sets, src_sets, compute_mode=_EXACT) - torch.cdist(tgt_sets, tgt_sets, compute_mode=_EXACT)
    ).abs()


def _gather_sets(points, index):
    return points[index] if points.ndim == 2 else torch.gather(points, 1, index[..., None].expand(-1, -1, 3))


def reference_generate_hypotheses(src, tgt, config: Sc2PcrConfig, weights=None, generator=None) -> Hypotheses:
    check_correspondences(src, tgt)
    used = _subsample(len(src), config.max_correspondences, weights, generator, src.device)
    p, q = src[used].float(), tgt[used].float()
    p, q = p - p.mean(dim=0), q - q.mean(dim=0)
    n, d, chunk = len(p), config.compatibility_m, config.chunk_rows
    sc, hard, tight = reference_compatibility(p, q, d, chunk)
    confidence = leading_eigenvector(sc, config.power_iterations)
    del sc
    seeds = reference_pick_seeds(p, confidence, config.nms_radius_m, max(1, int(n * config.seed_ratio)), chunk)
    sc2 = reference_second_order(hard, tight, seeds, chunk)
    del hard, tight
    k1 = min(config.k1, n)
    sc2[torch.arange(len(seeds)), seeds] = float("inf")
    knn = torch.topk(sc2, k1, dim=1).indices
    del sc2
    src_k1, tgt_k1 = _gather_sets(p, knn), _gather_sets(q, knn)
    local_hard = (_local_cross(src_k1, tgt_k1) < d).float()
    local_sc2 = (local_hard[:, :1, :] @ local_hard)[:, 0]
    k2 = min(config.k2, k1)
    fine = torch.topk(local_sc2, k2, dim=1).indices
    rows_k2 = torch.gather(knn, 1, fine)
    src_k2, tgt_k2 = _gather_sets(src_k1, fine), _gather_sets(tgt_k1, fine)
    local_sc = (1.0 - _local_cross(src_k2, tgt_k2).square() / d**2).clamp(min=0.0)
    local_sc.diagonal(dim1=1, dim2=2).zero_()
    set_weights = leading_eigenvector(local_sc, config.power_iterations)
    T = weighted_svd(src[used][rows_k2], tgt[used][rows_k2], set_weights)
    return Hypotheses(T_target_source=T, seed_rows=used[seeds], used_rows=used)


def reference_best_hypothesis(hypotheses: Hypotheses, src, tgt, config: Sc2PcrConfig, weights) -> Sc2PcrResult:
    """Today's last step: inliers counted on the (H, N) consensus mask, then the library's refinement."""
    counts = consensus(hypotheses, src, tgt, config.inlier_threshold_m).sum(dim=1)
    best = int(torch.argmax(counts))
    T = refine(hypotheses.T_target_source[best], src, tgt, config.refine_threshold_m, config.refine_iterations, weights)
    mask = consensus(T, src, tgt, config.inlier_threshold_m)[0]
    return Sc2PcrResult(T, mask, int(mask.sum()), best, hypotheses)


def reference_sc2pcr(src, tgt, config: Sc2PcrConfig | None = None, weights=None, generator=None) -> Sc2PcrResult:
    """Today's ``sc2pcr``: the reference hypotheses and last step."""
    cfg = config or Sc2PcrConfig()
    hypotheses = reference_generate_hypotheses(src, tgt, cfg, weights, generator)
    return reference_best_hypothesis(hypotheses, src, tgt, cfg, weights)


def make_pair(folder: Path, seed: int) -> None:
    """Describe the source scan and its moved copy once; features and the true pose go to folder/pair.npz."""
    from pipeline.geometry import random_rigid, transform_points
    from pipeline.registration import Fpfh

    rng = np.random.default_rng(seed)
    source = np.fromfile(SCAN, dtype=np.float32).reshape(-1, 4)[:, :3]
    T = random_rigid(rng, max_angle_deg=180.0, max_translation_m=20.0)
    target = transform_points(T, source) + rng.normal(scale=0.02, size=source.shape).astype(np.float32)
    target = target[rng.random(len(target)) < 0.7]
    fpfh = Fpfh()
    a, b = fpfh(source), fpfh(target)
    np.savez(folder / "pair.npz", pa=a.points, da=a.descriptors, pb=b.points, db=b.descriptors, T=T)


def child(args: argparse.Namespace) -> None:
    """One (estimator, N) measurement; prints one JSON line."""
    from pipeline.geometry import transform_points
    from pipeline.metrics import pose_errors
    from pipeline.registration import (
        Features,
        Ransac,
        RansacConfig,
        Sc2PcrEstimator,
        Sc2PcrEstimatorConfig,
        match_features,
    )

    torch.set_num_threads(args.threads)
    data = np.load(Path(args.folder) / "pair.npz")
    source, target = Features(data["pa"], data["da"]), Features(data["pb"], data["db"])
    if args.child == "core":  # the N correspondences of the estimator's protocol, then both sc2pcr alone
        rng = np.random.default_rng(0)
        keep_a, keep_b = rng.permutation(len(source.points))[: args.n], rng.permutation(len(target.points))[: args.n]
        rows_a, rows_b = match_features(
            torch.from_numpy(source.descriptors[keep_a]), torch.from_numpy(target.descriptors[keep_b])
        )
        p = torch.from_numpy(source.points[keep_a][rows_a.numpy()])
        q = torch.from_numpy(target.points[keep_b][rows_b.numpy()])
        if args.inliers > 0:  # a trained matcher's share of true matches: their targets under the true pose
            true = rng.random(len(p)) < args.inliers
            moved = transform_points(data["T"], p.numpy()[true]) + rng.normal(scale=0.02, size=(int(true.sum()), 3))
            q[torch.from_numpy(true)] = torch.from_numpy(moved).to(q.dtype)
        print(json.dumps(_core(p, q, args.repeats)))
        return
    estimator: Sc2PcrEstimator | Ransac = (
        Sc2PcrEstimator(Sc2PcrEstimatorConfig(n_points=args.n))
        if args.child == "sc2"
        else Ransac(RansacConfig(n_points=args.n, max_iterations=args.ransac_iterations, confidence=0.999))
    )

    def run() -> tuple[float, np.ndarray]:
        start = time.perf_counter()
        T = estimator(source, target, 0).T_target_source
        return time.perf_counter() - start, T

    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    cold, T = run()
    peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before) / 1024  # ru_maxrss is in KiB
    times = [run()[0] for _ in range(args.repeats)]
    rre, rte = pose_errors(T, data["T"])
    print(json.dumps({"cold": cold, "time": statistics.median(times), "peak_mb": peak_mb, "rre": rre, "rte": rte}))


def _core(p: torch.Tensor, q: torch.Tensor, repeats: int) -> dict[str, float]:
    """sc2pcr and reference_sc2pcr alternately on the same correspondences: medians, peak RSS growth, pose gap."""
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    new = sc2pcr(p, q)  # cold run of the new one first: its peak is the growth above the features
    peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before) / 1024
    today = reference_sc2pcr(p, q)
    times: dict[str, list[float]] = {"time": [], "today": []}
    for _ in range(repeats):
        for key, run in (("time", sc2pcr), ("today", reference_sc2pcr)):
            start = time.perf_counter()
            run(p, q)
            times[key].append(time.perf_counter() - start)
    gap = float((new.T_target_source - today.T_target_source).abs().max())
    return {k: statistics.median(v) for k, v in times.items()} | {"peak_mb": peak_mb, "max_dT": gap}


def measure(kind: str, n: int, folder: Path, args: argparse.Namespace) -> dict[str, float]:
    env = os.environ | {"OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
    cmd = [sys.executable, __file__, "--child", kind, "--n", str(n), "--folder", str(folder)]
    cmd += ["--threads", str(args.threads), "--repeats", str(args.repeats)]
    cmd += ["--ransac-iterations", str(args.ransac_iterations), "--inliers", str(args.inliers)]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    # imported here: tests load this module by path for its reference implementation, without benchmarks/ on sys.path
    from results import ResultFile, add_json_argument

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 4000, 8000])
    parser.add_argument("--ransac-iterations", type=int, default=4_000_000)
    parser.add_argument("--no-ransac", action="store_true", help="skip the RANSAC column")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--inliers", type=float, default=0.0, help="share of the core's correspondences made true matches (dense SC2)"
    )
    parser.add_argument("--child", choices=["sc2", "core", "ransac"], help=argparse.SUPPRESS)
    parser.add_argument("--n", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--folder", help=argparse.SUPPRESS)
    add_json_argument(parser, "bench_sc2pcr")
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    settings = {key: value for key, value in vars(args).items() if key not in ("child", "n", "folder")}
    result = ResultFile.start("bench_sc2pcr", settings)
    table = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        make_pair(folder, args.seed)
        with np.load(folder / "pair.npz") as data:
            sizes = (len(data["pa"]), len(data["pb"]))
        print(f"pair: {SCAN.name} and its moved copy, {sizes[0]} / {sizes[1]} FPFH keypoints; {args.threads} threads")
        print(f"RANSAC: protocol settings, at most {args.ransac_iterations:,} iterations")
        print(f"core / today: a random {100 * args.inliers:.0f} % of the FPFH matches replaced by true ones\n")
        head = f"{'N':>6} | {'sc2 s':>7} {'cold':>6} {'peak MB':>8} {'RRE/RTE':>12} | {'core s':>7} {'today s':>7}"
        head += (
            f" {'today/core':>10} {'max |dT|':>9} {'peak MB':>8} | {'ransac s':>8} {'RRE/RTE':>12} | {'ransac/sc2':>10}"
        )
        print(head)
        print("-" * len(head))
        for n in args.sizes:
            sc2, core = measure("sc2", n, folder, args), measure("core", n, folder, args)
            ransac = None if args.no_ransac else measure("ransac", n, folder, args)
            line = (
                f"{n:>6} | {sc2['time']:>7.2f} {sc2['cold']:>6.2f} {sc2['peak_mb']:>8.0f} "
                f"{sc2['rre']:>5.2f}/{sc2['rte']:<6.2f} | {core['time']:>7.2f} {core['today']:>7.2f} "
                f"{core['today'] / core['time']:>10.2f} {core['max_dT']:>9.1e} {core['peak_mb']:>8.0f} | "
            )
            if ransac is None:
                line += f"{'-':>8} {'-':>12} | {'-':>10}"
            else:
                line += (
                    f"{ransac['time']:>8.2f} {ransac['rre']:>5.2f}/{ransac['rte']:<6.2f} | "
                    f"{ransac['time'] / sc2['time']:>10.2f}"
                )
            print(line, flush=True)
            row = {"N": n, "sc2 s": round(sc2["time"], 3), "sc2 cold s": round(sc2["cold"], 2),
                   "sc2 peak MB": round(sc2["peak_mb"]), "RRE deg": round(sc2["rre"], 2), "RTE m": round(sc2["rte"], 2),
                   "core s": round(core["time"], 3), "reference s": round(core["today"], 3),
                   "reference / core": round(core["today"] / core["time"], 2),
                   "max |dT|": float(f"{core['max_dT']:.1e}")}  # fmt: skip
            if ransac is not None:
                row["RANSAC s"] = round(ransac["time"], 2)
                row["RANSAC RRE deg"], row["RANSAC RTE m"] = round(ransac["rre"], 2), round(ransac["rte"], 2)
                row["RANSAC / sc2"] = round(ransac["time"] / sc2["time"], 1)
            table.append(row)
    result.write({"sizes": table, "keypoints": list(sizes)}, args.json)


if __name__ == "__main__":
    main()
