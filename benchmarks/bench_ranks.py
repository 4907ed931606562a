"""Data-parallel student training: 1 against 2 ranks on the same store epoch, side by side in one run.

Builds a store epoch of ``--pairs`` training pairs of a synthetic KITTI archive (the small random teacher, the
"nn" labeler: labels without SPD targets, so the step is L_reg's) unless ``--store`` / ``--root`` name one; then,
``--rounds`` times, trains one student epoch on 1 rank and on 2 ranks (``workers.ranks.LocalRanks``: spawned
processes, ``--threads`` torch threads each, the small FCGF, ``--batch-size`` pairs per rank and step) and takes
steps/s and pairs/s from rank 0's epoch time, and the all-reduce's share of it (its collectives, with waiting
for the other rank). Rank start-up is not timed. The two configurations alternate, so a load that changes over
the run falls on both; the table gives the medians over the rounds.

    .venv/bin/python benchmarks/bench_ranks.py [--pairs 24] [--rounds 3] [--device cpu]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path
from typing import Any

from results import ResultFile, add_json_argument


def build_store(folder: Path, pairs: int, device: str) -> tuple[str, str, int]:
    """A synthetic archive and one store epoch of ``pairs`` "nn" labels in shards of 2 pairs."""
    from pipeline.archives import open_archive
    from pipeline.labeler.base import make_labeler
    from pipeline.labeler.runner import PairLabelingRunner, build_teacher
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize
    from schemas.label_store import rows_to_table
    from schemas.scan import ScanPair
    from workers.store import open_store

    sequences = (SynthSequence(name="00", split="train", frames=pairs + 4),)
    synthesize(folder, SynthConfig(seed=5, layouts=("kitti",), sequences=sequences))
    archive = open_archive("kitti", folder / "kitti")
    chosen = [ScanPair("00", s, s + 1 + s % 3) for s in range(pairs)]  # intervals 1-3, every frame a source
    runner = PairLabelingRunner(build_teacher(None, small=True, device=device), make_labeler("nn"), None, device)
    store = open_store(str(folder / "store"), create=True)
    store.claim_epoch(0, "t0", "bench", "bench")
    shards = range(0, len(chosen), 2)
    for shard, first in enumerate(shards):
        rows = runner.label(archive, chosen[first : first + 2])
        store.write_shard(rows_to_table(rows, "t0", 0), 0, "t0", shard, 0, "bench")
    store.write_manifest(0, shards_planned=len(shards))
    return str(folder / "store"), str(folder / "kitti"), 0


def train_once(setup: Any, world: int, store: str, epoch: int) -> dict[str, float]:
    from workers.ranks import LocalRanks

    ranks = LocalRanks(setup, world)
    try:
        log = ranks.train_epoch(0, store, epoch, use_spd=False)
    finally:
        ranks.close()
    return {
        "steps": log.steps, "pairs": log.pairs, "seconds": log.seconds,
        "reduce_share": log.reduce_seconds / log.seconds,
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default=None, help="a committed store (default: build one)")
    parser.add_argument("--root", default=None, help="the archive --store was labeled from")
    parser.add_argument("--epoch", type=int, default=0)
    parser.add_argument("--pairs", type=int, default=24, help="pairs of the built store epoch")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=2, help="pairs per rank and step (the demo's: 2)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per rank")
    parser.add_argument("--device", default="cpu")
    add_json_argument(parser, "bench_ranks")
    args = parser.parse_args()
    result = ResultFile.start("bench_ranks", vars(args))

    from pipeline.fcgf import SMALL_FCGF
    from pipeline.student.trainer import StudentConfig
    from schemas.jobs import JobSpec, PairSelection, TeacherSpec
    from workers.ranks import RankSetup

    with tempfile.TemporaryDirectory() as tmp:
        if args.store is None:
            store, root, epoch = build_store(Path(tmp) / "data", args.pairs, args.device)
        else:
            store, root, epoch = args.store, args.root, args.epoch
        spec = JobSpec(archive_root=root, pairs=PairSelection(), teacher=TeacherSpec(version="bench"),
                       labeler="nn", store=store)  # fmt: skip
        config = StudentConfig(fcgf=SMALL_FCGF, batch_size=args.batch_size)
        runs: dict[int, list[dict[str, float]]] = {1: [], 2: []}
        for round_ in range(args.rounds):
            for world in (1, 2):
                setup = RankSetup(spec, str(Path(tmp) / f"run-{round_}-{world}"), config, args.device, args.threads)
                runs[world].append(train_once(setup, world, store, epoch))
                print(f"round {round_}, {world} rank(s): {runs[world][-1]}", flush=True)

    def median(world: int, key: str) -> float:
        return statistics.median(r[key] for r in runs[world])

    rows = []
    for world in (1, 2):
        seconds = median(world, "seconds")
        rows.append({
            "ranks": world, "pairs": int(median(world, "pairs")), "steps": int(median(world, "steps")),
            "epoch_s": round(seconds, 2),
            "steps_per_s": round(statistics.median(r["steps"] / r["seconds"] for r in runs[world]), 3),
            "pairs_per_s": round(statistics.median(r["pairs"] / r["seconds"] for r in runs[world]), 3),
            "all_reduce_share_pct": round(100 * median(world, "reduce_share"), 1),
        })  # fmt: skip
    ratios = [runs[1][i]["seconds"] / runs[2][i]["seconds"] for i in range(args.rounds)]
    scaling = [{"pairs_per_s_2_over_1": round(statistics.median(ratios), 2),
                "per_round": ", ".join(f"{r:.2f}" for r in ratios)}]  # fmt: skip
    print(f"{'ranks':>5}{'pairs':>7}{'steps':>7}{'epoch s':>9}{'steps/s':>9}{'pairs/s':>9}{'all-reduce %':>14}")
    for r in rows:
        print(f"{r['ranks']:>5}{r['pairs']:>7}{r['steps']:>7}{r['epoch_s']:>9}{r['steps_per_s']:>9}"
              f"{r['pairs_per_s']:>9}{r['all_reduce_share_pct']:>14}")  # fmt: skip
    print(f"pairs/s, 2 ranks over 1: {scaling[0]['pairs_per_s_2_over_1']} (per round: {scaling[0]['per_round']})")
    path = result.write({"per_ranks": rows, "scaling": scaling}, args.json)
    print(f"result file: {path}")


if __name__ == "__main__":
    main()
