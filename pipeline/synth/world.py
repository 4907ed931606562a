"""A procedural street world for the synthetic LiDAR data set.

A grid of square city blocks separated by crowned two-lane streets with parking strips. Each block is a
slab raised by a curb: a sidewalk ring and grass lots, with terraced buildings along its four sides whose
facades carry recessed windows on a regular grid and a door; gaps between buildings get fences or hedges.
Sidewalks carry trees (trunk + crown), street lights and traffic signs; parked cars line the curbs and
moving cars drive the lanes. Outside the outer streets lies a terrain border with a fence and trees.

Frames: world x east, y north, z up, metres. The road is at z = 0 along the curbs (its centre line is
``road_crown_m`` higher); sidewalks and lots are at ``curb_height_m``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from schemas.semantics import RAW_ID

Range = tuple[float, float]


@dataclass(frozen=True)
class WorldConfig:
    """Seed-independent layout and density parameters; ``(lo, hi)`` pairs are uniform ranges."""

    blocks_x: int = 3  # city blocks along x; there are blocks_x + 1 north-south streets
    blocks_y: int = 3  # city blocks along y; there are blocks_y + 1 east-west streets
    block_size_m: float = 60.0  # side of a square block, curb to curb (sidewalks included)
    road_width_m: float = 12.0  # street width curb to curb: two lanes and two parking strips
    lane_offset_m: float = 1.75  # lane centre from the street centre line (right-hand traffic)
    parking_offset_m: float = 4.8  # parked-car centre from the street centre line
    road_crown_m: float = 0.06  # road centre line height above the gutters
    curb_height_m: float = 0.15  # sidewalk and lot height above the gutter
    sidewalk_width_m: float = 3.0  # paved ring along every curb
    border_width_m: float = 40.0  # terrain strip outside the outer streets
    floors: tuple[int, int] = (2, 7)  # storeys per building, inclusive
    floor_height_m: Range = (3.0, 3.6)
    building_width_m: Range = (10.0, 24.0)  # frontage along the street
    building_depth_m: Range = (10.0, 18.0)
    setback_prob: float = 0.5  # chance a building stands back from the sidewalk edge
    setback_m: Range = (1.0, 4.0)
    gap_prob: float = 0.35  # chance of a gap after a building (else the next one is attached)
    gap_m: Range = (3.0, 9.0)
    window_spacing_m: Range = (2.4, 3.6)  # window pitch along a facade, one value per building
    window_width_m: Range = (1.0, 1.5)
    window_height_m: Range = (1.3, 1.8)
    window_recess_m: Range = (0.2, 0.4)  # depth of window and door recesses behind the facade
    fence_prob: float = 0.5  # chance a building gap is fenced
    hedge_prob: float = 0.4  # chance a gap (if not fenced) or a front yard gets a hedge
    tree_spacing_m: Range = (7.0, 14.0)  # spacing of tree pits along a sidewalk
    tree_prob: float = 0.7  # chance a tree pit is planted
    border_trees_per_100m: float = 12.0  # trees scattered behind the border fence
    pole_spacing_m: float = 30.0  # street lights along every sidewalk
    sign_prob: float = 0.6  # chance of a traffic sign near the start corner of a sidewalk
    parked_car_prob: float = 0.45  # chance a 6 m parking slot is taken
    moving_cars: int = 12
    moving_speed_m_s: Range = (5.0, 11.0)

    def __post_init__(self) -> None:
        if self.blocks_x < 1 or self.blocks_y < 1:
            raise ValueError(f"blocks_x and blocks_y must be >= 1, got {self.blocks_x} x {self.blocks_y}")
        min_block = 2 * self.sidewalk_width_m + 2 * self.building_width_m[0]
        if self.block_size_m < min_block:
            raise ValueError(f"block_size_m={self.block_size_m} too small; need >= {min_block} for two buildings")
        half_road = self.road_width_m / 2
        if not 0 < self.lane_offset_m < self.parking_offset_m - 2.0 < half_road - 3.0:
            raise ValueError(
                f"need 0 < lane_offset_m + 2 < parking_offset_m < road_width_m / 2 - 1, got lane_offset_m="
                f"{self.lane_offset_m}, parking_offset_m={self.parking_offset_m}, road_width_m={self.road_width_m}"
            )
        if self.moving_cars < 0:
            raise ValueError(f"moving_cars must be >= 0, got {self.moving_cars}")

    @property
    def pitch_m(self) -> float:
        """Distance between neighbouring parallel street centre lines."""
        return self.block_size_m + self.road_width_m


@dataclass(frozen=True)
class LabelledMesh:
    """A triangle mesh with a SemanticKITTI raw id and an instance id per triangle."""

    vertices: np.ndarray  # (V, 3) float32
    triangles: np.ndarray  # (T, 3) int32
    raw_label: np.ndarray  # (T,) uint32, schemas.semantics.RAW_ID values
    instance: np.ndarray  # (T,) uint16, 0 = stuff

    def select(self, keep: np.ndarray) -> LabelledMesh:
        """The triangles where ``keep`` (T,) bool is true (vertices are kept as they are)."""
        return LabelledMesh(self.vertices, self.triangles[keep], self.raw_label[keep], self.instance[keep])

    def transformed(self, T_a_mesh: np.ndarray) -> LabelledMesh:
        """The mesh with its vertices mapped by the (4, 4) transform ``T_a_mesh``."""
        vertices_a = self.vertices.astype(np.float64) @ T_a_mesh[:3, :3].T + T_a_mesh[:3, 3]
        return LabelledMesh(vertices_a.astype(np.float32), self.triangles, self.raw_label, self.instance)

    @staticmethod
    def concatenate(meshes: list[LabelledMesh]) -> LabelledMesh:
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        return LabelledMesh(
            np.concatenate([m.vertices for m in meshes]),
            np.concatenate([m.triangles + o for m, o in zip(meshes, offsets, strict=True)]).astype(np.int32),
            np.concatenate([m.raw_label for m in meshes]),
            np.concatenate([m.instance for m in meshes]),
        )


@dataclass(frozen=True)
class StreetNetwork:
    """The street grid: intersections (nodes), street segments between neighbours (edges), the road profile."""

    xs: np.ndarray  # (nx + 1,) float64 x of the north-south street centre lines
    ys: np.ndarray  # (ny + 1,) float64 y of the east-west street centre lines
    road_half_width_m: float
    lane_offset_m: float
    crown_m: float

    @property
    def nodes(self) -> np.ndarray:
        """(K, 2) float64 intersection centres; node ``ix * len(ys) + iy`` is at ``(xs[ix], ys[iy])``."""
        gx, gy = np.meshgrid(self.xs, self.ys, indexing="ij")
        return np.stack([gx.ravel(), gy.ravel()], axis=1)

    @property
    def edges(self) -> np.ndarray:
        """(E, 2) int64 node pairs of neighbouring intersections, each street segment once."""
        ids = np.arange(len(self.xs) * len(self.ys)).reshape(len(self.xs), len(self.ys))
        along_x = np.stack([ids[:-1].ravel(), ids[1:].ravel()], axis=1)
        along_y = np.stack([ids[:, :-1].ravel(), ids[:, 1:].ravel()], axis=1)
        return np.concatenate([along_x, along_y])

    def neighbours(self, node: int) -> list[int]:
        """Intersections one street segment away from ``node``."""
        ix, iy = divmod(node, len(self.ys))
        steps = [(ix + dx, iy + dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))]
        return [jx * len(self.ys) + jy for jx, jy in steps if 0 <= jx < len(self.xs) and 0 <= jy < len(self.ys)]

    def road_height(self, xy: np.ndarray) -> np.ndarray:
        """(N,) road surface z at (N, 2) points on the road: the higher of the crossing streets' crowns."""
        dx = np.abs(xy[:, :1] - self.xs[None]).min(axis=1)
        dy = np.abs(xy[:, 1:2] - self.ys[None]).min(axis=1)
        return np.maximum(self.profile_height(dx), self.profile_height(dy))

    def profile_height(self, lateral_m: np.ndarray) -> np.ndarray:
        """(N,) road height at (N,) distances from a street centre line (0 beyond the curbs).

        A piecewise-linear parabola through the 5 profile vertices of the road mesh.
        """
        u = np.array([-1.0, -0.5, 0.0, 0.5, 1.0]) * self.road_half_width_m
        return np.interp(lateral_m, u, self.crown_m * (1 - (u / self.road_half_width_m) ** 2), left=0.0, right=0.0)


