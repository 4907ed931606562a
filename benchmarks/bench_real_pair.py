"""The labelers on a real KITTI-size pair, side by side: seconds per pair by stage and CAESAR / EYOC-style.

Pair: the real SemanticKITTI scan (``tests/data/semantickitti_scan``, 123k points, about 28.7k voxels at
0.3 m) and a copy of it moved by ``--yaw`` degrees and ``--shift`` metres, labeled as one pair per batch (SATR
adapts to that pair alone). ``--batch N`` labels N such pairs as one batch, as a labeling job does: copies i = 0 ..
N - 1 moved by yaw + 5 i degrees and shift (1 + i / 2) metres. Teacher: the small random init the loop starts
from. F_sem: the oracle on the scan's own SemanticKITTI labels, from a scan cache filled before the timed runs
(steady state). Each labeler labels the batch once to warm up, then ``--repeats`` times; the table gives the
medians per pair, the worst label pose error under the known motions and SATR's EM iterations.

    .venv/bin/python benchmarks/bench_real_pair.py [--threads 2] [--repeats 3] [--batch 1] [--labelers caesar,eyoc]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from dataclasses import replace

import torch
from bench_scan_cache import REAL_SCAN, PairArchive, moved, real_scan, yaw_pose  # benchmarks/ is on sys.path
from results import ResultFile, add_json_argument

from pipeline.archives.formats import read_label
from pipeline.labeler.base import make_labeler
from pipeline.labeler.runner import PairLabelingRunner, build_teacher
from pipeline.metrics import pose_errors
from pipeline.scan_cache import ScanCache, segmenter_hash
from pipeline.segmentation.base import make_segmenter
from schemas.scan import ScanPair
from schemas.semantics import raw_to_train

STAGES = ("segment", "describe", "dcrm", "satr", "rls", "select")


def labeled_pairs(yaw_deg: float, shift_m: float, batch: int) -> tuple[PairArchive, list[ScanPair]]:
    """The real scan (frame 0) and ``batch`` moved copies of it (frames 1 ..), all with the scan's labels, and the
    pairs 0 -> i."""
    source = real_scan()
    source = replace(source, labels=raw_to_train(read_label(REAL_SCAN.with_suffix(".label"), len(source.points))))
    scans, pairs = {0: source}, []
    for i in range(batch):
        T_target_source = yaw_pose(yaw_deg + 5 * i, shift_m * (1 + i / 2))
        scans[i + 1] = replace(moved(source, T_target_source), labels=source.labels)
        pairs.append(ScanPair("real", 0, i + 1, T_target_source=T_target_source))
    return PairArchive(scans), pairs


def measure(name: str, archive: PairArchive, pairs: list[ScanPair], cache: ScanCache, repeats: int) -> dict[str, float]:
    teacher = build_teacher(None, small=True)
    labeler = make_labeler(name, {})
    semantics = cache if labeler.needs_semantics else None
    runner = PairLabelingRunner(teacher, labeler, semantics.segmenter if semantics else None, cache=semantics)
    runner.label(archive, pairs)  # warm-up: the cache filled, the kernels loaded
    walls: list[float] = []
    stages: dict[str, list[float]] = {s: [] for s in STAGES}
    rows = []
    for _ in range(repeats):
        start = time.perf_counter()
        rows = runner.label(archive, pairs)
        walls.append((time.perf_counter() - start) / len(pairs))
        for stage in STAGES:
            seconds = [t for row in rows for label_stage, t in row.labels.timings if label_stage == stage]
            stages[stage].append(sum(seconds) / len(pairs))
    assert rows and all(row.labels.status == "ok" for row in rows), rows
    errors = [pose_errors(row.labels.T_target_source, row.pair.T_target_source) for row in rows]
    worst = {"rre_deg": max(e[0] for e in errors), "rte_m": max(e[1] for e in errors)}
    counts = {"em": rows[0].labels.satr_iterations, "labels": rows[0].labels.num_labels}
    return {"seconds": statistics.median(walls)} | worst | counts | {s: statistics.median(v) for s, v in stages.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--yaw", type=float, default=10.0, help="yaw of the moved copy, degrees")
    parser.add_argument("--shift", type=float, default=2.0, help="shift of the moved copy along x, metres")
    parser.add_argument("--batch", type=int, default=1, help="pairs labeled as one batch")
    parser.add_argument("--labelers", default="caesar,eyoc")
    add_json_argument(parser, "bench_real_pair")
    args = parser.parse_args()
    result = ResultFile.start("bench_real_pair", vars(args))
    torch.set_num_threads(args.threads)
    archive, pairs = labeled_pairs(args.yaw, args.shift, args.batch)
    voxel_size = build_teacher(None, small=True).config.voxel_size
    with tempfile.TemporaryDirectory() as tmp:
        cache = ScanCache(tmp, make_segmenter("oracle", None), segmenter_hash("oracle", None), voxel_size)
        rows = {name: measure(name, archive, pairs, cache, args.repeats) for name in args.labelers.split(",")}
    print(f"\nreal SemanticKITTI scan vs {args.batch} cop{'y' if args.batch == 1 else 'ies'} moved by {args.yaw} deg / "
          f"{args.shift} m and on, one batch of {args.batch}, "
          f"{args.threads} threads, medians of {args.repeats}")  # fmt: skip
    print(f"{'labeler':<10}{'s/pair':>8}" + "".join(f"{s:>9}" for s in STAGES) + f"{'EM it':>7}{'labels':>8}"
          f"{'RRE deg':>9}{'RTE m':>8}")  # fmt: skip
    for name, r in rows.items():
        print(f"{name:<10}{r['seconds']:8.2f}" + "".join(f"{r[s]:9.2f}" for s in STAGES)
              + f"{r['em']:7d}{r['labels']:8d}{r['rre_deg']:9.3f}{r['rte_m']:8.3f}")  # fmt: skip
    figures: dict[str, object] = {"labelers": [
        {"labeler": name, "s/pair": round(r["seconds"], 2), **{f"{s} s": round(r[s], 2) for s in STAGES},
         "EM it": r["em"], "labels": r["labels"], "RRE deg": round(r["rre_deg"], 3), "RTE m": round(r["rte_m"], 3)}
        for name, r in rows.items()
    ]}  # fmt: skip
    if "caesar" in rows and "eyoc" in rows:
        ratio = rows["caesar"]["seconds"] / rows["eyoc"]["seconds"]
        print(f"CAESAR / EYOC-style time per pair: {ratio:.2f}x")
        figures["caesar_over_eyoc"] = round(ratio, 2)
    result.write(figures, args.json)


if __name__ == "__main__":
    main()
