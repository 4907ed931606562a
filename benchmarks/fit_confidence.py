"""Fit and validate the per-pair label confidence (pipeline.labeler.confidence) on a synthetic archive.

Data: one synthetic HDL-64E train sequence (``--frames`` frames, world seed ``--seed``; ``caesar synth`` with
``--sequences 00:train:<frames>``) written to ``--root`` when it holds no archive yet. Pairs: source frames every
``--stride`` frames, each with targets at the intervals ``--intervals`` (up to 30 frames, 0.9-30 m apart).
Every pair is labeled by each labeler (the EYOC-style baseline, the feature NN, CAESAR with SATR off) with each
teacher (small FCGF random inits of the seeds in ``--teachers``; ``full``: the full-width random init), F_sem the
synthetic world's oracle. One row per (pair, labeler, teacher): the confidence components, the confidence with
the shipped coefficients, and tIR (share of labels within 0.6 m under the ground truth). Each (labeler,
teacher) block is appended to ``--out`` as it finishes, so ``--fit-only`` can fit what is there.

Then: a logistic regression of "tIR >= 50 %" on the components (Newton steps, L2 1e-3, weights kept
non-negative by dropping the most negative component and refitting), evaluated by 2-fold
cross-validation over source frames (a pair's rows are in one fold only): AUROC, Spearman correlation with tIR
and the calibration curve (5 bins of predicted probability). The final fit on all rows prints the coefficients
that ``pipeline/labeler/confidence.py`` ships; ``--fit-only`` refits from an existing ``--out``.

``--real`` instead labels the real pairs of ../shared/data (the HDL-32E pair, the two AV2 sweeps, the
SemanticKITTI scan against copies moved by 1 m / 5 deg and 10 m / 60 deg with 2 cm noise, 70 % of the points)
with the EYOC-style and feature-NN labelers (CAESAR needs an F_sem checkpoint for real scans) and the small
random teacher, and prints confidence, components and tIR per pair.

    .venv/bin/python benchmarks/fit_confidence.py [--root runs/confidence/archive] [--out runs/confidence/rows.csv]
    .venv/bin/python benchmarks/fit_confidence.py --real
"""

from __future__ import annotations

import argparse
import csv
import itertools
import time
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from schemas.labels import CONFIDENCE_COMPONENTS

LABELERS = {"eyoc": {}, "nn": {}, "caesar": {"satr": {"enabled": False}}}  # cheapest first


def label_rows(args: argparse.Namespace) -> None:
    """Label the pairs with every (labeler, teacher) and append each block of rows to ``--out`` as it finishes."""
    import torch

    from pipeline.archives import open_archive
    from pipeline.fcgf import FCGFConfig, ResUNetBN2C
    from pipeline.geometry import transform_points
    from pipeline.labeler.base import make_labeler
    from pipeline.labeler.runner import PairLabelingRunner, build_teacher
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
    segmenter = make_segmenter("oracle")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.unlink(missing_ok=True)
    blocks = [(labeler, teacher) for labeler in LABELERS for teacher in args.teachers]
    for labeler_name, teacher_name in blocks:
        options = LABELERS[labeler_name]
        if teacher_name == "full":
            torch.manual_seed(0)
            teacher = ResUNetBN2C(FCGFConfig()).eval()
        else:
            teacher = build_teacher(None, random_seed=int(teacher_name), small=True)
        labeler = make_labeler(labeler_name, options)
        runner = PairLabelingRunner(teacher, labeler, segmenter if labeler.needs_semantics else None)
        start, rows = time.perf_counter(), []
        for first in range(0, len(pairs), 4):
            for row in runner.label(archive, pairs[first : first + 4]):
                labels, pair = row.labels, row.pair
                tir = float("nan")
                if labels.status == "ok" and labels.num_labels:
                    src = archive.load(pair.sequence, pair.source).points[labels.source_index]
                    tgt = archive.load(pair.sequence, pair.target).points[labels.target_index]
                    residual = np.linalg.norm(transform_points(pair.T_target_source, src) - tgt, axis=1)
                    tir = float(np.mean(residual < 0.6))
                row_values = {"labeler": labeler_name, "teacher": teacher_name, "source": pair.source,
                              "interval": pair.target - pair.source, "distance_m": pair.distance_m,
                              "status": labels.status, "error": labels.error, "tir": tir,
                              "confidence": labels.confidence}  # fmt: skip
                rows.append(row_values | {name: labels.component(name) for name in CONFIDENCE_COMPONENTS})
        new = not out.exists()
        with out.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            if new:
                writer.writeheader()
            writer.writerows(rows)
        seconds = time.perf_counter() - start
        print(f"{labeler_name} / teacher {teacher_name}: {len(pairs)} pairs in {seconds:.0f} s", flush=True)


