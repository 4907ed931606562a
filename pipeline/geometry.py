"""Rigid transforms and small point-set operations (pure functions of arrays, float64 poses)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def transform_points(T_b_a: np.ndarray, points_a: np.ndarray) -> np.ndarray:
    """Map (N, 3) points of frame a into frame b with a 4x4 ``T_b_a``; keeps the input dtype."""
    out = points_a.astype(np.float64) @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    return out.astype(points_a.dtype, copy=False)


def invert(T_b_a: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform: ``T_a_b``."""
    T_a_b = np.eye(4)
    R = T_b_a[:3, :3]
    T_a_b[:3, :3] = R.T
    T_a_b[:3, 3] = -R.T @ T_b_a[:3, 3]
    return T_a_b


def relative_pose(T_world_target: np.ndarray, T_world_source: np.ndarray) -> np.ndarray:
    """``T_target_source = inv(T_world_target) @ T_world_source``: maps source points into the target frame."""
    return invert(T_world_target) @ T_world_source


def rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """3x3 rotation about a unit axis (Rodrigues)."""
    x, y, z = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle_rad) * K + (1.0 - np.cos(angle_rad)) * (K @ K)


def random_rigid(rng: np.random.Generator, max_angle_deg: float = 180.0, max_translation_m: float = 10.0) -> np.ndarray:
    """A random 4x4 rigid transform: rotation about a uniformly random axis, uniform translation per axis."""
    T = np.eye(4)
    T[:3, :3] = rotation_about(rng.normal(size=3), np.deg2rad(rng.uniform(-max_angle_deg, max_angle_deg)))
    T[:3, 3] = rng.uniform(-max_translation_m, max_translation_m, size=3)
    return T


def voxel_downsample_indices(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Indices of one point per occupied voxel (the first in input order), ascending."""
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def overlap_ratio(
    points_src: np.ndarray,
    points_tgt: np.ndarray,
    T_target_source: np.ndarray,
    radius_m: float = 0.6,
    voxel_m: float = 0.3,
) -> float:
    """Fraction of (voxel-downsampled) source points with a target point within ``radius_m`` under the pose."""
    src = points_src[voxel_downsample_indices(points_src, voxel_m)]
    tgt = points_tgt[voxel_downsample_indices(points_tgt, voxel_m)]
    if len(src) == 0 or len(tgt) == 0:
        return 0.0
    dist, _ = cKDTree(tgt).query(transform_points(T_target_source, src), k=1, distance_upper_bound=radius_m)
    return float(np.mean(np.isfinite(dist)))
