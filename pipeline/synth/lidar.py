"""Spinning-LiDAR sensor models and the ray-cast sweep over a labelled world.

Sensor frame: x forward, y left, z up (KITTI's velodyne convention). A sweep casts one ray per beam and
azimuth step from a single pose, i.e. motion distortion during the revolution is ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from pipeline.o3d import open3d
from pipeline.synth.world import LabelledMesh
from schemas.semantics import RAW_ID

o3d = open3d()


@dataclass(frozen=True)
class LidarModel:
    """A spinning multi-beam LiDAR."""

    name: str
    elevations_deg: tuple[float, ...]  # beam elevations, ascending: ring 0 is the lowest beam
    azimuth_steps: int  # rays per beam and revolution
    rate_hz: float  # revolutions per second
    max_range_m: float
    min_range_m: float
    range_noise_m: float  # Gaussian range noise sigma along the ray
    dropout_prob: float  # chance that any return is lost
    range_at_10pct_m: float  # detection range for a 10%-reflective target hit head-on (spec sheets' figure)
    mount_height_m: float  # sensor origin above the road

    def __post_init__(self) -> None:
        if len(self.elevations_deg) == 0 or np.any(np.diff(self.elevations_deg) <= 0):
            raise ValueError(f"{self.name}: elevations_deg must be non-empty and ascending, got {self.elevations_deg}")
        if len(self.elevations_deg) > 256:
            raise ValueError(f"{self.name}: at most 256 beams (uint8 rings), got {len(self.elevations_deg)}")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise ValueError(f"{self.name}: need 0 <= min_range_m < max_range_m, got {self.min_range_m}, "
                             f"{self.max_range_m}")  # fmt: skip
        if not 0 <= self.dropout_prob < 1:
            raise ValueError(f"{self.name}: dropout_prob must be in [0, 1), got {self.dropout_prob}")

    @property
    def n_beams(self) -> int:
        return len(self.elevations_deg)

    def ray_directions(self, azimuth_offset_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Unit ray directions in the sensor frame, azimuth-major (one column of all beams per step).

        Returns directions (A * B, 3) float32 and ring (A * B,) uint8 for A azimuth steps and B beams.
        """
        directions, ring = _ray_grid(self)
        c, s = np.cos(azimuth_offset_rad), np.sin(azimuth_offset_rad)
        R_spun = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)
        return directions @ R_spun.T, ring


@lru_cache(maxsize=8)
def _ray_grid(model: LidarModel) -> tuple[np.ndarray, np.ndarray]:
    """The model's ray directions at azimuth offset 0: (A * B, 3) float32 and rings (A * B,) uint8."""
    azimuth = 2 * np.pi * np.arange(model.azimuth_steps) / model.azimuth_steps
    elevation = np.deg2rad(np.asarray(model.elevations_deg))
    az, el = np.meshgrid(azimuth, elevation, indexing="ij")  # (A, B)
    directions = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    ring = np.broadcast_to(np.arange(model.n_beams, dtype=np.uint8), az.shape).ravel()
    directions = directions.reshape(-1, 3).astype(np.float32)
    directions.flags.writeable = ring.flags.writeable = False
    return directions, ring


def _hdl64e_elevations() -> tuple[float, ...]:
    # Two laser blocks like KITTI's HDL-64E: 1/3 deg spacing in the upper, ~1/2 deg in the lower block.
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.83, -24.9, 32)
    return tuple(float(e) for e in np.sort(np.concatenate([upper, lower])))


HDL64E = LidarModel(
    name="hdl64e",
    elevations_deg=_hdl64e_elevations(),
    azimuth_steps=2083,
    rate_hz=10.0,
    max_range_m=120.0,
    min_range_m=2.5,
    range_noise_m=0.02,
    dropout_prob=0.05,
    range_at_10pct_m=50.0,
    mount_height_m=1.73,
)
HDL32E = LidarModel(
    name="hdl32e",
    elevations_deg=tuple(float(e) for e in np.linspace(-30.67, 10.67, 32)),
    azimuth_steps=1080,
    rate_hz=20.0,
    max_range_m=100.0,
    min_range_m=1.0,
    range_noise_m=0.02,
    dropout_prob=0.04,
    range_at_10pct_m=45.0,
    mount_height_m=1.84,
)
LIDARS: dict[str, LidarModel] = {"hdl64e": HDL64E, "hdl32e": HDL32E}


def lidar_model(name: str) -> LidarModel:
    """The preset named ``name`` (case-insensitive)."""
    key = name.lower()
    if key not in LIDARS:
        raise ValueError(f"unknown LiDAR model {name!r}; valid: {', '.join(sorted(LIDARS))}")
    return LIDARS[key]


# Diffuse reflectivity in [0, 1] per raw class id; traffic signs are retro-reflective.
REFLECTIVITY: dict[int, float] = {
    RAW_ID["car"]: 0.45,
    RAW_ID["moving-car"]: 0.45,
    RAW_ID["road"]: 0.18,
    RAW_ID["sidewalk"]: 0.3,
    RAW_ID["building"]: 0.35,
    RAW_ID["fence"]: 0.3,
    RAW_ID["vegetation"]: 0.5,
    RAW_ID["trunk"]: 0.3,
    RAW_ID["terrain"]: 0.4,
    RAW_ID["pole"]: 0.35,
    RAW_ID["traffic-sign"]: 0.95,
}
_REFLECTIVITY_LUT = np.zeros(max(REFLECTIVITY) + 1, dtype=np.float32)
_REFLECTIVITY_LUT[list(REFLECTIVITY)] = list(REFLECTIVITY.values())


