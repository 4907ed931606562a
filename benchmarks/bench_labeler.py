"""The labelers side by side: Table 3's labeler rows (tIR), per-stage cost, CAESAR vs the EYOC-style baseline.

Pairs: ``--pairs`` training pairs of the train split of ``--root`` (an archive of layout ``--layout``; default
``runs/synth/kitti`` when it exists, else 40 HDL-64E frames generated into a temporary folder), the interval
drawn per pair as I ~ U{1..``--i-max``} frame numbers (KITTI: 0.1 s; nuScenes: one 2 Hz key frame): I = 1 is
what the teacher labels in the first teacher-student epoch, where the paper measures tIR@1st; ``--i-max 30``
is the end of EYOC's progressive schedule. Teacher: ``--teacher`` (an FCGF checkpoint) or the small random
init the loop starts from. F_sem: ``--segmenter-checkpoint`` (the built-in UNet) or the oracle. Each row runs in
a fresh process (peak RSS per row), on ``--threads`` threads, labeling the pairs as batches of ``--batch`` (SATR
adapts per batch, as in a shard).
tIR = share of labels within 0.6 m under the ground truth, over all labels of all pairs; RRE / RTE: the
median rotation and translation errors of the labels' poses; AR before / after SATR: the mean over pairs of
the labels' AR on the teacher's and on the refined features (1..K; (K + 1) / 2 is chance), with SATR's mean EM
iterations. pick / NN: the share of source voxels whose DCRM pick, and whose feature nearest neighbour, lies
within 0.6 m of its true position, both on the teacher's features (before SATR), per DCRM setting of the row:
whether reselection helps. F_sem and the saliency come from a scan cache filled before the rows (steady
state), except in the row "CAESAR (cold cache)" (an empty cache: the first epoch's cost). Rows beyond the paper
(``BEYOND_PAPER``): DCRM's reselection also weighing feature similarity (``DcrmConfig.feature_weight``).
``--repeats R`` runs all rows R times, round after round, so that a drift in the machine's speed meets every row:
the table's times are the medians over the rounds, and CAESAR / EYOC-style is given per round and as the median.

    .venv/bin/python benchmarks/bench_labeler.py [--pairs 8] [--i-max 5] [--teacher CKPT]
        [--segmenter-checkpoint CKPT] [--layout nuscenes --root runs/synth/nuscenes] [--only "CAESAR,..."]
        [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from results import ResultFile, add_json_argument  # benchmarks/ is on sys.path when a script runs from there

RUNS_ARCHIVE = Path("runs/synth/kitti")
BASELINES = {"EYOC-style": ("eyoc", {}), "feature NN": ("nn", {})}
# beyond the paper: reselection by c exp(lambda s); lambda = 1 / tau is L_rerank's temperature, 100 nearly the NN
BEYOND_PAPER = {
    "DCRM c exp(s / tau)": ("caesar", {"dcrm": {"feature_weight": 1 / 0.7}}),
    "DCRM c exp(100 s)": ("caesar", {"dcrm": {"feature_weight": 100.0}}),
}
PICK_RADIUS_M = 0.6  # the tIR radius
FULL_BATCH_SATR = {"satr": {"query_sample": 0, "training_queries": 0, "reconstruction_sample": 0}}
# rows beside Table 3's: the first epoch (an empty scan cache) and SATR's E- and M-steps over every voxel
COST_ROWS = {"CAESAR (cold cache)": ("caesar", {}), "CAESAR (full-batch SATR)": ("caesar", FULL_BATCH_SATR)}


def rows() -> dict[str, tuple[str, dict[str, Any]]]:
    from pipeline.labeler.caesar import ABLATIONS

    return {name: ("caesar", overrides) for name, overrides in ABLATIONS.items()} | BEYOND_PAPER | COST_ROWS | BASELINES


def bench_pairs(args: dict[str, Any]) -> tuple[Any, list[Any]]:
    """The archive and the first ``pairs`` training pairs of its train split at I ~ U{1..i_max}."""
    from pipeline.archives import open_archive
    from pipeline.pairs import pairs_of_archive

    archive = open_archive(args["layout"], args["root"])
    pairs = pairs_of_archive(archive, archive.sequences("train"), "train", seed=0, i_max=args["i_max"])
    return archive, pairs[: args["pairs"]]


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
    from pipeline.geometry import transform_points
    from pipeline.labeler.base import make_labeler
    from pipeline.labeler.runner import PairLabelingRunner, build_teacher
    from pipeline.metrics import pose_errors

    archive, pairs = bench_pairs(args)
    teacher = build_teacher(args["teacher"], small=True)
    labeler = make_labeler(args["labeler"], args["options"])
    segmenter = cache = None
    if labeler.needs_semantics:
        cache = make_cache(args["cache"], args["segmenter_checkpoint"], teacher.config.voxel_size)
        segmenter = cache.segmenter
    runner = PairLabelingRunner(teacher, labeler, segmenter, cache=cache)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    inliers = total = failed = 0
    rotation_errors, translation_errors, ar_before, ar_after, iterations = [], [], [], [], []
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
            ar_before.append(labels.ar_before)
            ar_after.append(labels.ar_after)
            iterations.append(labels.satr_iterations)
            inliers += int((residual < 0.6).sum())
            total += labels.num_labels
    return {
        "tir": inliers / max(total, 1),
        "labels_per_pair": total / max(len(pairs) - failed, 1),
        "failed": failed,
        "rre_deg": float(np.median(rotation_errors)) if rotation_errors else float("nan"),
        "rte_m": float(np.median(translation_errors)) if translation_errors else float("nan"),
        "ar_before": finite_mean(ar_before),
        "ar_after": finite_mean(ar_after),
        "satr_iterations": float(np.mean(iterations)) if iterations else float("nan"),
        "seconds_per_pair": (time.perf_counter() - start) / len(pairs),
        "stages": {k: v / len(pairs) for k, v in stage_seconds.items()},
        "peak_rss_mb": max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, rss_before) / 1024,
    }


def pick_shares(args: dict[str, Any]) -> dict[str, Any]:
    """Per DCRM setting (``args["dcrm"]``: name -> DcrmConfig overrides), the share of source voxels whose DCRM
    pick lies within PICK_RADIUS_M of its true position, and the same for the feature NN; teacher features."""
    import torch

    torch.set_num_threads(args["threads"])
    from pipeline.geometry import transform_points
    from pipeline.labeler.dcrm import DcrmConfig, pair_cues, reselect
    from pipeline.labeler.inputs import PairInput, prepare_cloud
    from pipeline.labeler.runner import build_teacher

    archive, pairs = bench_pairs(args)
    teacher = build_teacher(args["teacher"], small=True)
    cache = make_cache(args["cache"], args["segmenter_checkpoint"], teacher.config.voxel_size)
    configs = {name: DcrmConfig.model_validate(overrides) for name, overrides in args["dcrm"].items()}
    hits = dict.fromkeys([*configs, "feature NN"], 0)
    total = 0
    for pair in pairs:
        scans = [archive.load(pair.sequence, frame) for frame in (pair.source, pair.target)]
        source, target = (prepare_cloud(scan.points, teacher, None, cues=cache.cues(scan)) for scan in scans)
        moved = transform_points(pair.T_target_source, source.positions.double().numpy())
        total += source.num_voxels
        for index, (name, config) in enumerate(configs.items()):
            matches = reselect(source.features, target.features, pair_cues(PairInput(source, target), config), config)
            chosen = {name: matches.tgt_rows} | ({"feature NN": matches.candidates[:, 0]} if index == 0 else {})
            for key, rows in chosen.items():  # the feature NN is the first candidate of every setting
                distance = np.linalg.norm(target.positions[rows].numpy() - moved[matches.src_rows.numpy()], axis=1)
                hits[key] += int((distance < PICK_RADIUS_M).sum())
    return {name: count / max(total, 1) for name, count in hits.items()}


def finite_mean(values: list[float]) -> float:
    """Mean of the finite values; NaN when none (the baselines run no DCRM, so their AR is NaN)."""
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def archive_root(tmp: Path, root: str | None) -> Path:
    if root is not None:
        return Path(root)
    if RUNS_ARCHIVE.is_dir():
        return RUNS_ARCHIVE
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    sequence = SynthSequence(name="00", split="train", frames=40)
    synthesize(tmp, SynthConfig(seed=3, layouts=("kitti",), sequences=(sequence,)))
    return tmp / "kitti"


def fill_cache(common: dict[str, Any], cache_root: Path) -> tuple[str, int]:
    """The scan cache of every scan the rows read, filled before the rows (steady state: a warm cache); returns
    its root and the number of pairs (fewer than ``--pairs`` where the archive has fewer)."""
    from pipeline.labeler.runner import build_teacher

    archive, pairs = bench_pairs(common)
    voxel_size = build_teacher(common["teacher"], small=True).config.voxel_size
    cache = make_cache(str(cache_root), common["segmenter_checkpoint"], voxel_size)
    for sequence, frame in sorted({(p.sequence, f) for p in pairs for f in (p.source, p.target)}):
        cache.cues(archive.load(sequence, frame))
    intervals = [p.target - p.source for p in pairs]
    distances = [p.distance_m for p in pairs if p.distance_m is not None]
    print(f"{len(pairs)} pairs: I {min(intervals)}..{max(intervals)} (median {np.median(intervals):.0f}), "
          f"{min(distances):.1f}..{max(distances):.1f} m apart (median {np.median(distances):.1f})")  # fmt: skip
    return str(cache_root), len(pairs)


STAGES = ("segment", "describe", "dcrm", "satr", "rls", "select")
HEADER = (f"{'row':<26}{'tIR %':>7}{'labels':>8}{'fail':>5}{'RRE deg':>8}{'RTE m':>7}{'AR bef':>7}{'AR aft':>7}"
          f"{'EM it':>6}{'pick %':>7}{'NN %':>6}{'s/pair':>8}" + "".join(f"{s:>9}" for s in STAGES)
          + f"{'peak MB':>9}")  # fmt: skip


def row_line(name: str, r: dict[str, Any], pick: tuple[float, float] | None) -> str:
    """One table line; ``pick``: the (DCRM pick, feature NN) shares of the row's DCRM setting, None without."""
    cells = "".join(f"{r['stages'].get(s, 0.0):9.2f}" for s in STAGES)
    picks = f"{100 * pick[0]:7.1f}{100 * pick[1]:6.1f}" if pick else f"{'-':>7}{'-':>6}"
    return (f"{name:<26}{100 * r['tir']:7.1f}{r['labels_per_pair']:8.0f}{r['failed']:5d}{r['rre_deg']:8.2f}"
            f"{r['rte_m']:7.2f}{r['ar_before']:7.2f}{r['ar_after']:7.2f}{r['satr_iterations']:6.1f}{picks}"
            f"{r['seconds_per_pair']:8.2f}{cells}{r['peak_rss_mb']:9.0f}")  # fmt: skip


