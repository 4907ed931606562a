"""Fit and validate the per-pair label confidence (pipeline.labeler.confidence) on a synthetic archive.

Data: one synthetic HDL-64E train sequence (``--frames`` frames, world seed ``--seed``; ``caesar synth`` with
``--sequences 00:train:<frames>``) written to ``--root`` when it holds no archive yet. Pairs: source frames every
``--stride`` frames, each with targets at the intervals ``--intervals`` (up to 30 frames, 0.9-30 m apart).
Every pair is labeled by each labeler (the EYOC-style baseline, the feature NN, CAESAR with SATR off) with each
teacher of ``--teachers``: a number is a small FCGF random init of that seed (kind "random"), ``full`` the
full-width random init of seed 0 (kind "random"), ``KIND=PATH`` (e.g. ``weak=runs/sup/epoch_1.pt``) or a bare
``PATH`` (kind "checkpoint") an FCGF checkpoint; F_sem is the synthetic world's oracle. One row per (pair,
labeler, teacher): the confidence components, the confidence as labeled, and tIR (share of labels within 0.6 m
under the ground truth). Each (labeler, teacher) block is appended to ``--out`` as it finishes; blocks already
in ``--out`` are skipped (so a run resumes, and new teachers add rows to old ones; the pairs must match).

Then: the confidence with the coefficients ``pipeline/labeler/confidence.py`` ships (recomputed from the
components), and a logistic regression of "tIR >= 50 %" on the components (Newton steps, L2 1e-3, weights kept
non-negative by dropping the most negative component and refitting), evaluated by 2-fold cross-validation over
source frames (a pair's rows are in one fold only): AUROC with its counts of positives / negatives, Spearman
correlation with tIR and the calibration curve (5 bins of predicted probability), pooled and per teacher kind,
teacher and labeler. The final fit on all rows prints the coefficients to ship; ``--fit-only`` refits from an
existing ``--out``.

``--real`` instead labels the real pairs of tests/data (the HDL-32E pair, the two AV2 sweeps, the
SemanticKITTI scan against copies moved by 1 m / 5 deg and 10 m / 60 deg with 2 cm noise, 70 % of the points)
with the EYOC-style and feature-NN labelers (CAESAR needs an F_sem checkpoint for real scans) and each teacher
of ``--teachers`` (default: the small random init of seed 0), and prints confidence, components and tIR per pair.

    .venv/bin/python benchmarks/fit_confidence.py [--root runs/confidence/archive] [--out runs/confidence/rows.csv]
        [--teachers 0 1 weak=runs/sup/epoch_1.pt trained=runs/sup/last.pt]
    .venv/bin/python benchmarks/fit_confidence.py --real [--teachers 0 trained=runs/sup/last.pt]
"""

from __future__ import annotations

import argparse
import csv
import itertools
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.stats import spearmanr

from schemas.labels import CONFIDENCE_COMPONENTS, PairLabels
from schemas.scan import ScanPair

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for the real samples
from tests.samples import SAMPLES

if TYPE_CHECKING:
    from pipeline.archives.base import Archive
    from pipeline.fcgf import ResUNetBN2C

LABELERS = {"eyoc": {}, "nn": {}, "caesar": {"satr": {"enabled": False}}}  # cheapest first
MIN_CLASS_ROWS = 5  # a labeler gets its own model with this many rows with tIR >= 50 % and as many below


def teacher_kind(spec: str) -> str:
    """ "random" for a seed or ``full``, KIND for ``KIND=PATH``, "checkpoint" for a bare path."""
    if spec.isdigit() or spec == "full":
        return "random"
    kind, _, path = spec.partition("=")
    return kind if path else "checkpoint"


def load_teacher(spec: str) -> ResUNetBN2C:
    """The teacher a ``--teachers`` entry names (see the module docstring), in eval mode."""
    from pipeline.labeler.runner import build_teacher

    if spec.isdigit():
        return build_teacher(None, random_seed=int(spec), small=True)
    if spec == "full":
        return build_teacher(None, random_seed=0)
    kind, _, path = spec.partition("=")
    return build_teacher(path or kind)


def tir_of(archive: Archive, pair: ScanPair, labels: PairLabels) -> float:
    """Share of the labels within 0.6 m under the ground truth (NaN for a failed or empty row)."""
    from pipeline.geometry import transform_points

    if labels.status != "ok" or not labels.num_labels:
        return float("nan")
    src = archive.load(pair.sequence, pair.source).points[labels.source_index]
    tgt = archive.load(pair.sequence, pair.target).points[labels.target_index]
    residual = np.linalg.norm(transform_points(pair.T_target_source, src) - tgt, axis=1)
    return float(np.mean(residual < 0.6))


