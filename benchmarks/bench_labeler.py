"""The labelers side by side: Table 3's labeler rows (tIR), per-stage cost, CAESAR vs the EYOC-style baseline.

Pairs: ``--pairs`` training pairs at interval I <= ``--i-max`` of a synthetic HDL-64E train sequence
(``runs/synth/kitti`` when it exists, else 40 frames generated into a temporary folder): I = 1 is what the
teacher labels in the first teacher-student epoch, where the paper measures tIR@1st. Teacher: ``--teacher``
(an FCGF checkpoint) or the small random init the loop starts from. F_sem: ``--segmenter-checkpoint`` (the
built-in UNet) or the oracle. Each row runs in a fresh process (peak RSS per row), on ``--threads`` threads,
labeling the pairs as batches of ``--batch`` (SATR adapts per batch, as in a shard).
tIR = share of labels within 0.6 m under the ground truth, over all labels of all pairs.

    .venv/bin/python benchmarks/bench_labeler.py [--pairs 8] [--teacher CKPT] [--segmenter-checkpoint CKPT]
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

RUNS_ARCHIVE = Path("runs/synth/kitti")
BASELINES = {"EYOC-style": ("eyoc", {}), "feature NN": ("nn", {})}


def rows() -> dict[str, tuple[str, dict[str, Any]]]:
    from pipeline.labeler.caesar import ABLATIONS

    return {name: ("caesar", overrides) for name, overrides in ABLATIONS.items()} | BASELINES


def label_row(args: dict[str, Any]) -> dict[str, Any]:
    """One table row in a fresh process: tIR, labels per pair, seconds per pair by stage, peak RSS."""
    import torch

    torch.set_num_threads(args["threads"])
    from pipeline.archives import open_archive
    from pipeline.geometry import transform_points
    from pipeline.labeler.base import make_labeler
    from pipeline.labeler.runner import PairLabelingRunner, build_teacher
    from pipeline.pairs import pairs_of_archive
    from pipeline.segmentation.base import make_segmenter

    archive = open_archive("kitti", args["root"])
    pairs = pairs_of_archive(archive, archive.sequences("train"), "train", seed=0, i_max=args["i_max"])
    pairs = pairs[: args["pairs"]]
    teacher = build_teacher(args["teacher"], small=True)
    labeler = make_labeler(args["labeler"], args["options"])
    segmenter = None
    if labeler.needs_semantics:
        checkpoint = args["segmenter_checkpoint"]
        segmenter = make_segmenter("unet", checkpoint) if checkpoint else make_segmenter("oracle")
    runner = PairLabelingRunner(teacher, labeler, segmenter)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    inliers = total = failed = 0
    stage_seconds: dict[str, float] = {}
    start = time.perf_counter()
    for first in range(0, len(pairs), args["batch"]):
        for row in runner.label(archive, pairs[first : first + args["batch"]]):
            labels = row.labels
            for stage, seconds in labels.timings:
                stage_seconds[stage] = stage_seconds.get(stage, 0.0) + seconds
            if labels.status != "ok":
                failed += 1
                continue
            pair = row.pair
            src = archive.load(pair.sequence, pair.source).points[labels.source_index].astype(np.float64)
            tgt = archive.load(pair.sequence, pair.target).points[labels.target_index]
            residual = np.linalg.norm(transform_points(pair.T_target_source, src) - tgt, axis=1)
            inliers += int((residual < 0.6).sum())
            total += labels.num_labels
    return {
        "tir": inliers / max(total, 1),
        "labels_per_pair": total / max(len(pairs) - failed, 1),
        "failed": failed,
        "seconds_per_pair": (time.perf_counter() - start) / len(pairs),
        "stages": {k: v / len(pairs) for k, v in stage_seconds.items()},
        "peak_rss_mb": max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, rss_before) / 1024,
    }


def archive_root(tmp: Path) -> Path:
    if RUNS_ARCHIVE.is_dir():
        return RUNS_ARCHIVE
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    sequence = SynthSequence(name="00", split="train", frames=40)
    synthesize(tmp, SynthConfig(seed=3, layouts=("kitti",), sequences=(sequence,)))
    return tmp / "kitti"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=8)
    parser.add_argument("--i-max", type=int, default=1)
    parser.add_argument("--batch", type=int, default=4, help="pairs per labeler batch (a shard)")
    parser.add_argument("--teacher", default=None, help="FCGF checkpoint (default: small random init)")
    parser.add_argument("--segmenter-checkpoint", default=None, help="built-in UNet checkpoint (default: oracle)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--only", default=None, help="comma-separated row names")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = archive_root(Path(tmp))
        table = rows()
        if args.only:
            table = {k: v for k, v in table.items() if k in args.only.split(",")}
        results = {}
        for name, (labeler, options) in table.items():
            task = {"root": str(root), "pairs": args.pairs, "i_max": args.i_max, "batch": args.batch,
                    "teacher": args.teacher, "segmenter_checkpoint": args.segmenter_checkpoint,
                    "threads": args.threads, "labeler": labeler, "options": options}  # fmt: skip
            with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
                results[name] = pool.submit(label_row, task).result()
            r = results[name]
            print(f"done {name}: tIR {100 * r['tir']:.1f} %, {r['seconds_per_pair']:.2f} s/pair", flush=True)
    stages = ["segment", "describe", "dcrm", "satr", "rls", "select"]
    teacher = args.teacher or "small random init"
    semantics = args.segmenter_checkpoint or "oracle"
    print(f"\n{args.pairs} pairs, I <= {args.i_max}, teacher: {teacher}, F_sem: {semantics}, {args.threads} threads")
    print(f"{'row':<20}{'tIR %':>7}{'labels':>8}{'fail':>5}{'s/pair':>8}" + "".join(f"{s:>9}" for s in stages)
          + f"{'peak MB':>9}")  # fmt: skip
    for name, r in results.items():
        cells = "".join(f"{r['stages'].get(s, 0.0):9.2f}" for s in stages)
        print(f"{name:<20}{100 * r['tir']:7.1f}{r['labels_per_pair']:8.0f}{r['failed']:5d}"
              f"{r['seconds_per_pair']:8.2f}{cells}{r['peak_rss_mb']:9.0f}")  # fmt: skip
    if "CAESAR" in results and "EYOC-style" in results:
        ratio = results["CAESAR"]["seconds_per_pair"] / results["EYOC-style"]["seconds_per_pair"]
        labeling = ["dcrm", "satr", "rls", "select"]
        own = sum(results["CAESAR"]["stages"].get(s, 0.0) for s in labeling)
        base = sum(results["EYOC-style"]["stages"].get(s, 0.0) for s in labeling)
        print(f"\nCAESAR / EYOC-style time per pair: {ratio:.2f}x all stages, {own / base:.2f}x labeling stages only")


if __name__ == "__main__":
    main()
