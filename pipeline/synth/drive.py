"""The ego vehicle's drive through the street world, and the simulated sequence of LiDAR sweeps.

The route is a random walk over the street grid that never drives the same street segment twice in the
same direction and never turns back. It follows the right lane, joins straight segments with circular
arcs at turns, and slows down for them.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from pipeline.synth.frame import SynthFrame
from pipeline.synth.lidar import LabelledScene, LidarModel, sweep
from pipeline.synth.world import StreetNetwork, World

Range = tuple[float, float]


@dataclass(frozen=True)
class DriveConfig:
    """How the ego vehicle drives."""

    speed_m_s: Range = (8.5, 11.5)  # cruise speed, drawn per street segment
    turn_speed_m_s: float = 7.0  # speed through the arcs at turns
    turn_radius_m: float = 9.0
    speed_smoothing_m: float = 20.0  # length of the moving average that ramps speed changes
    attitude_noise_deg: float = 0.3  # amplitude of the slow pitch and roll wobble
    margin_m: float = 20.0  # route length beyond what the frames need
    ego_clearance_m: float = 6.0  # moving cars closer than this to the sensor are left out of a sweep
    route_attempts: int = 64  # random walks tried before the world is declared too small

    def __post_init__(self) -> None:
        if not 0 < self.turn_speed_m_s <= self.speed_m_s[0] <= self.speed_m_s[1]:
            raise ValueError(f"need 0 < turn_speed_m_s <= speed_m_s, got {self.turn_speed_m_s}, {self.speed_m_s}")


_SAMPLE_M = 0.1  # arc-length spacing of the trajectory samples


@dataclass(frozen=True)
class Trajectory:
    """Sensor poses sampled densely along the route; ``pose_at`` interpolates them in time."""

    t_s: np.ndarray  # (K,) float64 time at each sample, ascending from 0
    s_m: np.ndarray  # (K,) float64 arc length along the route
    position: np.ndarray  # (K, 3) float64 sensor origin, world frame
    yaw: np.ndarray  # (K,) float64 heading, unwrapped (continuous), radians
    pitch: np.ndarray  # (K,) float64 radians
    roll: np.ndarray  # (K,) float64 radians

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    @property
    def length_m(self) -> float:
        return float(self.s_m[-1])

    def pose_at(self, t_s: float) -> np.ndarray:
        """(4, 4) float64 T_world_sensor at time ``t_s`` in [0, duration_s]."""
        if not 0.0 <= t_s <= self.duration_s:
            raise ValueError(f"t_s={t_s} outside the trajectory's [0, {self.duration_s:.2f}] s")
        position = np.array([np.interp(t_s, self.t_s, self.position[:, k]) for k in range(3)])
        yaw, pitch, roll = (float(np.interp(t_s, self.t_s, a)) for a in (self.yaw, self.pitch, self.roll))
        T_world_sensor = np.eye(4)
        T_world_sensor[:3, :3] = _rotation_zyx(yaw, pitch, roll)
        T_world_sensor[:3, 3] = position
        return T_world_sensor


def _rotation_zyx(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """(3, 3) R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _random_walk(streets: StreetNetwork, rng: np.random.Generator, min_length_m: float) -> tuple[list[int], float]:
    """One random walk from the middle of a random street segment, until ``min_length_m`` or stuck.

    Returns the visited nodes (the first two bound the start segment) and the length from the start point.
    """
    nodes = streets.nodes
    edge = streets.edges[rng.integers(len(streets.edges))]
    route = [int(n) for n in (edge if rng.random() < 0.5 else edge[::-1])]
    used = {(route[0], route[1])}
    length = float(np.linalg.norm(nodes[route[1]] - nodes[route[0]])) / 2
    while length < min_length_m:
        options = [n for n in streets.neighbours(route[-1]) if n != route[-2] and (route[-1], n) not in used]
        if not options:
            break
        step = options[rng.integers(len(options))]
        used.add((route[-1], step))
        length += float(np.linalg.norm(nodes[step] - nodes[route[-1]]))
        route.append(step)
    return route, length


