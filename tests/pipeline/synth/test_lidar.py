"""Sensor models, the ray-cast sweep and the simulated drive, checked against the world's geometry."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.synth.drive import simulate_drive
from pipeline.synth.frame import SynthFrame
from pipeline.synth.lidar import HDL32E, HDL64E, LIDARS, LabelledScene, LidarModel, lidar_model, sweep
from pipeline.synth.world import World, WorldConfig, build_world
from schemas.semantics import RAW_ID

MOVING = RAW_ID["moving-car"]


@pytest.fixture(scope="module")
def world() -> World:
    return build_world(WorldConfig(), seed=0)


@pytest.fixture(scope="module")
def scene(world: World) -> LabelledScene:
    return LabelledScene(world.static)


@pytest.fixture(scope="module")
def tour(world: World) -> list[SynthFrame]:
    """HDL-64E sweeps 1 s apart: ~250 m of driving through intersections and past moving cars."""
    return list(simulate_drive(world, HDL64E, 25, seed=3, rate_hz=1.0))


@pytest.fixture(scope="module", params=["hdl64e", "hdl32e"])
def drive(request: pytest.FixtureRequest, world: World) -> tuple[LidarModel, list[SynthFrame]]:
    """A few consecutive sweeps at the sensor's own rate."""
    model = LIDARS[request.param]
    return model, list(simulate_drive(world, model, 6, seed=1))


def _to_world(frame: SynthFrame) -> np.ndarray:
    return frame.points.astype(np.float64) @ frame.T_world_sensor[:3, :3].T + frame.T_world_sensor[:3, 3]


def test_registry_and_presets() -> None:
    assert lidar_model("hdl64e") is HDL64E and lidar_model("HDL32E") is HDL32E
    with pytest.raises(ValueError, match="hdl32e, hdl64e"):
        lidar_model("vlp16")
    assert HDL64E.n_beams == 64 and HDL32E.n_beams == 32
    assert HDL64E.elevations_deg[0] == pytest.approx(-24.9) and HDL64E.elevations_deg[-1] == pytest.approx(2.0)
    assert HDL32E.elevations_deg[0] == pytest.approx(-30.67) and HDL32E.elevations_deg[-1] == pytest.approx(10.67)
    assert HDL64E.rate_hz == 10.0 and HDL32E.rate_hz == 20.0
    with pytest.raises(ValueError, match="ascending"):
        LidarModel("bad", (1.0, 0.0), 10, 10.0, 100.0, 1.0, 0.02, 0.0, 50.0, 1.7)


def test_sweep_is_deterministic_in_its_rng(world: World, scene: LabelledScene) -> None:
    T_world_sensor = np.eye(4)
    T_world_sensor[:3, 3] = [world.streets.xs[1] + 1.75, world.config.pitch_m / 2, 1.8]
    a = sweep(scene, HDL32E, T_world_sensor, np.random.default_rng(7))
    b = sweep(scene, HDL32E, T_world_sensor, np.random.default_rng(7))
    c = sweep(scene, HDL32E, T_world_sensor, np.random.default_rng(8))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert len(a.points) != len(c.points) or not np.array_equal(a.points, c.points)


def test_drive_is_deterministic_in_its_seed(world: World) -> None:
    first = list(simulate_drive(world, HDL32E, 2, seed=11))
    again = list(simulate_drive(world, HDL32E, 2, seed=11))
    other = list(simulate_drive(world, HDL32E, 2, seed=12))
    for f, g in zip(first, again, strict=True):
        np.testing.assert_array_equal(f.points, g.points)
        np.testing.assert_array_equal(f.raw_label, g.raw_label)
        np.testing.assert_array_equal(f.T_world_sensor, g.T_world_sensor)
    assert not np.allclose(first[0].T_world_sensor, other[0].T_world_sensor)


def test_frame_fields(drive: tuple[LidarModel, list[SynthFrame]]) -> None:
    model, frames = drive
    for k, frame in enumerate(frames):
        n = len(frame.points)
        assert frame.points.dtype == np.float32 and frame.points.shape == (n, 3)
        assert frame.intensity.dtype == np.float32 and frame.intensity.shape == (n,)
        assert frame.ring.dtype == np.uint8 and frame.raw_label.dtype == np.uint32
        assert frame.instance.dtype == np.uint16 and frame.T_world_sensor.shape == (4, 4)
        assert frame.timestamp_s == pytest.approx(k / model.rate_hz)
        assert np.all((frame.intensity >= 0) & (frame.intensity <= 1))
        assert set(np.unique(frame.raw_label)) <= set(RAW_ID.values())


