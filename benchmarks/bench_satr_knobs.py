"""SATR's cost settings against label quality on hard pairs: what fewer SGD steps or training queries buy and cost.

SATR's steps per M-step (``steps_per_iteration``, 10) and the C_hat pairs an M-step trains on
(``training_queries``, 1024 per direction and pair) are ours, not the paper's, and SATR's loop is most of CAESAR's
labeling cost. Each row is CAESAR with one setting changed (``KNOBS``), labeled with ``--seeds`` labeler seeds
(SATR's adapter and samples, RLS's sampling), beside CAESAR's defaults and "w/o SATR" in the same run. The pairs:
``--pairs`` training pairs of ``--root`` at I ~ U{1..``--i-max``} (default 30 frames: the pairs where SATR changes
the labels), the small random-init teacher, F_sem from ``--segmenter-checkpoint`` or the oracle, batches of 4.
Every (row, seed) runs in a fresh process at ``--threads`` torch threads, ``--workers`` at a time: the seconds
compare rows of one run, under the same load.

    .venv/bin/python benchmarks/bench_satr_knobs.py --root runs/synth/kitti [--pairs 20] [--seeds 3] [--i-max 30]
"""

from __future__ import annotations

import argparse
import tempfile
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from bench_labeler import archive_root, fill_cache, label_row  # benchmarks/ is on sys.path
from results import ResultFile, add_json_argument

KNOBS: dict[str, dict[str, Any]] = {
    "CAESAR (10 steps, 1024 queries)": {},
    "5 SGD steps per M-step": {"steps_per_iteration": 5},
    "256 training queries": {"training_queries": 256},
    "5 steps, 256 queries": {"steps_per_iteration": 5, "training_queries": 256},
    "w/o SATR": {"enabled": False},
}
HEADER = (f"{'row':<33}{'tIR % (mean)':>13}{'per seed':>20}{'RTE m':>7}{'EM it':>7}{'satr s':>8}{'s/pair':>8}"
          f"{'vs CAESAR':>10}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default=None, help="archive root (default: as bench_labeler.py)")
    parser.add_argument("--layout", default="kitti", choices=("kitti", "nuscenes"))
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--i-max", type=int, default=30)
    parser.add_argument("--seeds", type=int, default=3, help="labeler seeds per row: 0 .. seeds - 1")
    parser.add_argument("--segmenter-checkpoint", default=None, help="built-in UNet checkpoint (default: oracle)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2, help="rows labeled at the same time")
    add_json_argument(parser, "bench_satr_knobs")
    args = parser.parse_args()
    result = ResultFile.start("bench_satr_knobs", vars(args))
    with tempfile.TemporaryDirectory() as tmp:
        common = {"root": str(archive_root(Path(tmp), args.root)), "layout": args.layout, "pairs": args.pairs,
                  "i_max": args.i_max, "teacher": None, "segmenter_checkpoint": args.segmenter_checkpoint,
                  "threads": args.threads, "batch": 4, "labeler": "caesar"}  # fmt: skip
        common["cache"], num_pairs = fill_cache(common, Path(tmp) / "cache")
        tasks = [(name, seed, common | {"options": {"seed": seed, "satr": knob}})
                 for name, knob in KNOBS.items() for seed in range(args.seeds)]  # fmt: skip
        context = get_context("spawn")
        with ProcessPoolExecutor(max_workers=args.workers, mp_context=context, max_tasks_per_child=1) as pool:
            futures = [(name, pool.submit(label_row, task)) for name, _, task in tasks]
            results: dict[str, list[dict[str, Any]]] = {name: [] for name in KNOBS}
            for name, future in futures:
                results[name].append(future.result())
    semantics = args.segmenter_checkpoint or "oracle"
    print(f"\n{num_pairs} pairs of {common['root']}, I <= {args.i_max}, small random-init teacher, F_sem: {semantics}, "
          f"seeds 0..{args.seeds - 1}, {args.threads} thread(s), {args.workers} rows at a time\n{HEADER}")  # fmt: skip
    baseline = np.mean([r["seconds_per_pair"] for r in results[next(iter(KNOBS))]])
    table = []
    for name, runs in results.items():
        tir = [100 * r["tir"] for r in runs]
        seconds = float(np.mean([r["seconds_per_pair"] for r in runs]))
        iterations = float(np.mean([r["satr_iterations"] for r in runs]))
        satr = float(np.mean([r["stages"].get("satr", 0.0) for r in runs]))
        per_seed = " / ".join(f"{t:.1f}" for t in tir)
        rte = float(np.median([r["rte_m"] for r in runs]))
        print(f"{name:<33}{np.mean(tir):13.1f}{per_seed:>20}{rte:7.2f}{iterations:7.1f}{satr:8.2f}{seconds:8.2f}"
              f"{seconds / baseline:9.2f}x")  # fmt: skip
        table.append({"row": name, "tIR % (mean)": round(float(np.mean(tir)), 1), "tIR % per seed": per_seed,
                      "RTE m": round(rte, 2), "EM it": round(iterations, 1), "satr s": round(satr, 2),
                      "s/pair": round(seconds, 2), "vs defaults": round(seconds / baseline, 2)})  # fmt: skip
    print("tIR: labels within 0.6 m under the ground truth; RTE: the median over seeds of each run's median label-pose "
          "error; EM it, satr s, s/pair: means over seeds")  # fmt: skip
    result.write({"rows": table, "pairs": num_pairs}, args.json)


if __name__ == "__main__":
    main()