@dataclass(frozen=True)
class Building:
    """A building's box; its first footprint edge is the street facade (with the door)."""

    footprint: np.ndarray  # (4, 2) float64 world xy corners, counter-clockwise
    base_z: float
    height_m: float
    window_recess_m: float


@dataclass(frozen=True)
class MovingCar:
    """A car driving a street back and forth: along its right lane, then back in the opposite lane.

    Its loop is ``2 * street_length_m`` long; at the street ends it jumps across to the other lane.
    """

    mesh: LabelledMesh  # car frame: x forward, y left, z up, origin on the ground under the car centre
    start_xy: np.ndarray  # (2,) float64 street centre-line start (an end intersection)
    direction_xy: np.ndarray  # (2,) float64 unit direction of the outbound leg
    street_length_m: float
    lane_offset_m: float
    speed_m_s: float
    phase_m: float  # loop arc length at t = 0
    road_z: float  # road height at the lane

    def pose_at(self, t_s: float) -> np.ndarray:
        """(4, 4) float64 T_world_car at time ``t_s``."""
        s = (self.phase_m + self.speed_m_s * t_s) % (2 * self.street_length_m)
        heading = self.direction_xy if s < self.street_length_m else -self.direction_xy
        along = s if s < self.street_length_m else 2 * self.street_length_m - s
        xy = self.start_xy + along * self.direction_xy + self.lane_offset_m * _right(heading)
        T_world_car = np.eye(4)
        T_world_car[:3, :3] = _rot_z(np.array([np.arctan2(heading[1], heading[0])]))[0]
        T_world_car[:3, 3] = [xy[0], xy[1], self.road_z]
        return T_world_car


@dataclass(frozen=True)
class World:
    """A built world: static labelled mesh, street network, building boxes and moving cars."""

    config: WorldConfig
    seed: int
    static: LabelledMesh
    streets: StreetNetwork
    buildings: tuple[Building, ...]
    movers: tuple[MovingCar, ...]

    def movers_at(
        self, t_s: float, keep_out_xy: np.ndarray | None = None, keep_out_m: float = 0.0
    ) -> LabelledMesh | None:
        """The moving cars posed at time ``t_s`` in the world frame, or None when there are none.

        Cars whose centre is within ``keep_out_m`` of ``keep_out_xy`` (2,) are left out: the ego vehicle
        drives the same lanes without collision handling, and a car around the sensor would enclose it.
        """
        meshes = []
        for car in self.movers:
            T_world_car = car.pose_at(t_s)
            if keep_out_xy is not None and np.hypot(*(T_world_car[:2, 3] - keep_out_xy)) < keep_out_m:
                continue
            meshes.append(car.mesh.transformed(T_world_car))
        return LabelledMesh.concatenate(meshes) if meshes else None


# ---------------------------------------------------------------------------------------------------------
# Geometry primitives: each returns vertices (V, 3) float64 and triangles (T, 3) int64.

# Unit cube corners, index x + 2y + 4z, and its 6 faces as quads.
_BOX_CORNERS = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], dtype=np.float64)
_BOX_QUADS = np.array([[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]])
_BOX_TRIANGLES = np.concatenate([_BOX_QUADS[:, [0, 1, 2]], _BOX_QUADS[:, [0, 2, 3]]])


def _right(direction_xy: np.ndarray) -> np.ndarray:
    """The unit vector(s) 90 degrees clockwise of (..., 2) directions: the right-hand side when driving."""
    return np.stack([direction_xy[..., 1], -direction_xy[..., 0]], axis=-1)


