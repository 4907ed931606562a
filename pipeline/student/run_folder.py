"""What a student run leaves in its folder, shared by the loop and ``caesar fit``: epochs.csv and the JSON
record of finished epochs, TensorBoard scalars, best.pt chosen on the validation split, the EMA teacher's step."""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from pipeline.atomic import atomic_path
from pipeline.fcgf import ResUNetBN2C
from pipeline.student.ema import copy_into, ema_update, parameter_distance

EPOCHS_CSV = "epochs.csv"


def write_records(out: Path, state_file: str, records: Sequence[Any]) -> None:
    """epochs.csv and ``state_file`` (the finished epochs a resumed run reads back), each written atomically."""
    rows = [asdict(r) for r in records]
    with atomic_path(out / EPOCHS_CSV) as tmp, tmp.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    with atomic_path(out / state_file) as tmp:
        tmp.write_text(json.dumps({"records": rows, "written_at": time.time()}, indent=1))


def read_records(out: Path, state_file: str) -> list[dict[str, Any]]:
    path = out / state_file
    return list(json.loads(path.read_text())["records"]) if path.exists() else []


def log_tensorboard(out: Path, record: Any) -> None:
    """The record's finite numbers as scalars at step ``record.epoch`` (under OUT/tensorboard)."""
    from tensorboardX import SummaryWriter

    with SummaryWriter(str(out / "tensorboard")) as writer:
        for name, value in asdict(record).items():
            numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
            if numeric and name != "epoch" and math.isfinite(value):
                writer.add_scalar(name, value, record.epoch)


def select_best(checkpoints: Path, records: Sequence[Any]) -> Path:
    """best.pt = the student epoch with the highest validation rho_5 (ties: the later epoch); the last epoch
    when no epoch has a validation score (an archive without validation pairs)."""
    scored = [r for r in records if not math.isnan(r.val_rho5)]
    best = max(scored, key=lambda r: (r.val_rho5, r.epoch)) if scored else records[-1]
    source = checkpoints / f"student-e{best.epoch:03d}.pt"
    with atomic_path(checkpoints / "best.pt") as tmp:
        tmp.write_bytes(source.read_bytes())
    return checkpoints / "best.pt"


@torch.no_grad()
def update_teacher(teacher: ResUNetBN2C, student: ResUNetBN2C, copy: bool, decay: float) -> tuple[float, float]:
    """The teacher's epoch update (a copy, or the EMA with ``decay``); returns (how far the teacher moved, how far
    it stays from the student), L2 distances over the parameters."""
    before = [p.detach().clone() for p in teacher.parameters()]
    if copy:
        copy_into(teacher, student)
    else:
        ema_update(teacher, student, decay)
    moved = sum(float(((p - b) ** 2).sum()) for p, b in zip(teacher.parameters(), before, strict=True)) ** 0.5
    return moved, parameter_distance(teacher, student)
