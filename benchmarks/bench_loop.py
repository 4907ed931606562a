"""The unsupervised loop's rows side by side: test mRR / RR per bin with bootstrap 95 % intervals over pairs, label
tIR and AR per epoch, and each row's wall time.

Every row runs ``caesar train``'s loop (labeling in-process on a local Ray, the student, the EMA teacher) on the
same archive, segmenter, epochs, pairs and seed, in a fresh process, into ``OUT/<row>``; then its best student
(chosen on the validation split) is evaluated on the same test pairs (``--eval-pairs-per-bin`` per bin, RANSAC),
beside FPFH and the random init. The test pairs are the dense sampler's and RANSAC stops early at confidence 0.999
(docs/concepts/evaluation-protocol.md): the demo archive's test sequence is too short for EYOC's sampler, and the
loop's table is measured on these settings. The intervals come from one stratified bootstrap over the test pairs
shared by every row (``pipeline.metrics.bootstrap_recall``), so "Δ mRR" (the row minus CAESAR) is paired.

Rows: CAESAR; EYOC (the EYOC-style labeler with SPD off: the paper's baseline); EYOC-style + SPD (isolates the
labeler); w/o SATR; w/o DCRM; CAESAR and EYOC with seed + 1 (the spread between seeds); CAESAR overlapped
(epoch e + 1 labeled by epoch e's teacher while epoch e trains); CAESAR --min-confidence 0.5. A finished row's
loop (``OUT/<row>/trained.json``) and evaluation are reused, so rows can be run in separate invocations
(``--rows``); give a new ``--out`` when the loop settings change. The scan cache of the train split is filled
before the rows (``caesar cache build``, not timed): every row labels from a warm cache.

    .venv/bin/python benchmarks/bench_loop.py --root runs/demo/archive/kitti \
        --segmenter-checkpoint runs/demo/segmenter/unet.pt [--epochs 4] [--pairs-per-epoch 24] [--rows ...]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from results import ResultFile, add_json_argument  # benchmarks/ is on sys.path when a script runs from there

from pipeline.labeler.caesar import ABLATIONS
from service.cli_demo import DEMO_CAESAR_OPTIONS


@dataclass(frozen=True)
class Row:
    labeler: str
    options: dict[str, Any] = field(default_factory=dict)
    spd: bool = True
    seed_offset: int = 0
    overlap: bool = False
    min_confidence: float = 0.0


def with_caesar(overrides: dict[str, Any]) -> dict[str, Any]:
    """The demo's CAESAR options (its SC2-PCR budget) with a row's top-level overrides."""
    return DEMO_CAESAR_OPTIONS | overrides


ROWS: dict[str, Row] = {
    "CAESAR": Row("caesar", with_caesar({})),
    "EYOC": Row("eyoc", spd=False),
    "EYOC-style + SPD": Row("eyoc"),
    "w/o SATR": Row("caesar", with_caesar(ABLATIONS["w/o SATR"])),
    "w/o DCRM": Row("caesar", with_caesar(ABLATIONS["w/o DCRM"])),
    "CAESAR seed+1": Row("caesar", with_caesar({}), seed_offset=1),
    "EYOC seed+1": Row("eyoc", spd=False, seed_offset=1),
    "CAESAR overlapped": Row("caesar", with_caesar({}), overlap=True),
    "CAESAR min-confidence 0.5": Row("caesar", with_caesar({}), min_confidence=0.5),
}
DEFAULT_ROWS = ("CAESAR", "EYOC", "EYOC-style + SPD", "w/o SATR", "w/o DCRM", "CAESAR seed+1", "EYOC seed+1")


def folder_name(row: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in row).strip("_")


def train_row(task: dict[str, Any]) -> dict[str, Any]:
    """One row's loop in a fresh process (its own local Ray); returns its epoch records and wall time."""
    import torch

    torch.set_num_threads(task["threads"])
    from pipeline.fcgf import SMALL_FCGF
    from pipeline.student.loop import LoopConfig
    from pipeline.student.spd import SpdConfig
    from pipeline.student.trainer import StudentConfig
    from pipeline.supervised import AugmentConfig
    from schemas.jobs import JobSpec, PairSelection, SegmenterSpec, TeacherSpec
    from service.cli_train import TrainingRun, run_training

    row = Row(**task["row"])
    out = Path(task["out"])
    seed = task["seed"] + row.seed_offset
    spec = JobSpec(
        archive_root=task["root"],
        pairs=PairSelection(protocol="train", split="train", max_pairs=task["pairs_per_epoch"]),
        teacher=TeacherSpec(version="set-per-epoch"),
        segmenter=SegmenterSpec(name="unet", checkpoint=task["segmenter_checkpoint"]),
        labeler=row.labeler,
        labeler_options=row.options,
        store=str(out / "store"),
        cache=task["cache"],  # one scan cache for every row: F_sem does not depend on the row
        shard_size=4,
    )
    config = LoopConfig(
        epochs=task["epochs"],
        i_end=task["i_end"],
        student=StudentConfig(
            fcgf=SMALL_FCGF,
            spd=SpdConfig(enabled=row.spd),
            augment=AugmentConfig(max_yaw_deg=task["max_yaw_deg"]),
            seed=seed,
            min_confidence=row.min_confidence,
        ),
        passes=task["passes"],
        val_pairs_per_bin=task["val_pairs_per_bin"],
        run_name=folder_name(task["name"]),
        overlap=row.overlap,
    )
    records = run_training(TrainingRun(spec, out, config, workers=task["workers"]))
    # the epochs' own wall times: a loop resumed after an interruption still counts every epoch once
    return {"records": [asdict(r) for r in records], "loop_seconds": sum(r.wall_seconds for r in records)}