class RayHits(NamedTuple):
    """First hits of N rays; misses have ``t_hit`` inf, label 0 and instance 0."""

    t_hit: np.ndarray  # (N,) float32 distance along the (unit) ray
    raw_label: np.ndarray  # (N,) uint32
    instance: np.ndarray  # (N,) uint16
    normal: np.ndarray  # (N, 3) float32 unit normal of the hit triangle, world frame


class LabelledScene:
    """An Open3D ray-casting scene over one labelled mesh, answering hits with the hit triangle's labels."""

    def __init__(self, mesh: LabelledMesh, nthreads: int = 0) -> None:
        self.mesh = mesh
        self.nthreads = nthreads  # 0 = all cores
        self._scene = o3d.t.geometry.RaycastingScene(nthreads=nthreads)
        self._scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(mesh.triangles, dtype=np.uint32)),
        )

    def cast(self, rays: np.ndarray) -> RayHits:
        """First hits of (N, 6) rays ``[origin, unit direction]`` in the mesh frame."""
        answer = self._scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays, dtype=np.float32)), self.nthreads)
        t_hit = answer["t_hit"].numpy()
        hit = np.isfinite(t_hit)
        triangle = np.where(hit, answer["primitive_ids"].numpy(), 0).astype(np.int64)
        raw_label = np.where(hit, self.mesh.raw_label[triangle], 0).astype(np.uint32)
        instance = np.where(hit, self.mesh.instance[triangle], 0).astype(np.uint16)
        return RayHits(t_hit, raw_label, instance, answer["primitive_normals"].numpy())

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) float32 distance from (N, 3) points in the mesh frame to the nearest triangle."""
        query = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
        return self._scene.compute_distance(query, self.nthreads).numpy()


def _nearer(a: RayHits, b: RayHits) -> RayHits:
    """Per ray, the nearer of two hit sets."""
    take_b = b.t_hit < a.t_hit
    return RayHits(
        np.where(take_b, b.t_hit, a.t_hit),
        np.where(take_b, b.raw_label, a.raw_label),
        np.where(take_b, b.instance, a.instance),
        np.where(take_b[:, None], b.normal, a.normal),
    )


class Sweep(NamedTuple):
    """One revolution's returns in the sensor frame."""

    points: np.ndarray  # (N, 3) float32
    intensity: np.ndarray  # (N,) float32 in [0, 1]
    ring: np.ndarray  # (N,) uint8, 0 = lowest beam
    raw_label: np.ndarray  # (N,) uint32 SemanticKITTI raw id
    instance: np.ndarray  # (N,) uint16, 0 = stuff


def sweep(
    scene: LabelledScene,
    model: LidarModel,
    T_world_sensor: np.ndarray,
    rng: np.random.Generator,
    dynamic_scene: LabelledScene | None = None,
) -> Sweep:
    """Simulate one revolution of ``model`` at the (4, 4) pose ``T_world_sensor``.

    All rays start at the pose (motion during the revolution is ignored). The azimuth grid starts at a
    random phase per sweep. Hits in the static ``scene`` and, if given, the ``dynamic_scene`` of moving
    objects posed at the sweep time are merged per ray (nearer wins). The measured range is the true
    range plus Gaussian noise. Intensity is the hit class's reflectivity times ``0.2 + 0.8 cos(incidence)``;
    a return is kept when its measured range lies in [min_range, max_range], within the detection range
    its intensity allows (dark or grazing surfaces such as distant road fade out), and it is not dropped
    at random (``dropout_prob``).
    """
    directions_sensor, ring = model.ray_directions(rng.uniform(0.0, 2 * np.pi / model.azimuth_steps))
    R_world_sensor = T_world_sensor[:3, :3].astype(np.float32)
    directions_world = directions_sensor @ R_world_sensor.T  # (N, 3) float32
    origins_world = np.broadcast_to(T_world_sensor[:3, 3].astype(np.float32), directions_world.shape)
    rays_world = np.concatenate([origins_world, directions_world], axis=1)
    hits = scene.cast(rays_world)
    if dynamic_scene is not None:
        hits = _nearer(hits, dynamic_scene.cast(rays_world))
    n_rays = len(hits.t_hit)
    measured = hits.t_hit + model.range_noise_m * rng.standard_normal(n_rays, dtype=np.float32)
    # Returned signal: class reflectivity, mostly Lambertian in the incidence angle (0 for misses).
    cos_incidence = np.abs(np.einsum("ij,ij->i", hits.normal, directions_world))
    signal = _REFLECTIVITY_LUT[hits.raw_label] * (0.2 + 0.8 * cos_incidence)
    # Detection range grows with the square root of the signal; jittered per ray to soften the cut.
    jitter = 0.9 + 0.2 * rng.random(n_rays, dtype=np.float32)
    detection_range = model.range_at_10pct_m * np.sqrt(signal / 0.1) * jitter
    kept = (
        np.isfinite(hits.t_hit)
        & (measured >= model.min_range_m)
        & (measured <= np.minimum(model.max_range_m, detection_range))
        & (rng.random(n_rays, dtype=np.float32) >= model.dropout_prob)
    )
    points_sensor = directions_sensor[kept] * measured[kept, None]  # (N, 3) float32
    intensity = signal[kept] * (0.9 + 0.1 * rng.random(int(kept.sum()), dtype=np.float32))  # with speckle
    return Sweep(
        points_sensor,
        np.clip(intensity, 0.0, 1.0),
        ring[kept],
        hits.raw_label[kept],
        hits.instance[kept],
    )