def label_rows(args: argparse.Namespace) -> None:
    """Label the pairs with every (labeler, teacher) not yet in ``--out`` and append each block as it finishes."""
    import torch

    from pipeline.archives import open_archive
    from pipeline.labeler.base import make_labeler
    from pipeline.labeler.runner import PairLabelingRunner
    from pipeline.pairs import with_ground_truth
    from pipeline.segmentation.base import make_segmenter
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    torch.set_num_threads(args.threads)
    root = Path(args.root)
    if not (root / "kitti").is_dir():
        sequence = SynthSequence(name="00", split="train", frames=args.frames)
        synthesize(root, SynthConfig(seed=args.seed, layouts=("kitti",), sequences=(sequence,)))
    archive = open_archive("kitti", root / "kitti")
    index = archive.index("00")
    pairs = [
        with_ground_truth(index, s, s + i)
        for s in range(0, args.frames, args.stride)
        for i in args.intervals
        if s + i < args.frames
    ]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    existing = read_rows(out) if out.exists() else []
    if existing and {(int(r["source"]), int(r["interval"])) for r in existing} != {
        (p.source, p.target - p.source) for p in pairs
    }:
        raise SystemExit(f"{out} holds rows of other pairs (another --frames / --stride / --intervals)")
    done = {(r["labeler"], r["teacher"]) for r in existing}
    segmenter = make_segmenter("oracle")
    for teacher_name in args.teachers:
        teacher = load_teacher(teacher_name)
        for labeler_name, options in LABELERS.items():
            if (labeler_name, teacher_name) in done:
                continue
            labeler = make_labeler(labeler_name, options)
            runner = PairLabelingRunner(teacher, labeler, segmenter if labeler.needs_semantics else None)
            start, rows = time.perf_counter(), []
            for first in range(0, len(pairs), 4):
                for row in runner.label(archive, pairs[first : first + 4]):
                    labels, pair = row.labels, row.pair
                    row_values = {"labeler": labeler_name, "teacher": teacher_name, "source": pair.source,
                                  "interval": pair.target - pair.source, "distance_m": pair.distance_m,
                                  "status": labels.status, "error": labels.error,
                                  "tir": tir_of(archive, pair, labels), "confidence": labels.confidence}  # fmt: skip
                    rows.append(row_values | {name: labels.component(name) for name in CONFIDENCE_COMPONENTS})
            new = not out.exists()
            with out.open("a", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=list(rows[0]))
                if new:
                    writer.writeheader()
                writer.writerows(rows)
            seconds = time.perf_counter() - start
            print(f"{labeler_name} / teacher {teacher_name}: {len(pairs)} pairs in {seconds:.0f} s", flush=True)


def read_rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def real_pairs(folder: Path) -> dict[str, Path]:
    """Folder archives of the real pairs (frame 0 = source, 1 = target, poses.txt giving T_target_source)."""
    import shutil

    from pipeline.geometry import random_rigid, transform_points

    koide = SAMPLES / "hdl32e_pair_koide" / "small_gicp"
    av2 = SAMPLES / "av2_7fab2350_two_sweeps"
    scan = np.fromfile(SAMPLES / "semantickitti_scan" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    rng = np.random.default_rng(0)
    made: dict[str, Path] = {}

    def archive(name: str, files: tuple[Path | np.ndarray, Path | np.ndarray], T: np.ndarray) -> None:
        root = folder / name / "pair"
        root.mkdir(parents=True)
        for k, item in enumerate(files):
            if isinstance(item, Path):
                shutil.copy(item, root / f"{k}{item.suffix}")
            else:
                item.astype(np.float32).tofile(root / f"{k}.bin")
        rows = [T[:3].ravel(), np.eye(4)[:3].ravel()]
        (root / "poses.txt").write_text("".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in rows))
        made[name] = folder / name

    archive("hdl32e", (koide / "source.ply", koide / "target.ply"), np.loadtxt(koide / "T_target_source.txt"))
    av2_files = (
        av2 / "derived_315966265360032000_xyzi_float32.bin",
        av2 / "derived_315966265259836000_xyzi_float32.bin",
    )
    archive("av2", av2_files, np.loadtxt(av2 / "derived_T_sweep0_sweep1.txt"))
    for name, (angle, shift) in {"kitti-moved-1m": (5.0, 1.0), "kitti-moved-10m": (60.0, 10.0)}.items():
        T = random_rigid(rng, angle, shift)
        moved = transform_points(T, scan[:, :3].astype(np.float64)) + rng.normal(scale=0.02, size=(len(scan), 3))
        keep = rng.random(len(scan)) < 0.7
        archive(name, (scan, np.c_[moved, scan[:, 3]][keep]), T)
    return made


