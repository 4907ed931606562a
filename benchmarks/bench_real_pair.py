"""The labelers on a real KITTI-size pair, side by side: seconds per pair by stage and CAESAR / EYOC-style.

Pair: the real SemanticKITTI scan (``../shared/data/semantickitti_scan``, 123k points, about 28.7k voxels at
0.3 m) and a copy of it moved by ``--yaw`` degrees and ``--shift`` metres, labeled as one pair per batch (SATR
adapts to that pair alone). Teacher: the small random init the loop starts from. F_sem: the oracle on the scan's
own SemanticKITTI labels, from a scan cache filled before the timed runs (steady state). Each labeler labels the
pair once to warm up, then ``--repeats`` times; the table gives the medians, the label pose error under the known
motion and SATR's EM iterations.

    .venv/bin/python benchmarks/bench_real_pair.py [--threads 2] [--repeats 3] [--labelers caesar,eyoc]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from dataclasses import replace

import torch
from bench_scan_cache import REAL_SCAN, PairArchive, moved, real_scan, yaw_pose  # benchmarks/ is on sys.path

from pipeline.archives.formats import read_label
from pipeline.labeler.base import make_labeler
from pipeline.labeler.runner import PairLabelingRunner, build_teacher
from pipeline.metrics import pose_errors
from pipeline.scan_cache import ScanCache, segmenter_hash
from pipeline.segmentation.base import make_segmenter
from schemas.scan import ScanPair
from schemas.semantics import raw_to_train

STAGES = ("segment", "describe", "dcrm", "satr", "rls", "select")


def labeled_pair(yaw_deg: float, shift_m: float) -> tuple[PairArchive, ScanPair]:
    """The real scan (frame 0) and its moved copy (frame 1), both with the scan's labels, and their pair."""
    source = real_scan()
    source = replace(source, labels=raw_to_train(read_label(REAL_SCAN.with_suffix(".label"), len(source.points))))
    T_target_source = yaw_pose(yaw_deg, shift_m)
    target = replace(moved(source, T_target_source), labels=source.labels)
    return PairArchive({0: source, 1: target}), ScanPair("real", 0, 1, T_target_source=T_target_source)


def measure(name: str, archive: PairArchive, pair: ScanPair, cache: ScanCache, repeats: int) -> dict[str, float]:
    teacher = build_teacher(None, small=True)
    labeler = make_labeler(name, {})
    semantics = cache if labeler.needs_semantics else None
    runner = PairLabelingRunner(teacher, labeler, semantics.segmenter if semantics else None, cache=semantics)
    runner.label(archive, [pair])  # warm-up: the cache filled, the kernels loaded
    walls: list[float] = []
    stages: dict[str, list[float]] = {s: [] for s in STAGES}
    labels = None
    for _ in range(repeats):
        start = time.perf_counter()
        (row,) = runner.label(archive, [pair])
        walls.append(time.perf_counter() - start)
        labels = row.labels
        for stage in STAGES:
            stages[stage].append(sum(seconds for s, seconds in labels.timings if s == stage))
    assert labels is not None and labels.status == "ok", labels
    assert pair.T_target_source is not None
    rre, rte = pose_errors(labels.T_target_source, pair.T_target_source)
    return {"seconds": statistics.median(walls), "rre_deg": rre, "rte_m": rte, "em": labels.satr_iterations,
            "labels": labels.num_labels} | {s: statistics.median(v) for s, v in stages.items()}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--yaw", type=float, default=10.0, help="yaw of the moved copy, degrees")
    parser.add_argument("--shift", type=float, default=2.0, help="shift of the moved copy along x, metres")
    parser.add_argument("--labelers", default="caesar,eyoc")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    archive, pair = labeled_pair(args.yaw, args.shift)
    voxel_size = build_teacher(None, small=True).config.voxel_size
    with tempfile.TemporaryDirectory() as tmp:
        cache = ScanCache(tmp, make_segmenter("oracle", None), segmenter_hash("oracle", None), voxel_size)
        rows = {name: measure(name, archive, pair, cache, args.repeats) for name in args.labelers.split(",")}
    print(f"\nreal SemanticKITTI scan vs a copy moved by {args.yaw} deg / {args.shift} m, one pair per batch, "
          f"{args.threads} threads, medians of {args.repeats}")  # fmt: skip
    print(f"{'labeler':<10}{'s/pair':>8}" + "".join(f"{s:>9}" for s in STAGES) + f"{'EM it':>7}{'labels':>8}"
          f"{'RRE deg':>9}{'RTE m':>8}")  # fmt: skip
    for name, r in rows.items():
        print(f"{name:<10}{r['seconds']:8.2f}" + "".join(f"{r[s]:9.2f}" for s in STAGES)
              + f"{r['em']:7d}{r['labels']:8d}{r['rre_deg']:9.3f}{r['rte_m']:8.3f}")  # fmt: skip
    if "caesar" in rows and "eyoc" in rows:
        print(f"CAESAR / EYOC-style time per pair: {rows['caesar']['seconds'] / rows['eyoc']['seconds']:.2f}x")


if __name__ == "__main__":
    main()