def plan_route(streets: StreetNetwork, min_length_m: float, rng: np.random.Generator, attempts: int = 64) -> np.ndarray:
    """(M, 2) float64 route polyline along street centre lines, at least ``min_length_m`` long.

    Starts mid-segment and follows a random walk through intersections. Raises ValueError when no walk of
    ``attempts`` tries reaches the length (each directed street segment may be driven only once).
    """
    best = 0.0
    for _ in range(attempts):
        route, length = _random_walk(streets, rng, min_length_m)
        if length >= min_length_m:
            points = streets.nodes[route]
            return np.concatenate([(points[:1] + points[1:2]) / 2, points[1:]])
        best = max(best, length)
    raise ValueError(
        f"world too small: the drive needs a {min_length_m:.0f} m route but the longest of {attempts} random "
        f"routes on this {len(streets.xs) - 1}x{len(streets.ys) - 1}-block grid is {best:.0f} m; request fewer "
        f"frames or enlarge WorldConfig (blocks_x, blocks_y, block_size_m)"
    )


def _offset_polyline(points: np.ndarray, offset_m: float) -> np.ndarray:
    """(M, 2) polyline shifted ``offset_m`` to its right; corners move to where the shifted segments meet."""
    direction = np.diff(points, axis=0)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    right = np.stack([direction[:, 1], -direction[:, 0]], axis=1)
    r_in, r_out = np.r_[right[:1], right], np.r_[right, right[-1:]]
    miter = (r_in + r_out) / (1 + np.einsum("ij,ij->i", r_in, r_out))[:, None]
    return points + offset_m * miter


