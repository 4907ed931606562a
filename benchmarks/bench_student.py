"""The student's data loader against its training step, on a committed store epoch.

Reads ``--store`` epoch ``--epoch`` (for instance the demo's ``runs/demo/run/store``) with the archive it was
labeled from, and times (1) the loader alone: LabelStoreDataset through a DataLoader with 0 and 2 worker
processes (unit reads, content-hash checks, scan reads), pairs/s; (2) the whole training step of the small
student (augmentation, voxelisation, forward, hardest-contrastive + SPD backward), pairs/s, without SPD and with
SPD's F_sem by the segmenter or from a warm scan cache. The loader is not the bottleneck when its pairs/s is well
above the step's.

    .venv/bin/python benchmarks/bench_student.py --store runs/demo/run/store --root runs/demo/archive/kitti \\
        --segmenter-checkpoint runs/demo/segmenter/unet.pt
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch
from torch.utils.data import DataLoader


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", required=True)
    parser.add_argument("--root", required=True, help="the archive the store was labeled from")
    parser.add_argument("--epoch", type=int, default=None, help="default: the last committed epoch")
    parser.add_argument("--segmenter-checkpoint", default=None, help="built-in UNet for SPD (default: no SPD)")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    from pipeline.archives import open_archive
    from pipeline.scan_cache import ScanCache, segmenter_hash
    from pipeline.segmentation.base import make_segmenter
    from pipeline.student.dataset import LabelStoreDataset, collate_pairs
    from pipeline.student.trainer import StudentConfig, StudentTrainer
    from workers.store import open_store

    store = open_store(args.store)
    epoch = args.epoch if args.epoch is not None else store.epochs()[-1]
    labels = store.epoch(epoch)
    archive = open_archive("kitti", args.root)
    rows = []
    for workers in (0, 2):
        dataset = LabelStoreDataset(labels.units(), labels.read_unit, archive, epoch)
        loader = DataLoader(dataset, batch_size=2, collate_fn=collate_pairs, num_workers=workers)
        start = time.perf_counter()
        n = sum(len(batch) for batch in loader)
        rows.append((f"loader alone, {workers} workers", n, time.perf_counter() - start))
    segmenter = make_segmenter("unet", args.segmenter_checkpoint) if args.segmenter_checkpoint else None
    with tempfile.TemporaryDirectory() as cache_root:
        cache = None
        if segmenter is not None:  # the labeling jobs' scan cache, filled before the timed epochs (warm)
            key = segmenter_hash("unet", args.segmenter_checkpoint)
            cache = ScanCache(cache_root, segmenter, key, StudentConfig().fcgf.voxel_size)
            for pair in LabelStoreDataset(labels.units(), labels.read_unit, archive, epoch):
                for scan in (pair.source, pair.target):
                    if scan is not None:
                        cache.cues(scan)
        variants = [("L_reg", False, None)]
        if segmenter is not None:
            variants += [
                ("L_reg + SPD, segmenter", True, None),
                ("L_reg + SPD, scan cache", True, cache),
            ]
        for name, use_spd, spd_cache in variants:
            with tempfile.TemporaryDirectory() as out:
                trainer = StudentTrainer(archive, out, StudentConfig(), getattr(segmenter, "embedding_dim", None))
                start = time.perf_counter()
                log = trainer.train_epoch(epoch, labels.units(), labels.read_unit, segmenter, use_spd, cache=spd_cache)
                assert log is not None
                rows.append((f"training epoch ({name})", log.pairs, time.perf_counter() - start))
    print(f"store {args.store}, epoch {epoch}, {args.threads} threads")
    print(f"{'':<46}{'pairs':>7}{'seconds':>9}{'pairs/s':>9}")
    for name, n, seconds in rows:
        print(f"{name:<46}{n:7d}{seconds:9.2f}{n / seconds:9.2f}")
    rate = {name: n / seconds for name, n, seconds in rows}
    print(f"loader (0 workers) / training step (L_reg): {rate[rows[0][0]] / rate[rows[2][0]]:.1f}x")
    for name, _, _ in rows[3:]:
        print(f"{name} / training epoch (L_reg), pairs/s: {rate[name] / rate[rows[2][0]]:.2f}x")


if __name__ == "__main__":
    main()