def row_record(name: str, r: dict[str, Any], pick: tuple[float, float] | None) -> dict[str, Any]:
    """The table line of ``row_line`` as a result-file row (rounded as printed; no pick shares: None)."""
    return {
        "row": name,
        "tIR %": round(100 * r["tir"], 1),
        "labels": round(r["labels_per_pair"]),
        "fail": r["failed"],
        "RRE deg": round(r["rre_deg"], 2),
        "RTE m": round(r["rte_m"], 2),
        "AR before": round(r["ar_before"], 2),
        "AR after": round(r["ar_after"], 2),
        "EM it": round(r["satr_iterations"], 1),
        "pick %": round(100 * pick[0], 1) if pick else None,
        "NN %": round(100 * pick[1], 1) if pick else None,
        "s/pair": round(r["seconds_per_pair"], 2),
        **{f"{stage} s": round(r["stages"].get(stage, 0.0), 2) for stage in STAGES},
        "peak MB": round(r["peak_rss_mb"]),
    }


def in_fresh_process(function: Any, task: dict[str, Any]) -> Any:
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
        return pool.submit(function, task).result()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=8)
    parser.add_argument("--i-max", type=int, default=1, help="largest frame interval I; I ~ U{1..i_max} per pair")
    parser.add_argument("--layout", default="kitti", choices=("kitti", "nuscenes"), help="archive layout of --root")
    parser.add_argument("--root", default=None, help=f"archive root (default: {RUNS_ARCHIVE} or a generated one)")
    parser.add_argument("--batch", type=int, default=4, help="pairs per labeler batch (a job's shard: 8 by default)")
    parser.add_argument("--teacher", default=None, help="FCGF checkpoint (default: small random init)")
    parser.add_argument("--segmenter-checkpoint", default=None, help="built-in UNet checkpoint (default: oracle)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--only", default=None, help="comma-separated row names, run in this order")
    parser.add_argument("--cache", default=None, help="scan cache folder kept across runs (default: a temporary one)")
    parser.add_argument(
        "--repeats", type=int, default=1, help="rounds of all rows (times: medians over the rounds; ratios per round)"
    )
    add_json_argument(parser, "bench_labeler")
    args = parser.parse_args()
    result = ResultFile.start("bench_labeler", vars(args))
    if args.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {args.repeats}")
    from pipeline.labeler.base import labeler_config
    from pipeline.labeler.caesar import CaesarConfig, CaesarLabeler

    with tempfile.TemporaryDirectory() as tmp:
        root = archive_root(Path(tmp), args.root)
        table = rows()
        if args.only:  # in the order given
            names = args.only.split(",")
            unknown = [k for k in names if k not in table]
            if unknown:
                parser.error(f"--only: unknown rows {unknown}; valid: {', '.join(table)}")
            table = {k: table[k] for k in names}
        common = {"root": str(root), "layout": args.layout, "pairs": args.pairs, "i_max": args.i_max,
                  "teacher": args.teacher, "segmenter_checkpoint": args.segmenter_checkpoint,
                  "threads": args.threads}  # fmt: skip
        warm_cache, num_pairs = fill_cache(common, Path(args.cache) if args.cache else Path(tmp) / "cache")
        # the DCRM setting of every CAESAR row, each distinct one measured once
        dcrm_of, distinct = {}, {}
        for name, (labeler, options) in table.items():
            config = labeler_config(labeler, options)
            if isinstance(config, CaesarConfig):
                dcrm = CaesarLabeler(config).dcrm_config.model_dump()
                dcrm_of[name] = json.dumps(dcrm, sort_keys=True)
                distinct[dcrm_of[name]] = dcrm
        shares = in_fresh_process(pick_shares, common | {"cache": warm_cache, "dcrm": distinct}) if distinct else {}
        teacher = args.teacher or "small random init"
        semantics = args.segmenter_checkpoint or "oracle"
        title = (f"{num_pairs} pairs of {root} ({args.layout}), I <= {args.i_max}, teacher: {teacher}, "
                 f"F_sem: {semantics}, {args.threads} threads")  # fmt: skip
        print(f"\n{title}\n{HEADER}", flush=True)
        picks = {name: (shares[dcrm_of[name]], shares["feature NN"]) for name in dcrm_of}
        runs: dict[str, list[dict[str, Any]]] = {name: [] for name in table}
        for round_ in range(args.repeats):  # rounds of every row: a drift in the machine's speed hits all rows
            for name, (labeler, options) in table.items():
                cache = str(Path(tmp) / f"cold-cache-{round_}") if "cold cache" in name else warm_cache
                task = common | {"batch": args.batch, "labeler": labeler, "options": options, "cache": cache}
                runs[name].append(in_fresh_process(label_row, task))
                print(row_line(name, runs[name][-1], picks.get(name)), flush=True)
        medians = {name: median_row(runs[name]) for name in table}
        lines = [row_line(name, medians[name], picks.get(name)) for name in table]
    rounds = f", medians of {args.repeats} rounds" if args.repeats > 1 else ""
    print(f"\n{title}{rounds}\n{HEADER}\n" + "\n".join(lines))
    print("F_sem and the saliency come from a warm scan cache except in the cold-cache row; RRE / RTE: medians;")
    print(f"pick % / NN %: source voxels whose DCRM pick / feature NN on the teacher's features is within "
          f"{PICK_RADIUS_M} m of the truth")  # fmt: skip
    cost = []
    for row in ("CAESAR", "CAESAR (cold cache)", "CAESAR (full-batch SATR)"):
        if row in runs and "EYOC-style" in runs:
            ratios = [
                ours["seconds_per_pair"] / eyoc["seconds_per_pair"]
                for ours, eyoc in zip(runs[row], runs["EYOC-style"], strict=True)
            ]
            each = f" (rounds: {', '.join(f'{r:.2f}' for r in ratios)})" if len(ratios) > 1 else ""
            print(f"{row} / EYOC-style time per pair: {np.median(ratios):.2f}x{each}")
            cost.append({"row": row, "time per pair / EYOC-style": round(float(np.median(ratios)), 2)})
    records = [row_record(name, medians[name], picks.get(name)) for name in table]
    result.write({"rows": records, "cost_vs_eyoc": cost, "pairs": num_pairs, "title": title}, args.json)


def median_row(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """A row over its rounds: the labels of the first, the median seconds per pair and per stage, the largest peak
    RSS. Every round labels the same pairs with the same seeds; a round whose labels differ is reported."""
    for run in runs[1:]:
        if (run["tir"], run["labels_per_pair"]) != (runs[0]["tir"], runs[0]["labels_per_pair"]):
            print(f"note: a round's labels differ from the first's (tIR {run['tir']:.4f} vs {runs[0]['tir']:.4f})")
    stages = {stage for run in runs for stage in run["stages"]}
    return runs[0] | {
        "seconds_per_pair": float(np.median([run["seconds_per_pair"] for run in runs])),
        "stages": {stage: float(np.median([run["stages"].get(stage, 0.0) for run in runs])) for stage in stages},
        "peak_rss_mb": max(run["peak_rss_mb"] for run in runs),
    }


if __name__ == "__main__":
    main()