def check_real_pairs(args: argparse.Namespace) -> None:
    import tempfile

    import torch

    from pipeline.archives import open_archive
    from pipeline.labeler.base import make_labeler
    from pipeline.labeler.confidence import confidence_line
    from pipeline.labeler.runner import PairLabelingRunner
    from pipeline.pairs import with_ground_truth

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        archives = real_pairs(Path(tmp))
        for teacher_name in args.teachers:
            teacher = load_teacher(teacher_name)
            for name, root in archives.items():
                archive = open_archive("folder", root)
                pair = with_ground_truth(archive.index("pair"), 0, 1)
                for labeler_name in ("eyoc", "nn"):
                    [row] = PairLabelingRunner(teacher, make_labeler(labeler_name)).label(archive, [pair])
                    tir = tir_of(archive, pair, row.labels)
                    print(
                        f"{teacher_name:<10} {name:<16} {labeler_name:<7} tIR {100 * tir:5.1f} %  "
                        f"{confidence_line(row.labels)}",
                        flush=True,
                    )


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1e-3, steps: int = 50) -> np.ndarray:
    """(D + 1,) weights, intercept last, of a logistic regression by Newton's method, with non-negative weights.

    Every component is built so that higher means better labels, so a negative weight can only come from the
    range the training pairs cover (and would invert the confidence outside it): the most negative component
    is dropped (weight 0) and the rest refitted until none is negative.
    """
    keep = list(range(x.shape[1]))
    while True:
        a = np.hstack([x[:, keep], np.ones((len(x), 1))])
        w = np.zeros(a.shape[1])
        for _ in range(steps):
            p = 1.0 / (1.0 + np.exp(-a @ w))
            gradient = a.T @ (p - y) + l2 * w
            hessian = (a * (p * (1 - p))[:, None]).T @ a + l2 * np.eye(len(w))
            w -= np.linalg.solve(hessian, gradient)
        if not keep or w[:-1].min() >= 0:
            break
        keep.pop(int(np.argmin(w[:-1])))
    full = np.zeros(x.shape[1] + 1)
    full[keep], full[-1] = w[:-1], w[-1]
    return full


def predict(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-(x @ w[:-1] + w[-1])))


def auroc(score: np.ndarray, y: np.ndarray) -> float:
    """Probability that a positive scores above a negative (ties count half)."""
    pos, neg = score[y == 1], score[y == 0]
    if not len(pos) or not len(neg):
        return float("nan")
    greater = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(greater / (len(pos) * len(neg)))


def summary(score: np.ndarray, tir: np.ndarray) -> str:
    """Rows, positives / negatives (tIR >= 50 %), AUROC, Spearman with tIR, mean score against share good."""
    y = (tir >= 0.5).astype(float)
    varies = len(np.unique(score)) > 1 and len(np.unique(tir)) > 1
    rho = spearmanr(score, tir).statistic if varies else float("nan")
    return (
        f"{len(y):4d} rows ({int(y.sum())} with tIR >= 50 % / {int(len(y) - y.sum())} below): "
        f"AUROC {auroc(score, y):.3f}, Spearman {rho:.3f}, mean {score.mean():.2f} vs share good {y.mean():.2f}"
    )


def report(name: str, score: np.ndarray, tir: np.ndarray, groups: dict[str, np.ndarray]) -> None:
    """The pooled summary and calibration curve (5 bins of the score), then a summary per value of each group."""
    y = (tir >= 0.5).astype(float)
    print(f"{name}: {summary(score, tir)}")
    for low, high in itertools.pairwise(np.linspace(0, 1, 6)):
        inside = (score >= low) & ((score < high) | (high == 1.0))
        if inside.any():
            print(
                f"  confidence [{low:.1f}, {high:.1f}]: {int(inside.sum()):4d} rows, mean {score[inside].mean():.2f}, "
                f"share with tIR >= 50 % {y[inside].mean():.2f}"
            )
    for group, values in groups.items():
        for value in dict.fromkeys(values):
            inside = values == value
            print(f"  {group} {value}: {summary(score[inside], tir[inside])}")


def fit_models(x: np.ndarray, y: np.ndarray, labeler: np.ndarray) -> dict[str, np.ndarray]:
    """The pooled model (key "") and one per labeler with MIN_CLASS_ROWS rows on each side of tIR 50 %."""
    models = {"": fit_logistic(x, y)}
    for name in dict.fromkeys(labeler):
        inside = labeler == name
        if name and min(y[inside].sum(), len(y[inside]) - y[inside].sum()) >= MIN_CLASS_ROWS:
            models[name] = fit_logistic(x[inside], y[inside])
    return models


