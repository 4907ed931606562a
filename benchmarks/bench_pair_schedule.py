"""The training-pair schedule against EYOC's: the sensor-distance histogram of each epoch's pairs, both ways.

This project's pairs are the loop's: epoch e's labeling job draws ``pairs_of_archive(..., "train", seed=e,
i_max=I_max(e))`` (``pipeline.pairs.training_pairs``: a start every ``train_start_every`` frames, interval
I ~ U{1..I_max}, pairs whose target is not on disk skipped, nuScenes pairs over 100 m dropped). EYOC's are its
continuous-frame training datasets, re-implemented below from its data loader: per epoch and drive numpy's global
generator is seeded with 0 and a walk starts at the first frame; I = max(1, int(1 + U * (MAX - 1))) with U ~ U[0, 1),
so I ~ U{1..MAX-1} (1 while MAX = 1); a pair whose target is on disk is kept and the walk jumps 11 frames (KITTI)
or 8 (nuScenes), otherwise it moves one frame; on nuScenes a pair over 100 m apart is not kept and the walk moves
one frame. Both grow the largest interval the same way: I_max(e) = MAX(e) = int((I_end - 1) e / (E - 1)) + 1
(EYOC's scripts: 1 to 30).

Drives: the training split of a synthetic archive in both layouts (``caesar synth``), and the real trajectory the
project's samples carry: the Argoverse 2 log's 2706 ego poses (15.95 s, ~75 m), taken at 10 Hz (the pose nearest
each 0.1 s step) as a KITTI-like drive. Each table row is one (schedule, epoch): its pairs, mean interval, mean
distance and the share of pairs per distance range.

    .venv/bin/python benchmarks/bench_pair_schedule.py --root runs/protocol/synth \
        --real-poses tests/data/av2_7fab2350_two_sweeps/city_SE3_egovehicle.feather [--epochs 10 --i-end 30]
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
from results import ResultFile, add_json_argument  # benchmarks/ is on sys.path when a script runs from there

RANGES_M = ((0, 2), (2, 5), (5, 10), (10, 20), (20, 30), (30, 50), (50, float("inf")))
EYOC_JUMP = {"kitti": 11, "nuscenes": 8}  # frames EYOC's training walk moves on after a kept pair
EYOC_MAX_DISTANCE_M = {"kitti": None, "nuscenes": 100.0}


def eyoc_training_pairs(index: Any, max_interval: int, layout: str) -> list[tuple[int, int, float]]:
    """(source, target, distance m) of EYOC's continuous-frame training walk on one drive at MAX = max_interval."""
    rng = np.random.RandomState(0)  # np.random.seed(0) before each drive, every epoch
    row = {int(f): k for k, f in enumerate(index.frames)}
    positions = index.positions
    pairs = []
    start = int(index.frames[0])
    while start in row:
        interval = max(1, int(1 + rng.rand() * (max_interval - 1)))
        target = start + interval
        if target not in row:
            start += 1
            continue
        distance = float(np.linalg.norm(positions[row[target]] - positions[row[start]]))
        limit = EYOC_MAX_DISTANCE_M[layout]
        if limit is not None and distance > limit:
            start += 1
            continue
        pairs.append((start, target, distance))
        start += EYOC_JUMP[layout]
    return pairs


def schedule_row(data: str, schedule: str, epoch: int, i_max: int, pairs: list[tuple[int, int, float]]) -> dict:
    distances = np.array([d for _, _, d in pairs])
    intervals = np.array([t - s for s, t, _ in pairs])
    row: dict[str, Any] = {
        "drives": data,
        "schedule": schedule,
        "epoch": epoch,
        "I_max": i_max,
        "pairs": len(pairs),
        "mean I": round(float(intervals.mean()), 1) if len(pairs) else None,
        "largest I": int(intervals.max()) if len(pairs) else None,
        "mean distance m": round(float(distances.mean()), 1) if len(pairs) else None,
    }
    for low, high in RANGES_M:
        share = float(np.mean((distances >= low) & (distances < high))) if len(pairs) else 0.0
        row[f"[{low:g},{high:g}) m %" if high != float("inf") else f">= {low:g} m %"] = round(100 * share)
    return row


