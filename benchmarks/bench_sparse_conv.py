"""Timings of the plain-PyTorch sparse conv and of the default FCGF net on real scans, CPU, 2 threads.

Inputs: batches of two real scans voxelised at 0.3 m, the KITTI HDL-64E scan (28,749 voxels) and the Argoverse 2
sweep 0 (25,962 voxels), each cropped to its N/2 voxels nearest the sensor (horizontal range), so a row of N voxels
is a realistic two-cloud training batch. Kernel maps are timed on their own (a fresh coordinate manager per run);
the layer and network timings reuse built maps. Each time is the median of ``--repeats`` runs after one warm-up;
"(best)" is the fastest FCGF forward+backward run (shared machines are noisy).

    .venv/bin/python benchmarks/bench_sparse_conv.py [--threads 2] [--repeats 5] [--sizes 20000 30000 50000]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from results import ResultFile, add_json_argument  # benchmarks/ is on sys.path when a script runs from there

from pipeline.fcgf import FCGFConfig, ResUNetBN2C
from pipeline.sparse import CoordinateManager, SparseConv3d, SparseTensor, voxelize

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for the real samples
from tests.samples import SAMPLES

SCANS = (
    SAMPLES / "semantickitti_scan" / "000000.bin",
    SAMPLES / "av2_7fab2350_two_sweeps" / "derived_315966265259836000_xyzi_float32.bin",
)
VOXEL_SIZE = 0.3
# (stride in, stride out, kernel size) of every map the default FCGF builds
FCGF_MAPS = ((1, 1, 5), (1, 1, 3), (1, 2, 3), (2, 2, 3), (2, 4, 3), (4, 4, 3), (4, 8, 3), (8, 8, 3))


def nearest_voxels(path: Path, num_voxels: int) -> torch.Tensor:
    """(num_voxels, 3) int64 voxel coordinates of a float32 x4 scan, those nearest the sensor horizontally."""
    points = np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3]
    coords, _, voxel_to_point = voxelize(points, VOXEL_SIZE)
    if num_voxels > len(coords):
        raise ValueError(f"{path.name} has {len(coords)} voxels, fewer than the {num_voxels} asked for")
    horizontal_range = np.linalg.norm(points[voxel_to_point.numpy(), :2], axis=1)
    nearest = np.argsort(horizontal_range, kind="stable")[:num_voxels]
    return coords[torch.from_numpy(np.sort(nearest)), 1:]


def batch_coords(num_voxels: int) -> torch.Tensor:
    """(num_voxels, 4) coordinates: a batch of the two scans, half the voxels each."""
    halves = (num_voxels // 2, num_voxels - num_voxels // 2)
    items = []
    for batch, (path, count) in enumerate(zip(SCANS, halves, strict=True)):
        grid = nearest_voxels(path, count)
        items.append(torch.cat([torch.full((len(grid), 1), batch, dtype=torch.int64), grid], dim=1))
    return torch.cat(items)


def run_times(run: Callable[[], object], repeats: int) -> list[float]:
    """Seconds of ``repeats`` runs after one warm-up."""
    run()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return times


def median_seconds(run: Callable[[], object], repeats: int) -> float:
    return statistics.median(run_times(run, repeats))


def time_kernel_maps(coords: torch.Tensor, maps: tuple[tuple[int, int, int], ...], repeats: int) -> float:
    def build() -> None:
        manager = CoordinateManager(coords)
        for stride_in, stride_out, kernel_size in maps:
            manager.kernel_map(stride_in, stride_out, kernel_size)

    return median_seconds(build, repeats)


def time_layer(coords: torch.Tensor, repeats: int) -> tuple[float, float]:
    """Forward and forward+backward of one k3 submanifold conv, 64 -> 64 channels."""
    layer = SparseConv3d(64, 64, kernel_size=3)
    manager = CoordinateManager(coords)
    manager.kernel_map(1, 1, 3)
    features = torch.randn(len(coords), 64, requires_grad=True)

    def forward() -> None:
        with torch.no_grad():
            layer(SparseTensor(features, 1, manager))

    def forward_backward() -> None:
        layer(SparseTensor(features, 1, manager)).features.sum().backward()

    return median_seconds(forward, repeats), median_seconds(forward_backward, repeats)


def time_fcgf(model: ResUNetBN2C, coords: torch.Tensor, repeats: int) -> tuple[float, list[float]]:
    """Forward (eval, no grad; median) and forward+backward (train mode; all runs) of the net on built maps."""
    manager = CoordinateManager(coords)
    x = SparseTensor(torch.ones(len(coords), 1), 1, manager)
    projection = torch.randn(len(coords), model.config.out_channels)

    def forward() -> None:
        model.eval()
        with torch.no_grad():
            model(x)

    def forward_backward() -> None:
        model.train()
        model.zero_grad(set_to_none=True)
        (model(x).features * projection).sum().backward()

    forward()  # builds and caches the kernel maps
    return median_seconds(forward, repeats), run_times(forward_backward, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--sizes", type=int, nargs="+", default=[20_000, 30_000, 50_000])
    add_json_argument(parser, "bench_sparse_conv")
    args = parser.parse_args()
    result = ResultFile.start("bench_sparse_conv", vars(args))
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = ResUNetBN2C(FCGFConfig())
    print(f"FCGF ResUNetBN2C default: {sum(p.numel() for p in model.parameters()):,} parameters")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, median of {args.repeats} runs, seconds")
    header = (
        f"{'voxels':>7} | {'layer fwd':>9} {'layer f+b':>9} {'layer map':>9} | "
        f"{'FCGF maps':>9} {'FCGF fwd':>9} {'FCGF f+b':>9} {'(best)':>7} {'f+b+maps':>9}"
    )
    print(header)
    print("-" * len(header))
    table = []
    for num_voxels in args.sizes:
        coords = batch_coords(num_voxels)
        layer_map = time_kernel_maps(coords, ((1, 1, 3),), args.repeats)
        layer_forward, layer_both = time_layer(coords, args.repeats)
        fcgf_maps = time_kernel_maps(coords, FCGF_MAPS, args.repeats)
        fcgf_forward, fcgf_both_runs = time_fcgf(model, coords, args.repeats)
        fcgf_both = statistics.median(fcgf_both_runs)
        print(
            f"{num_voxels:>7} | {layer_forward:9.4f} {layer_both:9.4f} {layer_map:9.4f} | "
            f"{fcgf_maps:9.4f} {fcgf_forward:9.4f} {fcgf_both:9.4f} {min(fcgf_both_runs):7.4f} "
            f"{fcgf_maps + fcgf_both:9.4f}"
        )
        table.append({"voxels": num_voxels, "layer fwd s": round(layer_forward, 3), "layer f+b s": round(layer_both, 3),
                      "layer map s": round(layer_map, 3), "FCGF maps s": round(fcgf_maps, 3),
                      "FCGF fwd s": round(fcgf_forward, 3), "FCGF f+b s": round(fcgf_both, 3),
                      "FCGF f+b best s": round(min(fcgf_both_runs), 3),
                      "FCGF f+b + maps s": round(fcgf_maps + fcgf_both, 3)})  # fmt: skip
    parameters = sum(p.numel() for p in model.parameters())
    result.write({"timings": table, "fcgf_parameters": parameters}, args.json)


if __name__ == "__main__":
    main()