def test_point_counts_are_plausible(drive: tuple[LidarModel, list[SynthFrame]]) -> None:
    model, frames = drive
    low, high = {"hdl64e": (80_000, 130_000), "hdl32e": (20_000, 40_000)}[model.name]
    for frame in frames:
        assert low <= len(frame.points) <= high


def test_returns_follow_the_beam_geometry(drive: tuple[LidarModel, list[SynthFrame]]) -> None:
    model, frames = drive
    elevations = np.asarray(model.elevations_deg)
    for frame in frames:
        points = frame.points.astype(np.float64)
        assert frame.ring.max() < model.n_beams
        assert len(np.unique(frame.ring)) == model.n_beams
        elevation = np.rad2deg(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
        np.testing.assert_allclose(elevation, elevations[frame.ring], atol=0.01)
        ranges = np.linalg.norm(points, axis=1)
        assert ranges.min() >= model.min_range_m - 1e-4 and ranges.max() <= model.max_range_m + 1e-4


def test_consecutive_frames_are_rate_consistent(drive: tuple[LidarModel, list[SynthFrame]]) -> None:
    model, frames = drive
    positions = np.array([f.T_world_sensor[:3, 3] for f in frames])
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert np.all((steps > 6.0 / model.rate_hz) & (steps < 14.0 / model.rate_hz))
    # The sensor's x axis points along the motion (yaw follows the heading).
    forward = np.array([f.T_world_sensor[:3, 0] for f in frames[:-1]])
    assert np.all(np.einsum("ij,ij->i", forward, np.diff(positions, axis=0)) / steps > 0.98)


def test_long_drive_sees_every_class(tour: list[SynthFrame]) -> None:
    names = {v: k for k, v in RAW_ID.items()}
    seen = {names[int(r)] for f in tour for r in np.unique(f.raw_label)}
    assert seen == set(RAW_ID)


def test_static_points_lie_on_the_mesh(world: World, scene: LabelledScene, tour: list[SynthFrame]) -> None:
    noise = HDL64E.range_noise_m
    for frame in tour[::4]:
        static = frame.raw_label != MOVING
        distance = scene.distance(_to_world(frame)[static])
        assert np.median(distance) < noise
        assert distance.max() < 8 * noise


def test_moving_car_points_lie_on_the_posed_movers(world: World, tour: list[SynthFrame]) -> None:
    checked = 0
    for frame in tour:
        moving = frame.raw_label == MOVING
        if moving.sum() < 20:
            continue
        movers = world.movers_at(frame.timestamp_s)
        assert movers is not None
        assert LabelledScene(movers).distance(_to_world(frame)[moving]).max() < 8 * HDL64E.range_noise_m
        checked += 1
    assert checked >= 2


def test_road_points_lie_on_the_road_surface(world: World, tour: list[SynthFrame]) -> None:
    for frame in tour[::3]:
        road = _to_world(frame)[frame.raw_label == RAW_ID["road"]]
        height_error = road[:, 2] - world.streets.road_height(road[:, :2])
        assert np.abs(height_error).max() < 8 * HDL64E.range_noise_m
        assert np.percentile(np.abs(height_error), 99) < 3 * HDL64E.range_noise_m


def test_labels_are_those_of_the_hit_triangles(world: World, scene: LabelledScene, tour: list[SynthFrame]) -> None:
    buildings = LabelledScene(world.static.select(world.static.raw_label == RAW_ID["building"]))
    for frame in tour[::6]:
        # Re-cast noise-free rays through the returned points, static and moving scenes merged.
        directions_sensor = frame.points / np.linalg.norm(frame.points, axis=1, keepdims=True)
        directions_world = directions_sensor.astype(np.float64) @ frame.T_world_sensor[:3, :3].T
        rays = np.c_[np.broadcast_to(frame.T_world_sensor[:3, 3], directions_world.shape), directions_world]
        hits = scene.cast(rays)
        movers = world.movers_at(frame.timestamp_s, frame.T_world_sensor[:2, 3], 6.0)
        if movers is not None:
            moving_hits = LabelledScene(movers).cast(rays)
            nearer = moving_hits.t_hit < hits.t_hit
            hits = hits._replace(raw_label=np.where(nearer, moving_hits.raw_label, hits.raw_label))
        assert np.mean(hits.raw_label == frame.raw_label) > 0.995
        on_building = buildings.distance(_to_world(frame)[frame.raw_label == RAW_ID["building"]])
        assert on_building.max() < 8 * HDL64E.range_noise_m


def test_too_small_world_is_refused() -> None:
    tiny = build_world(WorldConfig(blocks_x=1, blocks_y=1, block_size_m=30.0, moving_cars=0), seed=0)
    with pytest.raises(ValueError, match="world too small"):
        simulate_drive(tiny, HDL64E, 3000, seed=0)
    assert len(list(simulate_drive(tiny, HDL32E, 3, seed=0))) == 3