def av2_drive(path: Path) -> Any:
    """The Argoverse 2 log's ego positions at 10 Hz (rotation left out: only distances matter here)."""
    import pyarrow.feather as feather

    from schemas.scan import SequenceIndex

    table = feather.read_table(path)
    times = table.column("timestamp_ns").to_numpy().astype(np.float64) * 1e-9
    order = np.argsort(times)
    times = times[order]
    xyz = np.stack([table.column(c).to_numpy()[order] for c in ("tx_m", "ty_m", "tz_m")], axis=1)
    steps = np.arange(times[0], times[-1], 0.1)
    nearest = np.clip(np.searchsorted(times, steps), 0, len(times) - 1)
    poses = np.tile(np.eye(4), (len(steps), 1, 1))
    poses[:, :3, 3] = xyz[nearest]
    return SequenceIndex("av2", np.arange(len(steps), dtype=np.int64), poses)


class OneDrive:
    """A single in-memory drive with KITTI's training-pair settings, for ``pairs_of_archive``."""

    has_splits = False
    train_start_every = 11
    train_max_distance_m = None
    train_intervals_count_scans = False

    def __init__(self, index: Any) -> None:
        self.root, self._index = "memory", index

    def sequences(self, split: str | None = None) -> list[str]:
        return [self._index.sequence]

    def index(self, sequence: str) -> Any:
        return self._index

    def load(self, sequence: str, frame: int) -> Any:
        raise NotImplementedError("only poses are read here")


def compare(data: str, archive: Any, layout: str, sequences: list[str], epochs: int, i_end: int, report: list[int]):
    from pipeline.pairs import i_max_schedule, pairs_of_archive

    rows = []
    for epoch in report:
        i_max = i_max_schedule(epoch, epochs, i_end)
        ours = pairs_of_archive(archive, sequences, "train", seed=epoch, i_max=i_max)
        rows.append(
            schedule_row(data, "this project", epoch, i_max, [(p.source, p.target, p.distance_m) for p in ours])
        )
        theirs = [pair for s in sequences for pair in eyoc_training_pairs(archive.index(s), i_max, layout)]
        rows.append(schedule_row(data, "EYOC", epoch, i_max, theirs))
    for row in rows:
        print(row, flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, required=True, help="caesar synth output (kitti/ and nuscenes/)")
    parser.add_argument("--real-poses", type=Path, help="the Argoverse 2 sample's city_SE3_egovehicle.feather")
    parser.add_argument("--epochs", type=int, default=10, help="epochs of the schedule (EYOC's scripts: 200)")
    parser.add_argument("--i-end", type=int, default=30, help="I_max at the last epoch (EYOC's scripts: 30)")
    parser.add_argument("--report-epochs", type=int, default=4, help="epochs shown, evenly spaced, first and last")
    add_json_argument(parser, "bench_pair_schedule")
    args = parser.parse_args()
    result = ResultFile.start("bench_pair_schedule", vars(args))

    from pipeline.archives import open_archive

    report = sorted({round(float(x)) for x in np.linspace(0, args.epochs - 1, args.report_epochs)})
    figures: dict[str, list[dict[str, Any]]] = {}
    for layout in ("kitti", "nuscenes"):
        archive = open_archive(layout, args.root / layout)
        train = archive.sequences("train")
        name = f"synthetic {layout}-like ({', '.join(train)})"
        figures[f"synthetic_{layout}"] = compare(name, archive, layout, train, args.epochs, args.i_end, report)
    if args.real_poses is not None:
        drive = OneDrive(av2_drive(args.real_poses))
        name = f"Argoverse 2 log at 10 Hz ({len(drive.index('av2').frames)} frames)"
        figures["real_av2"] = compare(name, drive, "kitti", ["av2"], args.epochs, args.i_end, report)
    result.write(figures, args.json)


if __name__ == "__main__":
    main()
