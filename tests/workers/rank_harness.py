"""Hand-made label-store units for the data-parallel trainer tests: ground-truth correspondences and SPD targets
of real synthetic scan pairs, one Parquet file per unit, and a rank process body that trains on them."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.spatial import cKDTree

from pipeline.archives import open_archive
from pipeline.fcgf import FCGFConfig
from pipeline.geometry import transform_points
from pipeline.student.trainer import StudentConfig

TINY = FCGFConfig(encoder_channels=(8, 16, 16, 16), decoder_channels=(16, 16, 16, 16), conv1_kernel_size=3)
CONFIG = StudentConfig(fcgf=TINY, batch_size=1, checkpoint_every=1)


def write_units(archive_root: Path, folder: Path, pairs: list[tuple[str, int, int]], per_unit: int) -> list[Any]:
    """Rows of ``pairs`` (sequence, source, target) with labels from the archive's poses, ``per_unit`` per file;
    returns the units ``(file, 0)``."""
    archive = open_archive("kitti", archive_root)
    rng = np.random.default_rng(0)
    rows = []
    for sequence, source, target in pairs:
        index = archive.index(sequence)
        T = np.linalg.inv(index.pose_of(target)) @ index.pose_of(source)
        src, tgt = archive.load(sequence, source), archive.load(sequence, target)
        distance, nearest = cKDTree(tgt.points).query(transform_points(T, src.points))
        close = np.flatnonzero(distance < 0.3)
        chosen = rng.choice(close, size=min(300, len(close)), replace=False)
        spd = rng.choice(len(src.points), size=64, replace=False)
        rows.append({
            "pair_id": f"{sequence}-{source}-{target}", "sequence": sequence, "source": source, "target": target,
            "source_hash": src.content_hash, "target_hash": tgt.content_hash, "status": "ok",
            "T_target_source": T.reshape(-1).tolist(), "source_index": chosen.tolist(),
            "target_index": nearest[chosen].tolist(), "weights": np.ones(len(chosen)).tolist(),
            "spd_source_index": spd.tolist(), "spd_target_index": rng.choice(len(tgt.points), 64).tolist(),
            "spd_weights": rng.uniform(0.2, 1.0, 64).tolist(), "confidence": 1.0,
        })  # fmt: skip
    folder.mkdir(parents=True, exist_ok=True)
    units = []
    for start in range(0, len(rows), per_unit):
        path = folder / f"unit-{start // per_unit:02d}.parquet"
        pq.write_table(pa.Table.from_pylist(rows[start : start + per_unit]), path)
        units.append((str(path), 0))
    return units


def read_unit(unit: tuple[str, int]) -> pa.Table:
    return pq.ParquetFile(unit[0]).read_row_group(unit[1])


def train_rank(
    archive_root: str, run: str, units: list[Any], init_method: str, rank: int, world: int, steps: int
) -> None:
    """One rank of ``world``: ``steps`` steps of epoch 0 with SPD (oracle F_sem), then the state written."""
    import torch

    from pipeline.segmentation.base import make_segmenter
    from pipeline.student.collectives import init_group, leave_group
    from pipeline.student.trainer import StudentTrainer

    torch.set_num_threads(1)
    init_group(init_method, rank, world, "cpu")
    segmenter = make_segmenter("oracle", None)
    trainer = StudentTrainer(
        open_archive("kitti", archive_root), run, CONFIG, segmenter.embedding_dim, "cpu", rank, world
    )
    trainer.train_epoch(0, [tuple(u) for u in units], read_unit, segmenter, use_spd=True, stop_after_steps=steps)
    leave_group()


if __name__ == "__main__":  # a rank run as a script: ARCHIVE RUN UNITS_JSON INIT_METHOD RANK WORLD STEPS
    import json

    archive_root, run, units_json, init_method, rank, world, steps = sys.argv[1:8]
    train_rank(archive_root, run, json.loads(units_json), init_method, int(rank), int(world), int(steps))