def evaluate(root: str, features: str, pairs_per_bin: int, iterations: int, seed: int) -> dict[str, Any]:
    """Test-split registration of one feature set: per-pair (distance, success) in the pairs' order."""
    from pipeline.archives import open_archive
    from pipeline.evaluate import EvalConfig, run_evaluation
    from pipeline.pairs import pairs_of_archive
    from pipeline.registration import RansacConfig

    archive = open_archive("kitti", root)
    test = pairs_of_archive(archive, archive.sequences("test"), "eval", seed=seed, sampler="dense")
    config = EvalConfig(
        sampler="dense",
        features=features,
        ransac=RansacConfig(max_iterations=iterations, confidence=0.999),
        max_pairs_per_bin=pairs_per_bin,
        seed=seed,
    )
    start = time.perf_counter()
    report = run_evaluation(archive, test, config, progress=False)
    return {
        "pairs": [(p.sequence, p.source, p.target) for p in report.pairs],
        "distance_m": [p.distance_m for p in report.pairs],
        "success": [bool(p.success) for p in report.pairs],
        "eval_seconds": time.perf_counter() - start,
    }


def run_row(name: str, args: argparse.Namespace) -> dict[str, Any]:
    """The row's loop (``trained.json``, reused when present; an interrupted loop resumes its run folder), then its
    evaluation at this invocation's test settings (``eval-<pairs per bin>-<iterations>.json``, reused too)."""
    out = Path(args.out) / folder_name(name)
    trained = out / "trained.json"
    if not trained.exists():
        task = {
            "name": name, "row": asdict(ROWS[name]), "out": str(out), "root": str(Path(args.root).resolve()),
            "segmenter_checkpoint": str(Path(args.segmenter_checkpoint).resolve()),
            "cache": str(Path(args.out).resolve() / "cache"),
            "epochs": args.epochs, "i_end": args.i_end, "pairs_per_epoch": args.pairs_per_epoch, "seed": args.seed,
            "val_pairs_per_bin": args.val_pairs_per_bin, "workers": args.workers, "threads": args.threads,
            "passes": args.passes, "max_yaw_deg": args.max_yaw_deg,
        }  # fmt: skip
        with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
            trained.write_text(json.dumps(pool.submit(train_row, task).result(), indent=1))
    result = dict(json.loads(trained.read_text()))
    evaluation = out / f"eval-{args.eval_pairs_per_bin}-{args.max_iterations}.json"
    if not evaluation.exists():
        best = out / "checkpoints" / "best.pt"
        found = evaluate(args.root, str(best), args.eval_pairs_per_bin, args.max_iterations, args.seed)
        evaluation.write_text(json.dumps(found, indent=1))
    return result | json.loads(evaluation.read_text()) | {"random_init": str(out / "teachers" / "teacher-e000.pt")}


def baseline(name: str, features: str, args: argparse.Namespace) -> dict[str, Any]:
    done = Path(args.out) / f"{folder_name(name)}-{args.eval_pairs_per_bin}-{args.max_iterations}.json"
    if done.exists():
        return dict(json.loads(done.read_text()))
    result = evaluate(args.root, features, args.eval_pairs_per_bin, args.max_iterations, args.seed)
    done.write_text(json.dumps(result, indent=1))
    return result


