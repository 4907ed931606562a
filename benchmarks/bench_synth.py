"""Throughput of the synthetic LiDAR world: world build time and simulated scans per second per sensor.

Everything runs on 2 threads: Open3D's ray caster gets ``nthreads=2`` and the BLAS/OpenMP pools are
capped through the environment before numpy loads. The synthetic pipeline does not use torch.

    .venv/bin/python benchmarks/bench_synth.py [--frames 40]
"""

from __future__ import annotations

import os

THREADS = 2
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, str(THREADS))

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from results import ResultFile, add_json_argument  # noqa: E402  (benchmarks/ is on sys.path)

from pipeline.synth.drive import simulate_drive  # noqa: E402
from pipeline.synth.lidar import LIDARS, LabelledScene, sweep  # noqa: E402
from pipeline.synth.world import World, WorldConfig, build_world  # noqa: E402


def _time_world(repeats: int) -> tuple[World, float]:
    """The default world and its median build time in seconds."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        world = build_world(WorldConfig(), seed=0)
        times.append(time.perf_counter() - start)
    return world, statistics.median(times)


def _time_drive(world: World, name: str, n_frames: int) -> tuple[float, float]:
    """Scans per second of ``simulate_drive`` at the sensor's rate (first frame excluded) and mean points."""
    frames = simulate_drive(world, LIDARS[name], n_frames + 1, seed=0, nthreads=THREADS)
    next(frames)  # warm-up sweep; the static scene was built by the call above, untimed
    start = time.perf_counter()
    counts = [len(frame.points) for frame in frames]
    return n_frames / (time.perf_counter() - start), float(np.mean(counts))


def _time_sweep(world: World, scene: LabelledScene, name: str, n_frames: int) -> float:
    """Scans per second of bare static sweeps from one street pose (no trajectory, no moving cars)."""
    T_world_sensor = np.eye(4)
    T_world_sensor[:3, 3] = [world.streets.xs[1] + 1.75, world.config.pitch_m / 2, LIDARS[name].mount_height_m]
    rng = np.random.default_rng(0)
    sweep(scene, LIDARS[name], T_world_sensor, rng)
    start = time.perf_counter()
    for _ in range(n_frames):
        sweep(scene, LIDARS[name], T_world_sensor, rng)
    return n_frames / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40, help="timed scans per sensor")
    add_json_argument(parser, "bench_synth")
    args = parser.parse_args()
    result = ResultFile.start("bench_synth", vars(args))

    world, build_s = _time_world(repeats=3)
    start = time.perf_counter()
    scene = LabelledScene(world.static, THREADS)
    scene.cast(np.array([[0.0, 0.0, 50.0, 0.0, 0.0, -1.0]], dtype=np.float32))  # Embree builds its BVH lazily
    bvh_s = time.perf_counter() - start
    print(f"world: {len(world.static.triangles):,} triangles, {len(world.buildings)} buildings, "
          f"{len(world.movers)} moving cars")  # fmt: skip
    print(f"build_world: {build_s:.2f} s (median of 3)   static scene + BVH: {bvh_s:.2f} s   threads: {THREADS}")
    print()
    header = f"{'sensor':<8} {'rays/scan':>10} {'points/scan':>12} {'drive scans/s':>14} {'sweep scans/s':>14}"
    print(header)
    print("-" * len(header))
    sensors = []
    for name, model in LIDARS.items():
        drive_rate, points = _time_drive(world, name, args.frames)
        sweep_rate = _time_sweep(world, scene, name, args.frames)
        rays = model.n_beams * model.azimuth_steps
        print(f"{name:<8} {rays:>10,} {points:>12,.0f} {drive_rate:>14.1f} {sweep_rate:>14.1f}")
        sensors.append({"sensor": name, "rays/scan": rays, "points/scan": round(points),
                        "drive scans/s": round(drive_rate, 1), "sweep scans/s": round(sweep_rate, 1)})  # fmt: skip
    print()
    print("drive: simulate_drive at the sensor rate (pose, moving-car scene, sweep); sweep: static scene only")
    world_row = {"triangles": len(world.static.triangles), "buildings": len(world.buildings),
                 "moving cars": len(world.movers), "build_world s": round(build_s, 2),
                 "static scene + BVH s": round(bvh_s, 2)}  # fmt: skip
    result.write({"sensors": sensors, "world": [world_row]}, args.json)


if __name__ == "__main__":
    main()
