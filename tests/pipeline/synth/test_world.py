"""The procedural street world: determinism, mesh validity, classes, road profile, facades, moving cars."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.synth.lidar import LabelledScene
from pipeline.synth.world import World, WorldConfig, build_world
from schemas.semantics import RAW_ID

STATIC_CLASSES = set(RAW_ID) - {"moving-car"}
THING_CLASSES = {"car", "moving-car", "pole", "traffic-sign", "trunk"}


@pytest.fixture(scope="module")
def world() -> World:
    return build_world(WorldConfig(), seed=0)


@pytest.fixture(scope="module")
def ground(world: World) -> LabelledScene:
    """The world's road, sidewalks and terrain only (no trees overhanging them)."""
    ground_ids = [RAW_ID["road"], RAW_ID["sidewalk"], RAW_ID["terrain"]]
    return LabelledScene(world.static.select(np.isin(world.static.raw_label, ground_ids)))


def _cast_down(scene: LabelledScene, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hit height (N,) and raw label (N,) of vertical rays from 50 m above (N, 2) points."""
    rays = np.zeros((len(xy), 6), dtype=np.float32)
    rays[:, :2], rays[:, 2], rays[:, 5] = xy, 50.0, -1.0
    hits = scene.cast(rays)
    return 50.0 - hits.t_hit, hits.raw_label


def test_same_seed_same_world_other_seed_other_world(world: World) -> None:
    again = build_world(WorldConfig(), seed=0)
    np.testing.assert_array_equal(again.static.vertices, world.static.vertices)
    np.testing.assert_array_equal(again.static.triangles, world.static.triangles)
    np.testing.assert_array_equal(again.static.raw_label, world.static.raw_label)
    np.testing.assert_array_equal(again.static.instance, world.static.instance)
    for a, b in zip(again.movers, world.movers, strict=True):
        np.testing.assert_array_equal(a.pose_at(3.7), b.pose_at(3.7))
    other = build_world(WorldConfig(), seed=1)
    same_shape = other.static.vertices.shape == world.static.vertices.shape
    assert not (same_shape and np.array_equal(other.static.vertices, world.static.vertices))


def test_another_seed_builds_every_part_of_the_world() -> None:
    """A seed other than the fixture's builds the same parts: every static class, the street grid, buildings and
    the moving cars, on one well-formed mesh."""
    config = WorldConfig()
    world = build_world(config, seed=5)
    mesh = world.static
    names = {v: k for k, v in RAW_ID.items()}
    assert {names[int(r)] for r in np.unique(mesh.raw_label)} == STATIC_CLASSES
    assert mesh.triangles.min() >= 0 and mesh.triangles.max() < len(mesh.vertices)
    assert len(world.streets.xs) == config.blocks_x + 1 and len(world.streets.ys) == config.blocks_y + 1
    assert len(world.buildings) > 0
    assert len(world.movers) == config.moving_cars


def test_mesh_is_well_formed(world: World) -> None:
    mesh = world.static
    assert mesh.vertices.dtype == np.float32 and mesh.vertices.shape[1] == 3
    assert mesh.triangles.dtype == np.int32 and mesh.triangles.shape[1] == 3
    assert mesh.raw_label.dtype == np.uint32 and mesh.raw_label.shape == (len(mesh.triangles),)
    assert mesh.instance.dtype == np.uint16 and mesh.instance.shape == (len(mesh.triangles),)
    assert mesh.triangles.min() >= 0 and mesh.triangles.max() < len(mesh.vertices)
    corners = mesh.vertices[mesh.triangles].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    assert area.min() > 1e-6, "degenerate triangles"


def test_every_class_is_built(world: World) -> None:
    names = {v: k for k, v in RAW_ID.items()}
    assert {names[int(r)] for r in np.unique(world.static.raw_label)} == STATIC_CLASSES
    assert len(world.movers) == WorldConfig().moving_cars
    assert all(np.all(car.mesh.raw_label == RAW_ID["moving-car"]) for car in world.movers)


def test_things_have_instances_and_stuff_has_none(world: World) -> None:
    mesh = world.static
    thing = np.isin(mesh.raw_label, [RAW_ID[c] for c in THING_CLASSES])
    assert np.all(mesh.instance[thing] > 0)
    stuff = np.isin(mesh.raw_label, [RAW_ID[c] for c in ("road", "sidewalk", "building", "fence", "terrain")])
    assert np.all(mesh.instance[stuff] == 0)
    # One instance is one object: a car is only car, a sign is plate + post.
    for instance in np.unique(mesh.instance[mesh.raw_label == RAW_ID["car"]])[:20]:
        assert set(np.unique(mesh.raw_label[mesh.instance == instance])) == {RAW_ID["car"]}
    mover_ids = [int(car.mesh.instance[0]) for car in world.movers]
    assert len(set(mover_ids)) == len(mover_ids) and not set(mover_ids) & set(np.unique(mesh.instance))


def test_road_crown_curbs_and_sidewalks(world: World, ground: LabelledScene) -> None:
    cfg, streets = world.config, world.streets
    mid_block = streets.ys[0] + cfg.pitch_m / 2
    x = streets.xs[1]
    lateral = np.array([0.0, cfg.lane_offset_m, cfg.road_width_m / 2 - 0.3])
    z, label = _cast_down(ground, np.c_[x + lateral, np.full(3, mid_block)])
    assert np.all(label == RAW_ID["road"])
    np.testing.assert_allclose(z, streets.road_height(np.c_[x + lateral, np.full(3, mid_block)]), atol=1e-4)
    assert z[0] == pytest.approx(cfg.road_crown_m, abs=1e-4) and z[2] < 0.01
    # Just past the curb: raised sidewalk on both sides of the street.
    curb = x + np.array([-1, 1]) * (cfg.road_width_m / 2 + 0.2)
    z, label = _cast_down(ground, np.c_[curb, np.full(2, mid_block + 1.3)])
    assert np.all(label == RAW_ID["sidewalk"])
    np.testing.assert_allclose(z, cfg.curb_height_m, atol=1e-4)


def test_facades_have_recessed_windows(world: World) -> None:
    facades = LabelledScene(world.static.select(world.static.raw_label == RAW_ID["building"]))
    for building in world.buildings[:10]:
        start, end = building.footprint[0], building.footprint[1]
        length = float(np.linalg.norm(end - start))
        u_hat = (end - start) / length
        outward = np.array([u_hat[1], -u_hat[0]])
        # Horizontal rays at the front facade from 0.5 m outside, on a 10 cm grid over its middle.
        u, z = np.meshgrid(np.arange(0.5, length - 0.5, 0.1), building.base_z + np.arange(0.3, building.height_m, 0.1))
        origin_xy = start + u.ravel()[:, None] * u_hat + 0.5 * outward
        rays = np.c_[origin_xy, z.ravel(), np.tile(np.r_[-outward, 0.0], (u.size, 1))]
        depth = facades.cast(rays).t_hit - 0.5
        flat = np.abs(depth) < 0.01
        recessed = np.abs(depth - building.window_recess_m) < 0.01
        assert flat.mean() > 0.4, "facade plane missing"
        assert recessed.mean() > 0.08, "no window recesses"
        # Recessed cells repeat along the facade: several separate window columns.
        columns = np.flatnonzero(np.diff(recessed.reshape(u.shape).any(axis=0).astype(np.int8)) == 1)
        assert len(columns) >= 2


def test_moving_cars_drive_their_lanes(world: World) -> None:
    streets = world.streets
    for car in world.movers:
        T0, T1 = car.pose_at(10.0), car.pose_at(10.5)
        step = np.linalg.norm(T1[:2, 3] - T0[:2, 3])
        assert step == pytest.approx(0.5 * car.speed_m_s, rel=1e-6) or step > 2.0  # or it jumped lanes at an end
        forward = T0[:3, 0]
        assert abs(np.dot(forward[:2], car.direction_xy)) == pytest.approx(1.0)
        offset = T0[:2, 3] - car.start_xy
        lateral = abs(car.direction_xy[0] * offset[1] - car.direction_xy[1] * offset[0])
        assert lateral == pytest.approx(streets.lane_offset_m, abs=1e-6)
    posed = world.movers_at(10.0)
    assert posed is not None and np.all(posed.raw_label == RAW_ID["moving-car"])
    near = world.movers[0].pose_at(10.0)[:2, 3]
    left_out = world.movers_at(10.0, keep_out_xy=near, keep_out_m=1.0)
    assert left_out is not None and len(left_out.triangles) < len(posed.triangles)


@pytest.mark.parametrize(
    "bad",
    [{"blocks_x": 0}, {"block_size_m": 10.0}, {"parking_offset_m": 2.0}, {"moving_cars": -1}],
)
def test_bad_config_is_refused(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        WorldConfig(**bad)  # type: ignore[arg-type]