def _rot_z(yaw: np.ndarray) -> np.ndarray:
    """(B, 3, 3) rotations about z by (B,) yaw angles in radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((len(yaw), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def _quads(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two triangles per quad from (Q, 4, 3) corners in cyclic order."""
    offsets = 4 * np.arange(len(corners))[:, None, None]
    triangles = (np.array([[0, 1, 2], [0, 2, 3]])[None] + offsets).reshape(-1, 3)
    return corners.reshape(-1, 3), triangles


def _hexahedra(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed 12-triangle solids from (B, 8, 3) corners ordered like ``_BOX_CORNERS``."""
    triangles = (_BOX_TRIANGLES[None] + 8 * np.arange(len(corners))[:, None, None]).reshape(-1, 3)
    return corners.reshape(-1, 3), triangles


def _boxes(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned boxes between (B, 3) ``lo`` and ``hi`` corners."""
    return _hexahedra(lo[:, None] + _BOX_CORNERS[None] * (hi - lo)[:, None])


def _oriented_boxes(centre: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boxes of (B, 3) ``size`` (length along yaw, width, height), (B, 3) bottom-face ``centre``, (B,) yaw."""
    local = (_BOX_CORNERS - [0.5, 0.5, 0.0])[None] * size[:, None]
    return _hexahedra(np.einsum("bij,bkj->bki", _rot_z(yaw), local) + centre[:, None])


def _instances(
    vertices: np.ndarray, triangles: np.ndarray, scale: np.ndarray, yaw: np.ndarray, offset: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """B copies of a template mesh, each scaled by (B, 3) ``scale``, turned by (B,) yaw, moved by (B, 3)."""
    posed = np.einsum("bij,bkj->bki", _rot_z(yaw), vertices[None] * scale[:, None]) + offset[:, None]
    all_triangles = triangles[None] + len(vertices) * np.arange(len(scale))[:, None, None]
    return posed.reshape(-1, 3), all_triangles.reshape(-1, 3)


@lru_cache(maxsize=4)
def _cylinder(segments: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit-radius cylinder from z = 0 to 1 about the z axis, with both caps."""
    angle = 2 * np.pi * np.arange(segments) / segments
    ring = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    vertices = np.concatenate(
        [np.c_[ring, np.zeros(segments)], np.c_[ring, np.ones(segments)], [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]]
    )
    k, k1 = np.arange(segments), (np.arange(segments) + 1) % segments
    top, bottom_centre, top_centre = k + segments, np.full(segments, 2 * segments), np.full(segments, 2 * segments + 1)
    triangles = np.concatenate(
        [
            np.stack([k, k1, k1 + segments], axis=1),
            np.stack([k, k1 + segments, top], axis=1),
            np.stack([bottom_centre, k1, k], axis=1),
            np.stack([top_centre, top, k1 + segments], axis=1),
        ]
    )
    return vertices, triangles


@lru_cache(maxsize=1)
def _sphere() -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere (one midpoint subdivision: 42 vertices, 80 triangles)."""
    phi = (1 + 5**0.5) / 2
    vertices = np.array(
        [[-1, phi, 0], [1, phi, 0], [-1, -phi, 0], [1, -phi, 0], [0, -1, phi], [0, 1, phi],
         [0, -1, -phi], [0, 1, -phi], [phi, 0, -1], [phi, 0, 1], [-phi, 0, -1], [-phi, 0, 1]],
        dtype=np.float64,
    )  # fmt: skip
    faces = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
         [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    )  # fmt: skip
    # Midpoint subdivision: one new vertex per unique edge, four triangles per face.
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique_edges, edge_index = np.unique(edges, axis=0, return_inverse=True)
    mid = len(vertices) + edge_index.reshape(3, -1).T  # (F, 3): midpoints of edges 01, 12, 20
    vertices = np.concatenate([vertices, vertices[unique_edges].mean(axis=1)])
    a, b, c = faces.T
    m01, m12, m20 = mid.T
    faces = np.concatenate(
        [np.stack(t, axis=1) for t in ((a, m01, m20), (b, m12, m01), (c, m20, m12), (m01, m12, m20))]
    )
    return vertices / np.linalg.norm(vertices, axis=1, keepdims=True), faces


# ---------------------------------------------------------------------------------------------------------
# Assembly helpers.


class _MeshBuilder:
    """Collects labelled parts of the static mesh."""

    def __init__(self) -> None:
        self._parts: list[LabelledMesh] = []
        self._next_instance = 1

    def new_instances(self, n: int) -> np.ndarray:
        """(n,) fresh instance ids."""
        ids = np.arange(self._next_instance, self._next_instance + n)
        self._next_instance += n
        if self._next_instance > np.iinfo(np.uint16).max:
            raise ValueError(f"world has more than {np.iinfo(np.uint16).max} instances; use a smaller WorldConfig")
        return ids

    def add(self, vertices: np.ndarray, triangles: np.ndarray, label: str, instance: np.ndarray | int = 0) -> None:
        """Add a part; ``instance`` is one id for all triangles or (T,) ids."""
        n = len(triangles)
        self._parts.append(
            LabelledMesh(
                vertices.astype(np.float32),
                triangles.astype(np.int32),
                np.full(n, RAW_ID[label], dtype=np.uint32),
                np.broadcast_to(np.asarray(instance, dtype=np.uint16), (n,)).copy(),
            )
        )

    def build(self) -> LabelledMesh:
        return LabelledMesh.concatenate(self._parts)


@dataclass(frozen=True)
class _Frontage:
    """A straight curb with ground behind it: u runs along the curb, v from the curb into the lot."""

    origin_xy: np.ndarray  # (2,) curb start
    u_hat: np.ndarray  # (2,) unit along the curb; the street lies on its right
    length_m: float

    def to_world(self, u: np.ndarray, v: np.ndarray, z: np.ndarray | float) -> np.ndarray:
        """(N, 3) world points at frontage coordinates (N,) u, v and height z."""
        inward = -_right(self.u_hat)
        xy = self.origin_xy + np.asarray(u)[:, None] * self.u_hat + np.asarray(v)[:, None] * inward
        return np.c_[xy, np.broadcast_to(z, xy[:, 0].shape)]

    @property
    def yaw(self) -> float:
        """Heading of u in the world."""
        return float(np.arctan2(self.u_hat[1], self.u_hat[0]))


def _uniform(rng: np.random.Generator, bounds: Range, size: int | None = None) -> np.ndarray:
    return rng.uniform(bounds[0], bounds[1], size)


# ---------------------------------------------------------------------------------------------------------
# Ground: roads, block slabs, border.


def _add_roads(builder: _MeshBuilder, streets: StreetNetwork) -> None:
    """One crowned strip per street, spanning the whole grid; strips overlap at intersections."""
    hw = streets.road_half_width_m
    u = np.array([-1.0, -0.5, 0.0, 0.5, 1.0]) * hw
    z = streets.profile_height(np.abs(u))
    # (4 lateral cells, 4 corners) quads across the profile; each runs the full street length.
    lateral = np.stack([u[:-1], u[1:], u[1:], u[:-1]], axis=1)
    height = np.stack([z[:-1], z[1:], z[1:], z[:-1]], axis=1)
    for centres, span, axis in ((streets.xs, streets.ys, 0), (streets.ys, streets.xs, 1)):
        along = np.broadcast_to([span[0] - hw, span[0] - hw, span[-1] + hw, span[-1] + hw], lateral.shape)
        for centre in centres:
            xy = (lateral + centre, along) if axis == 0 else (along, lateral + centre)
            builder.add(*_quads(np.stack([*xy, height], axis=-1)), "road")


def _add_slab(
    builder: _MeshBuilder, lo_xy: np.ndarray, hi_xy: np.ndarray, bands: tuple[float, float, float, float], h: float
) -> None:
    """A raised rectangle: sidewalk bands of width ``bands`` (south, east, north, west; 0 = none), terrain inside.

    Its sides are curbs: sidewalk where a band meets them, terrain otherwise.
    """
    south, east, north, west = bands
    xs = np.array([lo_xy[0], lo_xy[0] + west, hi_xy[0] - east, hi_xy[0]])
    ys = np.array([lo_xy[1], lo_xy[1] + south, hi_xy[1] - north, hi_xy[1]])
    for i in range(3):
        for j in range(3):
            if xs[i + 1] - xs[i] <= 0 or ys[j + 1] - ys[j] <= 0:
                continue
            paved = (i == 0 and west > 0) or (i == 2 and east > 0) or (j == 0 and south > 0) or (j == 2 and north > 0)
            corners = [[xs[i], ys[j], h], [xs[i + 1], ys[j], h], [xs[i + 1], ys[j + 1], h], [xs[i], ys[j + 1], h]]
            builder.add(*_quads(np.array([corners])), "sidewalk" if paved else "terrain")
    ring = np.array([[lo_xy[0], lo_xy[1]], [hi_xy[0], lo_xy[1]], [hi_xy[0], hi_xy[1]], [lo_xy[0], hi_xy[1]]])
    for side, band in enumerate(bands):
        a, b = ring[side], ring[(side + 1) % 4]
        curb = np.array([[[*a, 0.0], [*b, 0.0], [*b, h], [*a, h]]])
        builder.add(*_quads(curb), "sidewalk" if band > 0 else "terrain")


def _add_blocks(builder: _MeshBuilder, cfg: WorldConfig, streets: StreetNetwork) -> list[list[_Frontage]]:
    """One slab per block; returns each block's four curbs, counter-clockwise from its south side."""
    hw, sw = cfg.road_width_m / 2, cfg.sidewalk_width_m
    directions = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    blocks = []
    for x0, x1 in zip(streets.xs[:-1], streets.xs[1:], strict=True):
        for y0, y1 in zip(streets.ys[:-1], streets.ys[1:], strict=True):
            lo, hi = np.array([x0 + hw, y0 + hw]), np.array([x1 - hw, y1 - hw])
            _add_slab(builder, lo, hi, (sw, sw, sw, sw), cfg.curb_height_m)
            corners = np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]])
            blocks.append([_Frontage(c, d, cfg.block_size_m) for c, d in zip(corners, directions, strict=True)])
    return blocks