def table_rows(results: dict[str, dict[str, Any]], resamples: int) -> list[dict[str, str]]:
    """Per row: mRR [95 % CI], Δ mRR vs the first row [CI], RR per bin [CI], tIR / AR per epoch, times (as text)."""
    from pipeline.metrics import DISTANCE_BINS, bootstrap_recall, summarize

    names = list(results)
    pairs = [tuple(p) for p in results[names[0]]["pairs"]]  # tuples when just evaluated, lists read from JSON
    for name in names:
        if [tuple(p) for p in results[name]["pairs"]] != pairs:
            raise ValueError(f"row {name!r} was evaluated on other test pairs than {names[0]!r}")
    distances = results[names[0]]["distance_m"]
    success = np.array([results[n]["success"] for n in names])
    intervals = bootstrap_recall(distances, success, resamples=resamples)
    counts = [sum(low <= d < high for d in distances) for low, high in DISTANCE_BINS]
    bins = [f"[{low},{high}) n={n}" for (low, high), n in zip(DISTANCE_BINS, counts, strict=True)]
    summaries = {n: summarize(distances, results[n]["success"], [0.0] * len(distances), [0.0] * len(distances))
                 for n in names}  # fmt: skip
    mrr = {n: float(s.mrr or 0.0) for n, s in summaries.items()}
    rows = []
    for r, name in enumerate(names):
        res = results[name]
        low, high = intervals.mrr[r]
        d_low, d_high = intervals.mrr_difference[r]
        row = {"row": name, "mRR [95 % CI]": f"{100 * mrr[name]:.1f} [{100 * low:.1f}, {100 * high:.1f}]"}
        row[f"Δ mRR vs {names[0]} [CI]"] = (
            "-" if r == 0 else f"{100 * (mrr[name] - mrr[names[0]]):+.1f} [{100 * d_low:+.1f}, {100 * d_high:+.1f}]"
        )
        for label, b, ci in zip(bins, summaries[name].per_bin, intervals.per_bin[r], strict=True):
            missing = b.rr is None or ci is None
            row[label] = "-" if missing else f"{100 * b.rr:.0f} [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"
        records = res.get("records", [])
        row["label tIR % per epoch"] = ", ".join(f"{100 * e['tir']:.0f}" for e in records) or "-"
        row["AR after SATR per epoch"] = (
            ", ".join("-" if e["ar_after"] != e["ar_after"] else f"{e['ar_after']:.2f}" for e in records) or "-"
        )
        row["loop min"] = f"{res['loop_seconds'] / 60:.1f}" if "loop_seconds" in res else "-"
        row["eval min"] = f"{res['eval_seconds'] / 60:.1f}"
        rows.append(row)
    return rows


def format_table(rows: list[dict[str, str]]) -> str:
    """The rows as a Markdown table."""
    lines = ["| " + " | ".join(rows[0]) + " |", "|---" * len(rows[0]) + "|"]
    return "\n".join(lines + ["| " + " | ".join(row.values()) + " |" for row in rows])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="runs/demo/archive/kitti", help="KITTI-layout archive (train/val/test)")
    parser.add_argument("--segmenter-checkpoint", default="runs/demo/segmenter/unet.pt")
    parser.add_argument("--out", default="runs/bench_loop")
    parser.add_argument("--rows", default=",".join(DEFAULT_ROWS), help=f"comma-separated, of: {', '.join(ROWS)}")
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--i-end", type=int, default=5)
    parser.add_argument("--pairs-per-epoch", type=int, default=24)
    parser.add_argument("--passes", type=int, default=1, help="student passes over each labeled epoch")
    parser.add_argument("--max-yaw-deg", type=float, default=180.0, help="the student's source yaw augmentation")
    parser.add_argument("--val-pairs-per-bin", type=int, default=4, help="validation pairs per bin (best.pt)")
    parser.add_argument("--eval-pairs-per-bin", type=int, default=10)
    parser.add_argument("--max-iterations", type=int, default=1_000_000, help="RANSAC iterations of the evaluation")
    parser.add_argument("--workers", type=int, default=None, help="labeler actors (default: one per CPU)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads of the trainer")
    parser.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples")
    parser.add_argument("--seed", type=int, default=0)
    add_json_argument(parser, "bench_loop")
    args = parser.parse_args()
    result = ResultFile.start("bench_loop", vars(args))
    for path, what in ((args.root, "--root"), (args.segmenter_checkpoint, "--segmenter-checkpoint")):
        if not Path(path).exists():
            parser.error(f"{what} {path} does not exist (`make demo` builds the default archive and segmenter)")
    rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    unknown = sorted(set(rows) - set(ROWS))
    if unknown:
        parser.error(f"--rows: unknown {unknown}; known: {list(ROWS)}")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    # steady state for every row: F_sem and the saliency of the train split cached first (resumable, not timed)
    cache = ["cache", "build", "--archive-root", args.root, "--cache-root", str(Path(args.out) / "cache"),
             "--segmenter-checkpoint", args.segmenter_checkpoint]  # fmt: skip
    subprocess.run([sys.executable, "-c", "from service.cli import app; app()", *cache], check=True)
    results: dict[str, dict[str, Any]] = {}
    for name in rows:
        results[name] = run_row(name, args)
        print(f"done {name}: {results[name].get('loop_seconds', 0) / 60:.1f} min loop", flush=True)
    first = results[rows[0]]
    results["FPFH"] = baseline("FPFH", "fpfh", args)
    results["random init"] = baseline("random init", first["random_init"], args)
    records = table_rows(results, args.resamples)
    table = format_table(records)
    setting = (
        f"{args.epochs} epochs x {args.pairs_per_epoch} pairs, I_max 1 -> {args.i_end}, small FCGF, seed {args.seed}, "
        f"{args.passes} student passes per labeled epoch, yaw augmentation {args.max_yaw_deg:g} deg, "
        f"{args.val_pairs_per_bin} validation pairs per bin; "
        f"test: {args.eval_pairs_per_bin} pairs per bin, RANSAC {args.max_iterations} iterations; "
        f"95 % stratified bootstrap over test pairs ({args.resamples} resamples)"
    )
    print(f"\n{setting}\n{table}")
    (Path(args.out) / "bench_loop.md").write_text(f"{setting}\n\n{table}\n")
    result.write({"rows": records, "setting": setting}, args.json)


if __name__ == "__main__":
    main()
