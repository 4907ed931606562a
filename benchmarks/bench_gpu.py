"""Labeling and training throughput on one device: pairs/s of each labeler, student steps/s, peak GPU memory.

KITTI-size pairs (synthetic HDL-64E scans, about 20k voxels each at 0.3 m), the small FCGF teacher and student, a
seeded random-init built-in UNet as F_sem (its cost is a trained one's) read through a warm scan cache; the
labelers label the same pairs in batches of ``--batch`` (SATR adapts per batch, as in a shard). The student
trains on the CAESAR labels of those pairs with SPD. Run on a GPU by ``benchmarks/gpu_check.sh``; it runs on
the CPU too (``--device cpu``), so the two can be compared.

    .venv/bin/python benchmarks/bench_gpu.py [--device cuda] [--pairs 8] [--steps 20]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from results import ResultFile, add_json_argument  # benchmarks/ is on sys.path when a script runs from there


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--pairs", type=int, default=8)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--steps", type=int, default=20, help="student optimiser steps to time")
    add_json_argument(parser, "bench_gpu")
    args = parser.parse_args()
    result = ResultFile.start("bench_gpu", vars(args))
    torch.backends.cuda.matmul.allow_tf32 = False

    from pipeline.archives import open_archive
    from pipeline.fcgf import SMALL_FCGF
    from pipeline.labeler.base import make_labeler
    from pipeline.labeler.runner import PairLabelingRunner, build_teacher
    from pipeline.pairs import pairs_of_archive
    from pipeline.scan_cache import ScanCache, segmenter_hash
    from pipeline.segmentation.base import make_segmenter
    from pipeline.segmentation.unet import SegUNet, UNetConfig, save_unet_checkpoint
    from pipeline.student.trainer import StudentConfig, StudentTrainer
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize
    from schemas.label_store import rows_to_table
    from workers.store import open_store

    device = args.device
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        frames = args.pairs * 2 + 4
        synthesize(
            tmp,
            SynthConfig(
                seed=5, layouts=("kitti",), sequences=(SynthSequence(name="00", split="train", frames=frames),)
            ),
        )
        archive = open_archive("kitti", tmp / "kitti")
        pairs = pairs_of_archive(archive, ["00"], "train", seed=0, i_max=3)[: args.pairs]
        torch.manual_seed(0)
        save_unet_checkpoint(tmp / "unet.pt", SegUNet(UNetConfig()))
        segmenter = make_segmenter("unet", str(tmp / "unet.pt"), device)
        cache = ScanCache(tmp / "cache", segmenter, segmenter_hash("unet", tmp / "unet.pt"), SMALL_FCGF.voxel_size)
        teacher = build_teacher(None, small=True, device=device)
        voxels = []
        for pair in pairs:
            for frame in (pair.source, pair.target):
                voxels.append(len(cache.cues(archive.load(pair.sequence, frame)).voxel_to_point))  # warm cache
        rows, caesar_labels = [], []
        for name in ("eyoc", "caesar"):
            runner = PairLabelingRunner(teacher, make_labeler(name), segmenter, device, cache=cache)
            runner.label(archive, pairs[:1])  # warm-up: kernels, allocator
            _reset_peak(device)
            start = time.perf_counter()
            labeled = [row for first in range(0, len(pairs), args.batch)
                       for row in runner.label(archive, pairs[first : first + args.batch])]  # fmt: skip
            _sync(device)
            seconds = time.perf_counter() - start
            rows.append((f"labeling, {name}", f"{len(pairs) / seconds:.2f} pairs/s", _peak_mb(device)))
            if name == "caesar":
                caesar_labels = labeled
        store = open_store(str(tmp / "store"), create=True)
        store.claim_epoch(0, "t0", "bench", "bench")
        store.write_shard(rows_to_table(caesar_labels, "t0", 0), 0, "t0", 0, 0, "bench")
        store.write_manifest(0, shards_planned=1)
        epoch = store.epoch(0)
        for use_spd in (False, True):
            trainer = StudentTrainer(archive, tmp / f"student-{use_spd}", StudentConfig(batch_size=1),
                                     segmenter.embedding_dim, device)  # fmt: skip
            _reset_peak(device)
            steps, start = 0, time.perf_counter()
            epochs = 0
            while steps < args.steps:  # as many store epochs as the steps need
                log = trainer.train_epoch(epochs, epoch.units(), epoch.read_unit, segmenter, use_spd=use_spd)
                assert log is not None
                steps, epochs = steps + log.steps, epochs + 1
            _sync(device)
            seconds = time.perf_counter() - start
            label = "training, L_reg + SPD" if use_spd else "training, L_reg"
            rows.append((label, f"{steps / seconds:.2f} steps/s", _peak_mb(device)))
    name = torch.cuda.get_device_name() if device.startswith("cuda") else "CPU"
    print(f"device {device} ({name}); {len(pairs)} pairs, {sum(voxels) / len(voxels):.0f} voxels per scan")
    print(f"{'':<26}{'throughput':>16}{'peak MB':>10}")
    for label, throughput, peak in rows:
        print(f"{label:<26}{throughput:>16}{peak:>10}")
    table = [{"what": label, "throughput": throughput, "peak MB": peak} for label, throughput, peak in rows]
    result.write({"throughput": table, "voxels_per_scan": round(sum(voxels) / len(voxels))}, args.json)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _reset_peak(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()


def _peak_mb(device: str) -> str:
    return f"{torch.cuda.max_memory_allocated() / 2**20:.0f}" if device.startswith("cuda") else "-"


if __name__ == "__main__":
    main()
