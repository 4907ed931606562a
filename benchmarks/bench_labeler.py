"""The labelers side by side: Table 3's labeler rows (tIR), per-stage cost, CAESAR vs the EYOC-style baseline.

Pairs: ``--pairs`` training pairs at interval I <= ``--i-max`` of a synthetic HDL-64E train sequence
(``runs/synth/kitti`` when it exists, else 40 frames generated into a temporary folder): I = 1 is what the
teacher labels in the first teacher-student epoch, where the paper measures tIR@1st. Teacher: ``--teacher``
(an FCGF checkpoint) or the small random init the loop starts from. F_sem: ``--segmenter-checkpoint`` (the
built-in UNet) or the oracle. Each row runs in a fresh process (peak RSS per row), on ``--threads`` threads,
labeling the pairs as batches of ``--batch`` (SATR adapts per batch, as in a shard).
tIR = share of labels within 0.6 m under the ground truth, over all labels of all pairs; RRE / RTE: the
median rotation and translation errors of the labels' poses. F_sem and the saliency come from a scan cache filled
before the rows (steady state), except in the row "CAESAR (cold cache)" (an empty cache: the first epoch's cost).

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
FULL_BATCH_SATR = {"satr": {"query_sample": 0, "training_queries": 0, "reconstruction_sample": 0}}
# rows beside Table 3's: the first epoch (an empty scan cache) and SATR's E- and M-steps over every voxel
COST_ROWS = {"CAESAR (cold cache)": ("caesar", {}), "CAESAR (full-batch SATR)": ("caesar", FULL_BATCH_SATR)}


def rows() -> dict[str, tuple[str, dict[str, Any]]]:
    from pipeline.labeler.caesar import ABLATIONS

    return {name: ("caesar", overrides) for name, overrides in ABLATIONS.items()} | COST_ROWS | BASELINES


def make_cache(root: str, checkpoint: str | None, voxel_size: float) -> Any:
    """The scan cache of the rows: the built-in UNet's (or the oracle's) F_sem at the teacher's voxels."""
    from pipeline.scan_cache import ScanCache, segmenter_hash
    from pipeline.segmentation.base import make_segmenter

    name = "unet" if checkpoint else "oracle"
    return ScanCache(root, make_segmenter(name, checkpoint), segmenter_hash(name, checkpoint), voxel_size)


def label_row(args: dict[str, Any]) -> dict[str, Any]:
    """One table row in a fresh process: tIR, labels per pair, seconds per pair by stage, peak RSS."""
    import torch

    torch.set_num_threads(args["threads"])
    from pipeline.archives import open_archive
    from pipeline.geometry import transform_points
    from pipeline.labeler.base import make_labeler
    from pipeline.labeler.runner import PairLabelingRunner, build_teacher
    from pipeline.metrics import pose_errors
    from pipeline.pairs import pairs_of_archive

    archive = open_archive("kitti", args["root"])
    pairs = pairs_of_archive(archive, archive.sequences("train"), "train", seed=0, i_max=args["i_max"])
    pairs = pairs[: args["pairs"]]
    teacher = build_teacher(args["teacher"], small=True)
    labeler = make_labeler(args["labeler"], args["options"])
    segmenter = cache = None
    if labeler.needs_semantics:
        cache = make_cache(args["cache"], args["segmenter_checkpoint"], teacher.config.voxel_size)
        segmenter = cache.segmenter
    runner = PairLabelingRunner(teacher, labeler, segmenter, cache=cache)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    inliers = total = failed = 0
    rotation_errors, translation_errors = [], []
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
            rre, rte = pose_errors(labels.T_target_source, pair.T_target_source)
            rotation_errors.append(rre)
            translation_errors.append(rte)
            inliers += int((residual < 0.6).sum())
            total += labels.num_labels
    return {
        "tir": inliers / max(total, 1),
        "labels_per_pair": total / max(len(pairs) - failed, 1),
        "failed": failed,
        "rre_deg": float(np.median(rotation_errors)) if rotation_errors else float("nan"),
        "rte_m": float(np.median(translation_errors)) if translation_errors else float("nan"),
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


def fill_cache(root: Path, cache_root: Path, args: argparse.Namespace) -> str:
    """The scan cache of every scan the rows read, filled before the rows (steady state: a warm cache)."""
    from pipeline.archives import open_archive
    from pipeline.labeler.runner import build_teacher
    from pipeline.pairs import pairs_of_archive

    archive = open_archive("kitti", str(root))
    pairs = pairs_of_archive(archive, archive.sequences("train"), "train", seed=0, i_max=args.i_max)[: args.pairs]
    cache = make_cache(
        str(cache_root), args.segmenter_checkpoint, build_teacher(args.teacher, small=True).config.voxel_size
    )
    for sequence, frame in sorted({(p.sequence, f) for p in pairs for f in (p.source, p.target)}):
        cache.cues(archive.load(sequence, frame))
    return str(cache_root)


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
        warm_cache = fill_cache(root, Path(tmp) / "cache", args)
        results = {}
        for name, (labeler, options) in table.items():
            cache = str(Path(tmp) / f"cold-cache-{len(results)}") if "cold cache" in name else warm_cache
            task = {"root": str(root), "pairs": args.pairs, "i_max": args.i_max, "batch": args.batch,
                    "teacher": args.teacher, "segmenter_checkpoint": args.segmenter_checkpoint,
                    "threads": args.threads, "labeler": labeler, "options": options, "cache": cache}  # fmt: skip
            with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
                results[name] = pool.submit(label_row, task).result()
            r = results[name]
            print(f"done {name}: tIR {100 * r['tir']:.1f} %, {r['seconds_per_pair']:.2f} s/pair", flush=True)
    stages = ["segment", "describe", "dcrm", "satr", "rls", "select"]
    teacher = args.teacher or "small random init"
    semantics = args.segmenter_checkpoint or "oracle"
    print(f"\n{args.pairs} pairs, I <= {args.i_max}, teacher: {teacher}, F_sem: {semantics}, {args.threads} threads")
    print(f"{'row':<26}{'tIR %':>7}{'labels':>8}{'fail':>5}{'RRE deg':>8}{'RTE m':>7}{'s/pair':>8}"
          + "".join(f"{s:>9}" for s in stages) + f"{'peak MB':>9}")  # fmt: skip
    for name, r in results.items():
        cells = "".join(f"{r['stages'].get(s, 0.0):9.2f}" for s in stages)
        print(f"{name:<26}{100 * r['tir']:7.1f}{r['labels_per_pair']:8.0f}{r['failed']:5d}{r['rre_deg']:8.2f}"
              f"{r['rte_m']:7.2f}{r['seconds_per_pair']:8.2f}{cells}{r['peak_rss_mb']:9.0f}")  # fmt: skip
    print("F_sem and the saliency come from a warm scan cache except in the cold-cache row; RRE / RTE: medians")
    for row in ("CAESAR", "CAESAR (cold cache)", "CAESAR (full-batch SATR)"):
        if row in results and "EYOC-style" in results:
            ratio = results[row]["seconds_per_pair"] / results["EYOC-style"]["seconds_per_pair"]
            print(f"{row} / EYOC-style time per pair: {ratio:.2f}x")


if __name__ == "__main__":
    main()