def _add_outskirts(builder: _MeshBuilder, cfg: WorldConfig, streets: StreetNetwork) -> list[_Frontage]:
    """Border slabs around the road grid (sidewalk along the outer streets, terrain beyond); returns their curbs."""
    hw, sw, h, width = cfg.road_width_m / 2, cfg.sidewalk_width_m, cfg.curb_height_m, cfg.border_width_m
    rx0, ry0, rx1, ry1 = streets.xs[0] - hw, streets.ys[0] - hw, streets.xs[-1] + hw, streets.ys[-1] + hw
    # Four strips (the south and north ones reach around the sidewalk corners): lo, hi, bands, curb start, curb u.
    strips = [
        ((rx0 - sw, ry0 - width), (rx1 + sw, ry0), (0.0, 0.0, sw, 0.0), (rx1 + sw, ry0), (-1.0, 0.0)),
        ((rx1, ry0), (rx1 + width, ry1), (0.0, 0.0, 0.0, sw), (rx1, ry1), (0.0, -1.0)),
        ((rx0 - sw, ry1), (rx1 + sw, ry1 + width), (sw, 0.0, 0.0, 0.0), (rx0 - sw, ry1), (1.0, 0.0)),
        ((rx0 - width, ry0), (rx0, ry1), (0.0, sw, 0.0, 0.0), (rx0, ry0), (0.0, 1.0)),
    ]
    curbs = []
    for lo, hi, bands, start, u_hat in strips:
        _add_slab(builder, np.array(lo), np.array(hi), bands, h)
        length = float(np.abs(np.subtract(hi, lo) @ np.abs(u_hat)))
        curbs.append(_Frontage(np.array(start), np.array(u_hat), length))
    # Terrain squares in the four corners the strips leave open.
    for corner in ((rx0 - width, ry0 - width), (rx1 + sw, ry0 - width), (rx1 + sw, ry1), (rx0 - width, ry1)):
        corner_lo = np.array(corner)
        _add_slab(builder, corner_lo, corner_lo + np.array([width - sw, width]), (0.0, 0.0, 0.0, 0.0), h)
    return curbs


