"""The student's forward FLOPs per pair: the sparse convolutions' multiply-adds counted over real kernel maps.

Runs the student (the full FCGF and the small one) on both clouds of ``--pairs`` training pairs of a synthetic
KITTI archive (HDL-64E, the layout's voxel size) and counts, for every sparse convolution, 2 x (kernel-map
pairs, the centre included) x C_in x C_out. BatchNorm, ReLU and the loss are left out (a few percent). A training
step costs about 3x the forward (the backward computes the gradients of both inputs and weights).

The GPU plan table multiplies the full FCGF's step count by a KITTI epoch at the paper's settings (sequences
00-05, 14,136 frames, a training pair starting every 11 frames: 1,285 pairs; batch 6), split over N ranks with
the global batch kept at 6 (per GPU 6 / N, the same optimisation as one GPU), at an assumed achieved rate per
GPU (``--gpu-tflops``: sparse gather-scatter convolutions run far below a card's peak) and a ring all-reduce of
the student's and f_theta's gradients at ``--link-gbps`` per step.

    .venv/bin/python benchmarks/student_flops.py [--pairs 4]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

import torch
from results import ResultFile, add_json_argument

KITTI_EPOCH_PAIRS = 14_136 // 11  # sequences 00-05, a training pair starting every 11 frames
KITTI_BATCH = 6  # the paper's batch on KITTI


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=4)
    parser.add_argument("--gpu-tflops", type=float, default=2.0, help="assumed achieved FP32 TFLOP/s per GPU")
    parser.add_argument("--link-gbps", type=float, default=10.0, help="assumed all-reduce bandwidth, GB/s")
    add_json_argument(parser, "student_flops")
    args = parser.parse_args()
    result = ResultFile.start("student_flops", vars(args))

    import pipeline.fcgf as fcgf
    import pipeline.sparse.nn as sparse_nn
    from pipeline.archives import open_archive
    from pipeline.pairs import pairs_of_archive
    from pipeline.sparse import SparseTensor, voxelize
    from pipeline.sparse.conv import sparse_conv
    from pipeline.sparse.kernel_map import KernelMap
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    counted = [0]

    def counting_conv(features: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
        pairs = len(kernel_map.in_index) + (kernel_map.num_out if kernel_map.identity_offset is not None else 0)
        counted[0] += 2 * pairs * weight.shape[1] * weight.shape[2]
        return sparse_conv(features, weight, kernel_map)

    fcgf.sparse_conv = counting_conv  # type: ignore[assignment]  # both modules' calls go through the counter
    sparse_nn.sparse_conv = counting_conv  # type: ignore[assignment]
    rows = []
    with tempfile.TemporaryDirectory() as tmp, torch.no_grad():
        sequences = (SynthSequence(name="00", split="train", frames=args.pairs + 12),)
        synthesize(Path(tmp), SynthConfig(seed=5, layouts=("kitti",), sequences=sequences))
        archive = open_archive("kitti", Path(tmp) / "kitti")
        pairs = pairs_of_archive(archive, ["00"], "train", seed=0, i_max=11)[: args.pairs]
        for name, config in (("FCGF (the paper's)", fcgf.FCGFConfig()), ("small FCGF", fcgf.SMALL_FCGF)):
            model = fcgf.ResUNetBN2C(config).eval()
            per_pair, voxels = [], []
            for pair in pairs:
                counted[0] = 0
                for frame in (pair.source, pair.target):
                    vox = voxelize(archive.load(pair.sequence, frame).points, config.voxel_size)
                    voxels.append(len(vox.coords))
                    model(SparseTensor.from_coords(vox.coords, torch.ones(len(vox.coords), config.in_channels)))
                per_pair.append(counted[0])
            forward = statistics.mean(per_pair)
            rows.append({
                "model": name, "voxel_m": config.voxel_size, "voxels_per_scan": round(statistics.mean(voxels)),
                "forward_gflop_per_pair": round(forward / 1e9, 2), "step_gflop_per_pair": round(3 * forward / 1e9, 2),
            })  # fmt: skip
    print(f"{'model':<22}{'voxel m':>8}{'voxels/scan':>13}{'fwd GFLOP/pair':>16}{'step GFLOP/pair':>17}")
    for r in rows:
        print(f"{r['model']:<22}{r['voxel_m']:>8}{r['voxels_per_scan']:>13}{r['forward_gflop_per_pair']:>16}"
              f"{r['step_gflop_per_pair']:>17}")  # fmt: skip
    full = fcgf.ResUNetBN2C(fcgf.FCGFConfig())
    gradient_bytes = 4 * sum(p.numel() for p in full.parameters())
    plan = []
    for ranks in (1, 2, 3, 6):
        steps = -(-KITTI_EPOCH_PAIRS // KITTI_BATCH)
        compute_s = KITTI_EPOCH_PAIRS / ranks * rows[0]["step_gflop_per_pair"] / (1000 * args.gpu_tflops)
        reduce_s = 0.0 if ranks == 1 else steps * 2 * (ranks - 1) / ranks * gradient_bytes / (args.link_gbps * 1e9)
        plan.append({
            "ranks": ranks, "batch_per_gpu": KITTI_BATCH // ranks, "steps_per_epoch": steps,
            "compute_s_per_epoch": round(compute_s, 1), "all_reduce_s_per_epoch": round(reduce_s, 1),
            "210_epochs_min": round(210 * (compute_s + reduce_s) / 60, 1),
        })  # fmt: skip
    print(f"\nGPU plan (student only; {args.gpu_tflops} TFLOP/s achieved per GPU, {args.link_gbps} GB/s links)")
    print(f"{'ranks':>5}{'batch/GPU':>11}{'steps':>7}{'compute s':>11}{'all-reduce s':>14}{'210 epochs min':>16}")
    for r in plan:
        print(f"{r['ranks']:>5}{r['batch_per_gpu']:>11}{r['steps_per_epoch']:>7}{r['compute_s_per_epoch']:>11}"
              f"{r['all_reduce_s_per_epoch']:>14}{r['210_epochs_min']:>16}")  # fmt: skip
    print(f"result file: {result.write({'per_model': rows, 'gpu_plan': plan}, args.json)}")


if __name__ == "__main__":
    main()
