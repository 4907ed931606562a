"""Data-parallel student training: N ranks step as one process over the same pairs; a killed rank resumes."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pipeline.archives import open_archive
from pipeline.segmentation.base import make_segmenter
from pipeline.student.dataset import LabelStoreDataset
from pipeline.student.trainer import STATE_FILE, StudentTrainer
from tests.workers.rank_harness import CONFIG, read_unit, write_units
from workers.ranks import free_port

PAIRS = [("08", s, s + i) for s, i in itertools.product(range(0, 30, 4), (1, 3))][:12]


@pytest.fixture(scope="module")
def units(small_kitti: Path, tmp_path_factory: pytest.TempPathFactory) -> list[tuple[str, int]]:
    # 12 pairs in 5 units of 3, 3, 2, 2, 2 rows: the two ranks' shards differ in length
    folder = tmp_path_factory.mktemp("units")
    first = write_units(small_kitti, folder / "a", PAIRS[:6], per_unit=3)
    return first + write_units(small_kitti, folder / "b", PAIRS[6:], per_unit=2)


def run_ranks(archive: Path, run: Path, units: list[tuple[str, int]], world: int, steps: int) -> None:
    init = f"tcp://127.0.0.1:{free_port()}"
    harness = str(Path(__file__).with_name("rank_harness.py"))
    procs = [
        subprocess.Popen(
            [sys.executable, harness, str(archive), str(run), json.dumps(units), init, str(r), str(world), str(steps)]
        )
        for r in range(world)
    ]
    assert [p.wait(timeout=600) for p in procs] == [0] * world


def test_two_ranks_step_as_one_process_with_both_batches(
    small_kitti: Path, units: list[tuple[str, int]], tmp_path: Path
) -> None:
    """2 ranks x batch 1 for 4 steps (SPD on) == one process stepping on both ranks' pairs at once.

    float32, one thread per process: the two sum a step's gradients in another order, and a hardest negative can
    flip on such a rounding difference, so weights of order 1 agree to 5e-4 after 4 steps (measured: 1.5e-4),
    while leaving rank 1's pairs out moves them by more than 1e-2."""
    steps = 4
    run_ranks(small_kitti, tmp_path / "ranks", units, world=2, steps=steps)
    distributed = torch.load(tmp_path / "ranks" / STATE_FILE, weights_only=True)["student"]

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the ranks run
    try:
        _compare_with_one_process(small_kitti, units, tmp_path, distributed, steps)
    finally:
        torch.set_num_threads(threads)


def _compare_with_one_process(
    small_kitti: Path, units: list[tuple[str, int]], tmp_path: Path, distributed: dict[str, torch.Tensor], steps: int
) -> None:
    archive = open_archive("kitti", small_kitti)
    segmenter = make_segmenter("oracle", None)
    shards = [list(LabelStoreDataset(units, read_unit, archive, 0, CONFIG.seed, r, 2)) for r in range(2)]
    assert all(len(s) >= steps for s in shards) and len(shards[0]) != len(shards[1])

    def one_process(batches: list[list[object]]) -> dict[str, torch.Tensor]:
        trainer = StudentTrainer(archive, tmp_path / f"one-{len(batches[0])}", CONFIG, segmenter.embedding_dim)
        for batch in batches:
            trainer.step_pairs(0, batch, segmenter, use_spd=True)  # type: ignore[arg-type]
        return trainer.student.state_dict()

    both = one_process([[shards[0][k], shards[1][k]] for k in range(steps)])
    only_rank0 = one_process([[shards[0][k]] for k in range(steps)])
    initial = StudentTrainer(archive, tmp_path / "init", CONFIG, segmenter.embedding_dim).student.state_dict()
    weights = [name for name, value in both.items() if value.is_floating_point() and "running" not in name]
    for name in weights:
        torch.testing.assert_close(distributed[name], both[name], rtol=0, atol=5e-4)
    moved = max(float((both[n] - initial[n]).abs().max()) for n in weights)
    off = max(float((only_rank0[n] - both[n]).abs().max()) for n in weights)
    assert moved > 1e-2 and off > 1e-2  # the steps moved the weights, and rank 1's pairs are in them


@pytest.mark.slow
def test_ray_actor_ranks_train_as_local_process_ranks(
    ray_local: None, labeled_store: Path, loop_archive: Path, tmp_path: Path
) -> None:
    """The same 2-rank epoch on Ray actors and on spawned processes: the same weights, every ok pair trained."""
    from tests.workers.conftest import base_spec
    from tests.workers.rank_harness import TINY
    from workers.ranks import LocalRanks, RankSetup, RayRanks
    from workers.store import open_store

    config = CONFIG.model_copy(update={"fcgf": TINY})
    rows = open_store(str(labeled_store)).epoch(1).read(columns=["status", "source_index"]).to_pylist()
    with_labels = sum(1 for r in rows if r["status"] == "ok" and r["source_index"])
    weights = []
    for name, launch in (("ray", RayRanks), ("local", LocalRanks)):
        setup = RankSetup(base_spec(loop_archive, labeled_store), str(tmp_path / name), config)
        ranks = launch(setup, 2)
        try:
            log = ranks.train_epoch(0, str(labeled_store), 1, use_spd=False)
        finally:
            ranks.close()
        assert ranks.epoch_done == 0 and log.pairs == with_labels
        weights.append(ranks.student.state_dict())
    for name, value in weights[0].items():
        torch.testing.assert_close(weights[1][name], value, rtol=0, atol=1e-6)