def predict_models(models: dict[str, np.ndarray], x: np.ndarray, labeler: np.ndarray) -> np.ndarray:
    """Each row scored by its labeler's model, or by the pooled one where its labeler has none."""
    scores = np.zeros(len(x))
    for name in dict.fromkeys(labeler):
        inside = labeler == name
        scores[inside] = predict(models.get(name, models[""]), x[inside])
    return scores


def held_out(x: np.ndarray, y: np.ndarray, labeler: np.ndarray, fold: np.ndarray) -> np.ndarray:
    """Each row's score by the models fitted on the rows of the other folds."""
    predicted = np.zeros(len(y))
    for k in np.unique(fold):
        models = fit_models(x[fold != k], y[fold != k], labeler[fold != k])
        predicted[fold == k] = predict_models(models, x[fold == k], labeler[fold == k])
    return predicted


def main() -> None:
    from pipeline.labeler.confidence import COEFFICIENTS, INTERCEPT, combine

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="runs/confidence/archive")
    parser.add_argument("--out", default="runs/confidence/rows.csv")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--stride", type=int, default=6)
    parser.add_argument("--intervals", type=int, nargs="+", default=[1, 3, 10, 20, 30])
    parser.add_argument("--teachers", nargs="+", default=None, help="seeds, full, KIND=PATH or PATH (see above)")
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--fit-only", action="store_true", help="refit from the rows in --out")
    parser.add_argument("--real", action="store_true", help="only the check on the real pairs of tests/data")
    args = parser.parse_args()
    if args.real:
        args.teachers = args.teachers or ["0"]
        check_real_pairs(args)
        return
    args.teachers = args.teachers or ["0", "1", "full"]
    out = Path(args.out)
    if not args.fit_only:
        label_rows(args)
    rows = read_rows(out)
    scored = [r for r in rows if r["status"] == "ok" and r["tir"] != "nan"]
    x = np.array([[float(r[name] or 0.0) for name in CONFIDENCE_COMPONENTS] for r in scored])
    tir = np.array([float(r["tir"]) for r in scored])
    y = (tir >= 0.5).astype(float)
    kind = np.array([teacher_kind(r["teacher"]) for r in scored])
    labeler = np.array([r["labeler"] for r in scored])
    groups = {
        "teacher kind": kind,
        "teacher": np.array([r["teacher"] for r in scored]),
        "labeler": labeler,
        "labeler / teacher kind": np.array([f"{name} / {k}" for name, k in zip(labeler, kind, strict=True)]),
    }
    print(f"{len(rows)} rows, {len(scored)} labeled ({len(rows) - len(scored)} failed)")
    # the shipped coefficients, recomputed from the components (a row without components has confidence 0)
    shipped = np.array([combine(dict(zip(CONFIDENCE_COMPONENTS, v, strict=True))) if r["fit"] else 0.0
                        for r, v in zip(scored, x, strict=True)])  # fmt: skip
    print(f"shipped: COEFFICIENTS = {COEFFICIENTS}, INTERCEPT = {INTERCEPT}")
    report("shipped coefficients", shipped, tir, groups)
    sources = np.unique([int(r["source"]) for r in scored])
    fold = np.array([int(np.searchsorted(sources, int(r["source"]))) % 2 for r in scored])  # alternate sources
    pooled = held_out(x, y, np.full(len(y), ""), fold)
    report("one pooled model, 2-fold cross-validated (folds of source frames)", pooled, tir, groups)
    if len(np.unique(kind)) > 1:
        left_out = held_out(x, y, np.full(len(y), ""), kind)
        report("one pooled model, fitted leaving one teacher kind out", left_out, tir, {"teacher kind": kind})
    # not shipped: a model per labeler (it leans on consensus, which is much lower on real scans' many proposals)
    report("a model per labeler, 2-fold cross-validated", held_out(x, y, labeler, fold), tir, groups)
    for name, column in zip(CONFIDENCE_COMPONENTS, x.T, strict=True):
        print(f"  component {name}: AUROC {auroc(column, y):.3f}, Spearman {spearmanr(column, tir).statistic:.3f}")
    for name, w in fit_models(x, y, labeler).items():
        coefficients = tuple(round(float(v), 3) for v in w[:-1])
        print(f"fit on all rows of {name or 'all labelers'}: COEFFICIENTS = {coefficients}, INTERCEPT = {w[-1]:.3f}")
    report("pooled fit on all rows (in sample)", predict(fit_logistic(x, y), x), tir, {"labeler": labeler})


if __name__ == "__main__":
    main()