def _sample_path(corners: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample a polyline with arcs of ``radius_m`` filleting its corners, every ~``_SAMPLE_M`` of arc length.

    Returns xy (K, 2), heading (K,) unwrapped radians, and turning (K,) bool (sample lies on an arc).
    """
    direction = np.diff(corners, axis=0)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    heading = np.unwrap(np.arctan2(direction[:, 1], direction[:, 0]))
    # Per corner: turn angle and the tangent length it takes from both adjacent segments.
    turn = np.diff(heading)
    tangent = radius_m * np.tan(np.abs(turn) / 2)
    cut_start = np.r_[0.0, tangent]  # trimmed off each segment's start and end
    cut_end = np.r_[tangent, 0.0]
    xy_parts, heading_parts, turning_parts = [], [], []
    for k in range(len(direction)):
        a = corners[k] + cut_start[k] * direction[k]
        b = corners[k + 1] - cut_end[k] * direction[k]
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / _SAMPLE_M)) + 1)
        f = np.linspace(0.0, 1.0, n)[:-1]
        xy_parts.append(a + f[:, None] * (b - a))
        heading_parts.append(np.full(len(f), heading[k]))
        turning_parts.append(np.zeros(len(f), dtype=bool))
        if k < len(turn) and turn[k] != 0:
            # Arc from b around a centre on the turning side, sweeping the turn angle.
            side = np.sign(turn[k])
            centre = b + side * radius_m * np.array([-direction[k, 1], direction[k, 0]])
            m = max(2, int(np.ceil(radius_m * abs(turn[k]) / _SAMPLE_M)) + 1)
            angle = heading[k] + np.linspace(0.0, turn[k], m)[:-1]
            normal = np.stack([np.sin(angle), -np.cos(angle)], axis=1) * side  # centre -> path point
            xy_parts.append(centre + radius_m * normal)
            heading_parts.append(angle)
            turning_parts.append(np.ones(len(angle), dtype=bool))
    xy_parts.append(corners[-1:])
    heading_parts.append(heading[-1:])
    turning_parts.append(np.zeros(1, dtype=bool))
    return np.concatenate(xy_parts), np.concatenate(heading_parts), np.concatenate(turning_parts)


def _speed_profile(turning: np.ndarray, drive: DriveConfig, rng: np.random.Generator) -> np.ndarray:
    """(K,) speed: a cruise speed per straight stretch, ``turn_speed`` on arcs, smoothed along the path."""
    stretch = np.cumsum(np.r_[0, np.diff(turning.astype(np.int8)) != 0])  # id of each straight/arc run
    cruise = rng.uniform(drive.speed_m_s[0], drive.speed_m_s[1], stretch[-1] + 1)[stretch]
    target = np.where(turning, drive.turn_speed_m_s, cruise)
    window = max(1, int(drive.speed_smoothing_m / _SAMPLE_M))
    padded = np.pad(target, (window // 2, window - 1 - window // 2), mode="edge")
    return np.convolve(padded, np.ones(window) / window, mode="valid")


def _wobble(s_m: np.ndarray, amplitude_rad: float, rng: np.random.Generator) -> np.ndarray:
    """(K,) slow pseudo-random angle: three sinusoids over arc length with random wavelengths and phases."""
    wavelength = rng.uniform(8.0, 40.0, 3)
    phase = rng.uniform(0.0, 2 * np.pi, 3)
    waves = np.sin(2 * np.pi * s_m[:, None] / wavelength + phase).sum(axis=1)
    return amplitude_rad * waves / 3


def make_trajectory(
    world: World, mount_height_m: float, min_length_m: float, rng: np.random.Generator, drive: DriveConfig
) -> Trajectory:
    """A drive in the right lane along a random route of at least ``min_length_m`` (ValueError if none fits)."""
    streets = world.streets
    # Arcs shorten the route by at most (2 - pi / 2) * radius per turn; ask for that much extra.
    turn_allowance = 0.5 * drive.turn_radius_m * min_length_m / world.config.pitch_m
    route = plan_route(streets, min_length_m + turn_allowance, rng, drive.route_attempts)
    xy, yaw, turning = _sample_path(_offset_polyline(route, streets.lane_offset_m), drive.turn_radius_m)
    s_m = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    speed = _speed_profile(turning, drive, rng)
    # Time from arc length: integrate ds / v with the trapezoid rule.
    t_s = np.r_[0.0, np.cumsum(np.diff(s_m) * 0.5 * (1 / speed[1:] + 1 / speed[:-1]))]
    z = streets.road_height(xy) + mount_height_m
    amplitude = np.deg2rad(drive.attitude_noise_deg)
    return Trajectory(t_s, s_m, np.c_[xy, z], yaw, _wobble(s_m, amplitude, rng), _wobble(s_m, amplitude, rng))


def simulate_drive(
    world: World,
    model: LidarModel,
    n_frames: int,
    seed: int,
    rate_hz: float | None = None,
    drive: DriveConfig | None = None,
    nthreads: int = 0,
) -> Iterator[SynthFrame]:
    """Sweeps of ``model`` every ``1 / rate_hz`` s (default: the model's rate) along a random drive.

    Deterministic from ``seed``. The route and trajectory are planned here, before the first frame, so a
    world too small for ``n_frames`` raises ValueError immediately. ``nthreads`` bounds Open3D's threads
    (0 = all cores).
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    rate = model.rate_hz if rate_hz is None else rate_hz
    if rate <= 0:
        raise ValueError(f"rate_hz must be > 0, got {rate}")
    drive = DriveConfig() if drive is None else drive
    route_seed, sweep_seed = np.random.SeedSequence(seed).spawn(2)
    duration = (n_frames - 1) / rate
    min_length = duration * drive.speed_m_s[1] + drive.margin_m
    trajectory = make_trajectory(world, model.mount_height_m, min_length, np.random.default_rng(route_seed), drive)
    if trajectory.duration_s < duration:
        raise ValueError(f"trajectory lasts {trajectory.duration_s:.1f} s, {n_frames} frames need {duration:.1f} s")
    scene = LabelledScene(world.static, nthreads)
    return _frames(world, model, scene, trajectory, n_frames, rate, np.random.default_rng(sweep_seed), drive, nthreads)


def _frames(
    world: World,
    model: LidarModel,
    scene: LabelledScene,
    trajectory: Trajectory,
    n_frames: int,
    rate_hz: float,
    rng: np.random.Generator,
    drive: DriveConfig,
    nthreads: int,
) -> Iterator[SynthFrame]:
    for k in range(n_frames):
        t_s = k / rate_hz
        T_world_sensor = trajectory.pose_at(t_s)
        movers = world.movers_at(t_s, T_world_sensor[:2, 3], drive.ego_clearance_m)
        dynamic = LabelledScene(movers, nthreads) if movers is not None else None
        result = sweep(scene, model, T_world_sensor, rng, dynamic)
        yield SynthFrame(*result, T_world_sensor=T_world_sensor, timestamp_s=t_s)