# ---------------------------------------------------------------------------------------------------------
# Buildings.


def _facade_quads(u_breaks: np.ndarray, v_breaks: np.ndarray, recessed: np.ndarray, depth: float) -> np.ndarray:
    """(Q, 4, 3) quads of a wall in (u along, v up, w outward) coordinates.

    The wall is a grid of cells between ``u_breaks`` (nu + 1,) and ``v_breaks`` (nv + 1,); cells where
    ``recessed`` (nv, nu) is true sit ``depth`` behind the facade, with reveals where they meet flat cells.
    """
    u0, v0 = np.meshgrid(u_breaks[:-1], v_breaks[:-1])
    u1, v1 = np.meshgrid(u_breaks[1:], v_breaks[1:])
    w = np.where(recessed, -depth, 0.0)
    cells = np.stack([np.stack(p, axis=-1) for p in ((u0, v0, w), (u1, v0, w), (u1, v1, w), (u0, v1, w))], axis=2)
    # Vertical reveals at u_breaks[i] where cells (j, i - 1) and (j, i) differ; flat beyond the wall edges.
    cols = np.pad(recessed, ((0, 0), (1, 1)))
    j, i = np.nonzero(cols[:, :-1] != cols[:, 1:])
    uu, va, vb = u_breaks[i], v_breaks[j], v_breaks[j + 1]
    zero, back = np.zeros_like(uu), np.full_like(uu, -depth)
    vertical = np.stack(
        [np.stack(p, axis=-1) for p in ((uu, va, zero), (uu, vb, zero), (uu, vb, back), (uu, va, back))], axis=1
    )
    # Horizontal reveals (sills and lintels) at v_breaks[j] where cells (j - 1, i) and (j, i) differ.
    rows = np.pad(recessed, ((1, 1), (0, 0)))
    j, i = np.nonzero(rows[:-1] != rows[1:])
    vv, ua, ub = v_breaks[j], u_breaks[i], u_breaks[i + 1]
    zero, back = np.zeros_like(vv), np.full_like(vv, -depth)
    horizontal = np.stack(
        [np.stack(p, axis=-1) for p in ((ua, vv, zero), (ub, vv, zero), (ub, vv, back), (ua, vv, back))], axis=1
    )
    return np.concatenate([cells.reshape(-1, 4, 3), vertical, horizontal])


@dataclass(frozen=True)
class _WindowStyle:
    """One building's window grid."""

    floors: int
    floor_height_m: float
    spacing_m: float
    width_m: float
    height_m: float
    sill_m: float
    recess_m: float
    parapet_m: float

    @property
    def wall_height_m(self) -> float:
        return self.floors * self.floor_height_m + self.parapet_m


