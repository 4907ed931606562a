"""The run's PNG plots: RR per distance bin next to the baselines, AR before/after SATR, tIR and the validation
feature-match recall over epochs."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.metrics import RecallSummary
from pipeline.student.loop import EpochRecord


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def plot_recall_bars(summaries: Mapping[str, RecallSummary], path: str | Path, title: str = "") -> None:
    """Grouped bars: RR (%) per distance bin, one colour per method, mRR in the legend."""
    plt = _pyplot()
    names = list(summaries)
    bins = [b.label for b in next(iter(summaries.values())).per_bin]
    width = 0.8 / max(len(names), 1)
    fig, ax = plt.subplots(figsize=(8, 4))
    for k, name in enumerate(names):
        summary = summaries[name]
        values = [100 * (b.rr or 0.0) for b in summary.per_bin]
        mrr = "-" if summary.mrr is None else f"{100 * summary.mrr:.1f}"
        ax.bar(np.arange(len(bins)) + k * width, values, width, label=f"{name} (mRR {mrr})")
    ax.set_xticks(np.arange(len(bins)) + width * (len(names) - 1) / 2, bins)
    ax.set_xlabel("distance bin (m)")
    ax.set_ylabel("RR (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title or "Registration recall per distance bin")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_average_rank(records: Sequence[EpochRecord], path: str | Path, k: int) -> None:
    """The paper's "Average Rank During Training": AR of the teacher's labels before and after SATR.

    The axis spans the ranks 1 (every label its nearest neighbour) to ``k`` (DCRM's K candidates), with chance,
    (K + 1) / 2, marked: scaled to the data, 2.983-2.995 would look like a trend.
    """
    plt = _pyplot()
    epochs = [r.epoch for r in records]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(epochs, [r.ar_before for r in records], "o-", label="AR before SATR")
    ax.plot(epochs, [r.ar_after for r in records], "s-", label="AR after SATR")
    ax.axhline((k + 1) / 2, color="grey", linestyle="--", linewidth=1, label=f"chance, (K + 1) / 2 = {(k + 1) / 2:g}")
    ax.set_ylim(1, k)
    ax.set_xticks(epochs)
    ax.set_xlabel("epoch")
    ax.set_ylabel("average rank (1 = nearest neighbour)")
    ax.set_title("Average rank during training")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_inlier_ratio(records: Sequence[EpochRecord], path: str | Path) -> None:
    """tIR (the labels' inlier ratio under ground truth, monitoring only) over epochs."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r.epoch for r in records], [100 * r.tir for r in records], "o-")
    ax.set_xticks([r.epoch for r in records])
    ax.set_xlabel("epoch")
    ax.set_ylabel("label inlier ratio tIR (%)")
    ax.set_title("Pseudo-label inlier ratio during training")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_validation_recall(records: Sequence[EpochRecord], path: str | Path) -> None:
    """The student's validation feature-match recall rho_1 / rho_5 after each epoch (what picks best.pt)."""
    plt = _pyplot()
    epochs = [r.epoch for r in records]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(epochs, [100 * r.val_rho1 for r in records], "o-", label="rho_1 (top-1)")
    ax.plot(epochs, [100 * r.val_rho5 for r in records], "s-", label="rho_5 (top-5)")
    ax.set_ylim(bottom=0)
    ax.set_xticks(epochs)
    ax.set_xlabel("epoch")
    ax.set_ylabel("validation feature-match recall (%)")
    ax.set_title("The student on the validation split")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
