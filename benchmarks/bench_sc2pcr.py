"""SC2-PCR (pipeline.labeler.sc2pcr) against Open3D RANSAC on one pair, CPU, at N correspondences.

The pair: the real SemanticKITTI HDL-64E scan 000000 as source; the target is the same scan moved by a known
random rigid transform, with 2 cm noise and a random 70 % of its points (as tests/pipeline/test_registration.py
does), so the ground truth is exact. Both estimators get the same FPFH features (0.3 m voxels) and the same
protocol: N random keypoints per cloud, feature nearest neighbours source -> target without mutual filter
(N correspondences), then SC2-PCR with its KITTI defaults or Open3D RANSAC with the protocol's settings
(``--ransac-iterations`` at most; the protocol's 4,000,000 with confidence 0.999 early stop).

Every (estimator, N) runs in a fresh process with ``--threads`` torch and OpenMP threads: "time" is the median of
``--repeats`` runs after a first (cold) run, "peak MB" the growth of the process's peak RSS
(``resource.getrusage(...).ru_maxrss``) over the cold run, i.e. what the call needed above what was already
resident (features, imports). "sc2 core" is ``sc2pcr`` alone on the N correspondences (no matching).

    .venv/bin/python benchmarks/bench_sc2pcr.py [--threads 2] [--repeats 3] [--sizes 1000 4000 8000]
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

# ../shared/data beside the project root, as in tests/conftest.py; CAESAR_SHARED_DATA overrides it
SHARED_DATA = Path(os.environ.get("CAESAR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
SCAN = SHARED_DATA / "semantickitti_scan" / "000000.bin"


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
    import torch

    from pipeline.labeler.sc2pcr import Sc2PcrEstimator, Sc2PcrEstimatorConfig, match_features, sc2pcr
    from pipeline.metrics import pose_errors
    from pipeline.registration import Features, Ransac, RansacConfig

    torch.set_num_threads(args.threads)
    data = np.load(Path(args.folder) / "pair.npz")
    source, target = Features(data["pa"], data["da"]), Features(data["pb"], data["db"])
    if args.child == "sc2":
        estimator = Sc2PcrEstimator(Sc2PcrEstimatorConfig(n_points=args.n))
    elif args.child == "ransac":
        estimator = Ransac(RansacConfig(n_points=args.n, max_iterations=args.ransac_iterations))
    else:  # sc2 core: the N correspondences of the estimator's protocol, then sc2pcr alone
        rng = np.random.default_rng(0)
        keep_a, keep_b = rng.permutation(len(source.points))[: args.n], rng.permutation(len(target.points))[: args.n]
        rows_a, rows_b = match_features(
            torch.from_numpy(source.descriptors[keep_a]), torch.from_numpy(target.descriptors[keep_b])
        )
        p = torch.from_numpy(source.points[keep_a][rows_a.numpy()])
        q = torch.from_numpy(target.points[keep_b][rows_b.numpy()])

    def run() -> tuple[float, np.ndarray]:
        start = time.perf_counter()
        if args.child == "core":
            T = sc2pcr(p, q).T_target_source.numpy()
        else:
            T = estimator(source, target, 0).T_target_source
        return time.perf_counter() - start, T

    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    cold, T = run()
    peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before) / 1024  # ru_maxrss is in KiB
    times = [run()[0] for _ in range(args.repeats)]
    rre, rte = pose_errors(T, data["T"])
    print(json.dumps({"cold": cold, "time": statistics.median(times), "peak_mb": peak_mb, "rre": rre, "rte": rte}))


def measure(kind: str, n: int, folder: Path, args: argparse.Namespace) -> dict[str, float]:
    env = os.environ | {"OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
    cmd = [sys.executable, __file__, "--child", kind, "--n", str(n), "--folder", str(folder)]
    cmd += ["--threads", str(args.threads), "--repeats", str(args.repeats)]
    cmd += ["--ransac-iterations", str(args.ransac_iterations)]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 4000, 8000])
    parser.add_argument("--ransac-iterations", type=int, default=4_000_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--child", choices=["sc2", "core", "ransac"], help=argparse.SUPPRESS)
    parser.add_argument("--n", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--folder", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        make_pair(folder, args.seed)
        with np.load(folder / "pair.npz") as data:
            sizes = (len(data["pa"]), len(data["pb"]))
        print(f"pair: {SCAN.name} and its moved copy, {sizes[0]} / {sizes[1]} FPFH keypoints; {args.threads} threads")
        print(f"RANSAC: protocol settings, at most {args.ransac_iterations:,} iterations\n")
        head = f"{'N':>6} | {'sc2 s':>7} {'cold':>6} {'peak MB':>8} {'RRE/RTE':>12} | {'core s':>7} {'peak MB':>8}"
        head += f" | {'ransac s':>8} {'peak MB':>8} {'RRE/RTE':>12} | {'ransac/sc2':>10}"
        print(head)
        print("-" * len(head))
        for n in args.sizes:
            sc2, core, ransac = (measure(kind, n, folder, args) for kind in ("sc2", "core", "ransac"))
            print(
                f"{n:>6} | {sc2['time']:>7.2f} {sc2['cold']:>6.2f} {sc2['peak_mb']:>8.0f} "
                f"{sc2['rre']:>5.2f}/{sc2['rte']:<6.2f} | {core['time']:>7.2f} {core['peak_mb']:>8.0f} | "
                f"{ransac['time']:>8.2f} {ransac['peak_mb']:>8.0f} {ransac['rre']:>5.2f}/{ransac['rte']:<6.2f} | "
                f"{ransac['time'] / sc2['time']:>10.2f}"
            )


if __name__ == "__main__":
    main()