def real_pairs(folder: Path) -> dict[str, Path]:
    """Folder archives of the real pairs (frame 0 = source, 1 = target, poses.txt giving T_target_source)."""
    import shutil

    from pipeline.geometry import random_rigid, transform_points

    data = Path(__file__).resolve().parents[2] / "shared" / "data"
    koide = data / "hdl32e_pair_koide" / "small_gicp"
    av2 = data / "av2_7fab2350_two_sweeps"
    scan = np.fromfile(data / "semantickitti_scan" / "000000.bin", dtype=np.float32).reshape(-1, 4)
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
    from pipeline.geometry import transform_points
    from pipeline.labeler.base import make_labeler
    from pipeline.labeler.confidence import confidence_line
    from pipeline.labeler.runner import PairLabelingRunner, build_teacher
    from pipeline.pairs import with_ground_truth

    torch.set_num_threads(args.threads)
    teacher = build_teacher(None, random_seed=0, small=True)
    with tempfile.TemporaryDirectory() as tmp:
        for name, root in real_pairs(Path(tmp)).items():
            archive = open_archive("folder", root)
            pair = with_ground_truth(archive.index("pair"), 0, 1)
            for labeler_name in ("eyoc", "nn"):
                [row] = PairLabelingRunner(teacher, make_labeler(labeler_name)).label(archive, [pair])
                labels, tir = row.labels, float("nan")
                if labels.status == "ok" and labels.num_labels:
                    src = archive.load("pair", 0).points[labels.source_index]
                    tgt = archive.load("pair", 1).points[labels.target_index]
                    residual = np.linalg.norm(transform_points(pair.T_target_source, src) - tgt, axis=1)
                    tir = float(np.mean(residual < 0.6))
                print(f"{name:<16} {labeler_name:<7} tIR {100 * tir:5.1f} %  {confidence_line(labels)}", flush=True)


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
        if w[:-1].min() >= 0:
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


def report(name: str, score: np.ndarray, tir: np.ndarray) -> None:
    y = (tir >= 0.5).astype(float)
    rho = spearmanr(score, tir).statistic
    print(f"{name}: {len(y)} rows, {int(y.sum())} with tIR >= 50 %; AUROC {auroc(score, y):.3f}, Spearman {rho:.3f}")
    edges = np.linspace(0, 1, 6)
    for low, high in itertools.pairwise(edges):
        inside = (score >= low) & ((score < high) | (high == 1.0))
        if inside.any():
            print(
                f"  confidence [{low:.1f}, {high:.1f}]: {int(inside.sum()):4d} rows, mean {score[inside].mean():.2f}, "
                f"share with tIR >= 50 % {y[inside].mean():.2f}"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="runs/confidence/archive")
    parser.add_argument("--out", default="runs/confidence/rows.csv")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--stride", type=int, default=6)
    parser.add_argument("--intervals", type=int, nargs="+", default=[1, 3, 10, 20, 30])
    parser.add_argument("--teachers", nargs="+", default=["0", "1", "full"])
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--fit-only", action="store_true", help="refit from the rows in --out")
    parser.add_argument("--real", action="store_true", help="only the check on the real pairs of ../shared/data")
    args = parser.parse_args()
    if args.real:
        check_real_pairs(args)
        return
    out = Path(args.out)
    if not args.fit_only:
        label_rows(args)
    with out.open() as f:
        rows = list(csv.DictReader(f))
    scored = [r for r in rows if r["status"] == "ok" and r["tir"] != "nan"]
    x = np.array([[float(r[name] or 0.0) for name in CONFIDENCE_COMPONENTS] for r in scored])
    tir = np.array([float(r["tir"]) for r in scored])
    source = np.array([int(r["source"]) for r in scored])
    y = (tir >= 0.5).astype(float)
    print(f"{len(rows)} rows, {len(scored)} labeled ({len(rows) - len(scored)} failed)")
    report("shipped confidence", np.array([float(r["confidence"]) for r in scored]), tir)
    fold = (source // args.stride) % 2  # alternate source frames
    held_out = np.zeros(len(y))
    for k in (0, 1):
        w = fit_logistic(x[fold != k], y[fold != k])
        held_out[fold == k] = predict(w, x[fold == k])
    report("2-fold cross-validated refit", held_out, tir)
    for name, column in zip(CONFIDENCE_COMPONENTS, x.T, strict=True):
        print(f"  component {name}: AUROC {auroc(column, y):.3f}, Spearman {spearmanr(column, tir).statistic:.3f}")
    w = fit_logistic(x, y)
    print(f"fit on all rows: COEFFICIENTS = {tuple(round(float(v), 3) for v in w[:-1])}, INTERCEPT = {w[-1]:.3f}")


if __name__ == "__main__":
    main()
