"""A training-run folder as ``caesar train`` leaves it, for the runs routes and the dashboard."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path


def write_training_run(folder: Path) -> None:
    """A run folder as ``caesar train`` leaves it: loop.json (the loop's own records) and the loop's plots."""
    from pipeline.student.loop import LOOP_STATE, EpochRecord
    from pipeline.student.plots import plot_average_rank, plot_inlier_ratio

    folder.mkdir(parents=True)
    records = [
        EpochRecord(
            epoch=e,
            i_max=1 + 2 * e,
            teacher_version=f"demo-e{e:03d}",
            teacher_update="copy" if e == 0 else "ema",
            spd=e > 0,
            pairs=16,
            pairs_ok=15 if e == 0 else 16,
            tir=tir,
            ar_before=ar_before,
            ar_after=ar_after,
            loss_reg=0.9 - 0.1 * e,
            loss_spd=float("nan") if e == 0 else 0.4,  # the first stage trains without SPD
            val_rho1=0.2 + 0.1 * e,
            val_rho5=0.4 + 0.1 * e,
            label_seconds=30.0 + e,
            train_seconds=60.0 + e,
        )
        for e, tir, ar_before, ar_after in ((0, 0.21, 2.99, 2.99), (1, 0.34, 2.71, 2.42), (2, 0.41, 2.52, 2.18))
    ]
    (folder / LOOP_STATE).write_text(json.dumps({"records": [asdict(r) for r in records], "written_at": 0.0}))
    plot_average_rank(records, folder / "average_rank.png", k=5)
    plot_inlier_ratio(records, folder / "label_inlier_ratio.png")