def _window_grid(
    length_m: float, style: _WindowStyle, door_column: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cell breaks and recess mask for a wall: windows on every floor, a door replacing one ground-floor window.

    ``door_column`` in [0, 1) picks which window column holds the door; None for no door.
    Returns u_breaks (nu + 1,), v_breaks (nv + 1,), recessed (nv, nu) bool.
    """
    margin = 0.8
    n_cols = int((length_m - 2 * margin - style.width_m) // style.spacing_m) + 1
    floor_base = style.floor_height_m * np.arange(style.floors)
    v_breaks = np.concatenate(
        [[0.0], np.stack([floor_base + style.sill_m, floor_base + style.sill_m + style.height_m], 1).ravel()]
    )
    v_breaks = np.append(v_breaks, style.wall_height_m)
    if n_cols < 1:
        return np.array([0.0, length_m]), v_breaks, np.zeros((len(v_breaks) - 1, 1), dtype=bool)
    centres = length_m / 2 + (np.arange(n_cols) - (n_cols - 1) / 2) * style.spacing_m
    u_breaks = np.concatenate([[0.0], np.stack([centres - style.width_m / 2, centres + style.width_m / 2], 1).ravel()])
    u_breaks = np.append(u_breaks, length_m)
    rows, cols = np.meshgrid(np.arange(len(v_breaks) - 1), np.arange(len(u_breaks) - 1), indexing="ij")
    recessed = (rows % 2 == 1) & (cols % 2 == 1)
    if door_column is not None and n_cols >= 2:
        recessed[0, 2 * int(door_column * n_cols) + 1] = True  # door: sill row below a ground-floor window
    return u_breaks, v_breaks, recessed


def _add_building(builder: _MeshBuilder, building: Building, style: _WindowStyle, door_column: float) -> None:
    """Four windowed walls (the first with a door) and a flat roof."""
    corners = np.c_[building.footprint, np.full(4, building.base_z)]
    for k in range(4):
        start, end = corners[k], corners[(k + 1) % 4]
        length = float(np.linalg.norm(end - start))
        u_hat = (end - start) / length
        n_hat = np.r_[_right(u_hat[:2]), 0.0]
        grid = _window_grid(length, style, door_column if k == 0 else None)
        local = _facade_quads(*grid, style.recess_m)
        world = start + local[..., :1] * u_hat + local[..., 1:2] * [0.0, 0.0, 1.0] + local[..., 2:] * n_hat
        builder.add(*_quads(world), "building")
    roof = corners + np.array([0.0, 0.0, building.height_m])
    builder.add(*_quads(roof[None]), "building")


def _window_style(cfg: WorldConfig, rng: np.random.Generator) -> _WindowStyle:
    floor_height = float(_uniform(rng, cfg.floor_height_m))
    sill = 0.9
    return _WindowStyle(
        floors=int(rng.integers(cfg.floors[0], cfg.floors[1] + 1)),
        floor_height_m=floor_height,
        spacing_m=float(_uniform(rng, cfg.window_spacing_m)),
        width_m=float(_uniform(rng, cfg.window_width_m)),
        height_m=min(float(_uniform(rng, cfg.window_height_m)), floor_height - sill - 0.4),
        sill_m=sill,
        recess_m=float(_uniform(rng, cfg.window_recess_m)),
        parapet_m=float(rng.uniform(0.3, 1.0)),
    )


def _add_block_side(
    builder: _MeshBuilder, front: _Frontage, cfg: WorldConfig, rng: np.random.Generator, taken: list[np.ndarray]
) -> list[Building]:
    """Buildings along one block side, with fences or hedges in the gaps and hedges in front yards.

    ``taken`` holds the (2, 2) xy bounds of the block's buildings so far; a building that would overlap
    one (at a corner) is skipped, leaving that corner's side facade open to the cross street.
    """
    sw, base = cfg.sidewalk_width_m, cfg.curb_height_m
    u, end, min_width = sw + rng.uniform(0.0, 2.0), front.length_m - sw, 6.0
    buildings = []
    while end - u >= min_width:
        width = min(float(_uniform(rng, cfg.building_width_m)), end - u)
        setback = float(_uniform(rng, cfg.setback_m)) if rng.random() < cfg.setback_prob else 0.0
        depth = float(_uniform(rng, cfg.building_depth_m))
        v_front = sw + setback
        footprint = front.to_world(
            np.array([u, u + width, u + width, u]), np.array([v_front, v_front, v_front + depth, v_front + depth]), 0.0
        )[:, :2]
        bounds = np.stack([footprint.min(axis=0), footprint.max(axis=0)])
        if any(np.all(bounds[0] < b[1] - 1e-6) and np.all(bounds[1] > b[0] + 1e-6) for b in taken):
            u += 2.0
            continue
        taken.append(bounds)
        style = _window_style(cfg, rng)
        building = Building(footprint, base, style.wall_height_m, style.recess_m)
        _add_building(builder, building, style, float(rng.random()))
        buildings.append(building)
        if setback > 1.5 and rng.random() < cfg.hedge_prob:
            _add_hedge(builder, front, u + 0.5, u + width - 0.5, sw + 0.5, base, rng)
        u += width
        if rng.random() < cfg.gap_prob:
            gap = min(float(_uniform(rng, cfg.gap_m)), end - u)
            _add_gap(builder, front, u, u + gap, cfg, rng)
            u += gap
    return buildings


def _add_gap(
    builder: _MeshBuilder, front: _Frontage, u0: float, u1: float, cfg: WorldConfig, rng: np.random.Generator
) -> None:
    """A fence, a hedge, or nothing along the sidewalk edge between two buildings."""
    v = cfg.sidewalk_width_m + 0.3
    if rng.random() < cfg.fence_prob:
        ends = front.to_world(np.array([u0, u1]), np.array([v, v]), cfg.curb_height_m)
        _add_fence(builder, ends[0], ends[1], float(rng.uniform(1.2, 2.0)))
    elif rng.random() < cfg.hedge_prob:
        _add_hedge(builder, front, u0, u1, v, cfg.curb_height_m, rng)


# ---------------------------------------------------------------------------------------------------------
# Street furniture and vegetation.


def _add_fence(builder: _MeshBuilder, start: np.ndarray, end: np.ndarray, height_m: float) -> None:
    """Posts every ~2.5 m and a thin panel between them, from (3,) ``start`` to ``end`` on the ground."""
    length = float(np.linalg.norm(end[:2] - start[:2]))
    if length < 0.5:
        return
    n_posts = int(np.ceil(length / 2.5)) + 1
    posts = start + np.linspace(0.0, 1.0, n_posts)[:, None] * (end - start)
    yaw = float(np.arctan2(*(end - start)[1::-1]))
    builder.add(*_oriented_boxes(posts, np.tile([0.08, 0.08, height_m], (n_posts, 1)), np.full(n_posts, yaw)), "fence")
    panel_centre = (start + end) / 2 + [0.0, 0.0, 0.1]
    panel = _oriented_boxes(panel_centre[None], np.array([[length, 0.03, height_m - 0.2]]), np.array([yaw]))
    builder.add(*panel, "fence")


def _add_hedge(
    builder: _MeshBuilder, front: _Frontage, u0: float, u1: float, v: float, base: float, rng: np.random.Generator
) -> None:
    """A trimmed hedge along the frontage from u0 to u1, centred at distance v from the curb."""
    if u1 - u0 < 1.0:
        return
    centre = front.to_world(np.array([(u0 + u1) / 2]), np.array([v + 0.4]), base)
    size = np.array([[u1 - u0, rng.uniform(0.6, 1.0), rng.uniform(0.8, 1.5)]])
    builder.add(*_oriented_boxes(centre, size, np.array([front.yaw])), "vegetation")


def _add_trees(builder: _MeshBuilder, base_xyz: np.ndarray, rng: np.random.Generator) -> None:
    """Trees at (B, 3) ground points: cylinder trunk (own instance) and a jittered ellipsoid crown."""
    n = len(base_xyz)
    if n == 0:
        return
    ids = builder.new_instances(n)
    trunk_r, trunk_h = rng.uniform(0.12, 0.25, n), rng.uniform(1.8, 3.2, n)
    cyl_v, cyl_t = _cylinder(8)
    trunk = _instances(cyl_v, cyl_t, np.c_[trunk_r, trunk_r, trunk_h + 0.5], np.zeros(n), base_xyz)
    builder.add(*trunk, "trunk", np.repeat(ids, len(cyl_t)))
    sph_v, sph_t = _sphere()
    radii = np.c_[np.repeat(rng.uniform(1.3, 2.4, n)[:, None], 2, axis=1), rng.uniform(1.5, 3.0, n)]
    centre = base_xyz + np.c_[np.zeros((n, 2)), trunk_h + 0.7 * radii[:, 2]]
    # Per-vertex radial jitter breaks the crowns' symmetry.
    crowns = sph_v[None] * radii[:, None] * rng.uniform(0.85, 1.15, (n, len(sph_v), 1)) + centre[:, None]
    triangles = (sph_t[None] + len(sph_v) * np.arange(n)[:, None, None]).reshape(-1, 3)
    builder.add(crowns.reshape(-1, 3), triangles, "vegetation")


def _add_street_lights(builder: _MeshBuilder, front: _Frontage, u: np.ndarray, rng: np.random.Generator) -> None:
    """Street lights at (B,) positions along the curb: shaft, arm over the road and lamp head, one instance each."""
    n = len(u)
    if n == 0:
        return
    ids = builder.new_instances(n)
    height = rng.uniform(6.5, 8.0, n)
    base = front.to_world(u, np.full(n, 0.5), 0.0)
    cyl_v, cyl_t = _cylinder(8)
    builder.add(*_instances(cyl_v, cyl_t, np.c_[np.full((n, 2), 0.1), height], np.zeros(n), base), "pole",
                np.repeat(ids, len(cyl_t)))  # fmt: skip
    toward_road = np.r_[_right(front.u_hat), 0.0]
    yaw = np.full(n, np.arctan2(toward_road[1], toward_road[0]))
    arm_centre = base + 0.9 * toward_road + np.c_[np.zeros((n, 2)), height - 0.15]
    builder.add(*_oriented_boxes(arm_centre, np.tile([1.8, 0.08, 0.08], (n, 1)), yaw), "pole", np.repeat(ids, 12))
    head_centre = base + 1.7 * toward_road + np.c_[np.zeros((n, 2)), height - 0.3]
    builder.add(*_oriented_boxes(head_centre, np.tile([0.6, 0.3, 0.15], (n, 1)), yaw), "pole", np.repeat(ids, 12))


def _add_sign(builder: _MeshBuilder, front: _Frontage, u: float, rng: np.random.Generator) -> None:
    """A traffic sign: a post (pole) with a square plate (traffic-sign) facing traffic that drives along -u."""
    instance = builder.new_instances(1)[0]
    height = float(rng.uniform(2.3, 2.9))
    base = front.to_world(np.array([u]), np.array([0.5]), 0.0)
    cyl_v, cyl_t = _cylinder(6)
    builder.add(*_instances(cyl_v, cyl_t, np.array([[0.04, 0.04, height]]), np.zeros(1), base), "pole", instance)
    plate_size = float(rng.uniform(0.6, 0.9))
    plate_centre = base + np.r_[0.06 * front.u_hat, height - plate_size]
    plate = _oriented_boxes(plate_centre, np.array([[0.03, plate_size, plate_size]]), np.array([front.yaw]))
    builder.add(*plate, "traffic-sign", instance)


def _add_sidewalk_furniture(
    builder: _MeshBuilder, front: _Frontage, cfg: WorldConfig, rng: np.random.Generator
) -> None:
    """Street lights at regular spacing, a sign near the start corner, and trees in pits between them."""
    margin, base = 8.0, cfg.curb_height_m
    lights = np.arange(margin + rng.uniform(0.0, cfg.pole_spacing_m / 2), front.length_m - margin, cfg.pole_spacing_m)
    _add_street_lights(builder, front, lights, rng)
    occupied = list(lights)
    if rng.random() < cfg.sign_prob:
        sign_u = float(rng.uniform(cfg.sidewalk_width_m + 1.0, cfg.sidewalk_width_m + 4.0))
        _add_sign(builder, front, sign_u, rng)
        occupied.append(sign_u)
    steps = _uniform(rng, cfg.tree_spacing_m, int(front.length_m / cfg.tree_spacing_m[0]) + 1)
    pits = margin / 2 + np.cumsum(steps)
    pits = pits[(pits < front.length_m - margin / 2) & (rng.random(len(pits)) < cfg.tree_prob)]
    if occupied:
        pits = pits[np.abs(pits[:, None] - np.array(occupied)[None]).min(axis=1) > 2.5]
    _add_trees(builder, front.to_world(pits, np.full(len(pits), 1.0), base), rng)


def _add_border(builder: _MeshBuilder, front: _Frontage, cfg: WorldConfig, rng: np.random.Generator) -> None:
    """Behind an outer sidewalk: a fence with gates, hedges behind it, and scattered trees."""
    sw, base = cfg.sidewalk_width_m, cfg.curb_height_m
    v_fence = sw + 1.0
    cuts = np.sort(rng.uniform(0.0, front.length_m, max(1, int(front.length_m / 40))))
    runs = np.c_[np.r_[0.0, cuts + 3.0], np.r_[cuts, front.length_m]]  # 3 m gates at the cuts
    for u0, u1 in runs[runs[:, 1] > runs[:, 0]]:
        ends = front.to_world(np.array([u0, u1]), np.full(2, v_fence), base)
        _add_fence(builder, ends[0], ends[1], float(rng.uniform(1.2, 2.0)))
        if rng.random() < cfg.hedge_prob:
            _add_hedge(builder, front, u0, u1, v_fence + 0.3, base, rng)
    n_trees = rng.poisson(cfg.border_trees_per_100m * front.length_m / 100)
    u = rng.uniform(0.0, front.length_m, n_trees)
    v = rng.uniform(v_fence + 3.0, cfg.border_width_m - 3.0, n_trees)
    _add_trees(builder, front.to_world(u, v, base), rng)


# ---------------------------------------------------------------------------------------------------------
# Cars.


def _car_mesh(label: str, instance: int, scale: np.ndarray) -> LabelledMesh:
    """A car in its frame (x forward, y left, z up, origin on the ground): body, sloped cabin, four wheels.

    ``scale`` (3,) stretches a 4.4 x 1.8 x 1.5 m sedan.
    """
    length, width = 4.4, 1.8
    body = _boxes(np.array([[-length / 2, -width / 2, 0.3]]), np.array([[length / 2, width / 2, 0.95]]))
    # Cabin as a hexahedron: the roof is shorter and narrower than its base (windshield and rear window slope).
    bottom = [[-1.4, -0.8], [0.9, -0.8], [-1.4, 0.8], [0.9, 0.8]]
    top = [[-1.1, -0.68], [0.3, -0.68], [-1.1, 0.68], [0.3, 0.68]]
    cabin = np.array([[[*p, 0.95] for p in bottom] + [[*p, 1.5] for p in top]])
    cyl_v, cyl_t = _cylinder(10)
    radius, tyre = 0.33, 0.22
    # Wheel template: cylinder axis turned from z to y, centred on its axle.
    wheel_v = np.c_[cyl_v[:, 0] * radius, (cyl_v[:, 2] - 0.5) * tyre, cyl_v[:, 1] * radius + radius]
    axles = np.array([[x, y * (width - tyre) / 2, 0.0] for x in (-1.35, 1.35) for y in (-1, 1)])
    wheels = _instances(wheel_v, cyl_t, np.ones((4, 3)), np.zeros(4), axles)
    parts = [body, _hexahedra(cabin), wheels]
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    vertices = np.concatenate([v for v, _ in parts]) * scale
    triangles = np.concatenate([t + o for (_, t), o in zip(parts, offsets, strict=True)])
    n = len(triangles)
    return LabelledMesh(
        vertices.astype(np.float32),
        triangles.astype(np.int32),
        np.full(n, RAW_ID[label], dtype=np.uint32),
        np.full(n, instance, dtype=np.uint16),
    )


def _car_scales(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) size variation: compact cars to SUVs."""
    return np.c_[rng.uniform(0.9, 1.12, n), rng.uniform(0.95, 1.06, n), rng.uniform(0.95, 1.25, n)]


def _add_parked_cars(builder: _MeshBuilder, cfg: WorldConfig, streets: StreetNetwork, rng: np.random.Generator) -> None:
    """Cars in 6 m slots along both curbs of every street segment, facing the traffic of their side."""
    nodes, hw, slot = streets.nodes, cfg.road_width_m / 2, 6.0
    for a, b in streets.edges:
        direction = (nodes[b] - nodes[a]) / cfg.pitch_m
        centres = np.arange(hw + 8.0 + slot / 2, cfg.pitch_m - hw - 8.0, slot)
        for side in (1.0, -1.0):
            taken = centres[rng.random(len(centres)) < cfg.parked_car_prob]
            n = len(taken)
            along = taken + rng.uniform(-0.5, 0.5, n)
            lateral = side * cfg.parking_offset_m + rng.uniform(-0.15, 0.15, n)
            xy = nodes[a] + along[:, None] * direction + lateral[:, None] * _right(direction)
            heading = direction if side > 0 else -direction
            yaw = np.arctan2(heading[1], heading[0]) + np.deg2rad(rng.uniform(-3.0, 3.0, n))
            for k, scale in enumerate(_car_scales(rng, n)):
                instance = int(builder.new_instances(1)[0])
                car = _car_mesh("car", instance, scale)
                T_world_car = np.eye(4)
                T_world_car[:3, :3] = _rot_z(yaw[k : k + 1])[0]
                T_world_car[:3, 3] = [xy[k, 0], xy[k, 1], 0.0]
                builder.add(car.transformed(T_world_car).vertices, car.triangles, "car", instance)


def _make_movers(
    builder: _MeshBuilder, cfg: WorldConfig, streets: StreetNetwork, rng: np.random.Generator
) -> tuple[MovingCar, ...]:
    """Moving cars spread over the streets; cars sharing a street share its speed and are evenly spaced."""
    loops = [(np.array([x, streets.ys[0]]), np.array([0.0, 1.0]), streets.ys[-1] - streets.ys[0]) for x in streets.xs]
    loops += [(np.array([streets.xs[0], y]), np.array([1.0, 0.0]), streets.xs[-1] - streets.xs[0]) for y in streets.ys]
    order = rng.permutation(len(loops))
    assigned = [order[k % len(loops)] for k in range(cfg.moving_cars)]
    speeds = _uniform(rng, cfg.moving_speed_m_s, len(loops))
    offsets = rng.uniform(0.0, 1.0, len(loops))
    road_z = float(streets.profile_height(np.array([streets.lane_offset_m]))[0])
    movers = []
    for k, loop in enumerate(assigned):
        start, direction, length = loops[loop]
        share = assigned.count(loop)
        rank = assigned[:k].count(loop)
        phase = (offsets[loop] + rank / share) * 2 * length
        instance = int(builder.new_instances(1)[0])
        mesh = _car_mesh("moving-car", instance, _car_scales(rng, 1)[0])
        movers.append(MovingCar(mesh, start, direction, float(length), streets.lane_offset_m, float(speeds[loop]),
                                float(phase), road_z))  # fmt: skip
    return tuple(movers)


# ---------------------------------------------------------------------------------------------------------


def build_world(cfg: WorldConfig, seed: int) -> World:
    """Build the world for ``cfg``; identical seeds give identical worlds."""
    rng = np.random.default_rng(seed)
    streets = StreetNetwork(
        xs=cfg.pitch_m * np.arange(cfg.blocks_x + 1, dtype=np.float64),
        ys=cfg.pitch_m * np.arange(cfg.blocks_y + 1, dtype=np.float64),
        road_half_width_m=cfg.road_width_m / 2,
        lane_offset_m=cfg.lane_offset_m,
        crown_m=cfg.road_crown_m,
    )
    builder = _MeshBuilder()
    buildings: list[Building] = []
    _add_roads(builder, streets)
    for sides in _add_blocks(builder, cfg, streets):
        taken: list[np.ndarray] = []  # building bounds shared by a block's four sides
        for front in sides:
            buildings += _add_block_side(builder, front, cfg, rng, taken)
            _add_sidewalk_furniture(builder, front, cfg, rng)
    for front in _add_outskirts(builder, cfg, streets):
        _add_border(builder, front, cfg, rng)
        _add_sidewalk_furniture(builder, front, cfg, rng)
    _add_parked_cars(builder, cfg, streets, rng)
    movers = _make_movers(builder, cfg, streets, rng)
    return World(cfg, seed, builder.build(), streets, tuple(buildings), movers)
