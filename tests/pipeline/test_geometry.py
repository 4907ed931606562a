import numpy as np
import pytest

from pipeline.geometry import (
    invert,
    overlap_ratio,
    random_rigid,
    relative_pose,
    rotation_about,
    transform_points,
    voxel_downsample_indices,
)


def test_transform_points_matches_hand_computation():
    T = np.eye(4)
    T[:3, :3] = rotation_about(np.array([0.0, 0.0, 1.0]), np.pi / 2)  # x -> y
    T[:3, 3] = [1.0, 2.0, 3.0]
    out = transform_points(T, np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=np.float32))
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, [[1.0, 3.0, 3.0], [0.0, 2.0, 3.0]], atol=1e-6)


def test_invert_and_relative_pose():
    rng = np.random.default_rng(0)
    for _ in range(10):
        T_world_a, T_world_b = random_rigid(rng), random_rigid(rng)
        np.testing.assert_allclose(invert(T_world_a) @ T_world_a, np.eye(4), atol=1e-12)
        T_b_a = relative_pose(T_world_b, T_world_a)
        p_a = rng.normal(size=(5, 3))
        # p_a -> world -> b equals T_b_a applied directly
        np.testing.assert_allclose(
            transform_points(T_b_a, p_a), transform_points(invert(T_world_b), transform_points(T_world_a, p_a))
        )


def test_random_rigid_is_a_rotation_within_bounds():
    rng = np.random.default_rng(1)
    T = random_rigid(rng, max_angle_deg=10, max_translation_m=2)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.degrees(np.arccos((np.trace(R) - 1) / 2)) <= 10 + 1e-9
    assert np.all(np.abs(T[:3, 3]) <= 2)


def test_voxel_downsample_keeps_one_point_per_voxel():
    points = np.array([[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [1.5, 0.0, 0.0], [-0.1, 0.0, 0.0]])
    np.testing.assert_array_equal(voxel_downsample_indices(points, 1.0), [0, 2, 3])


def test_overlap_ratio():
    rng = np.random.default_rng(2)
    cloud = rng.uniform(-20, 20, size=(3000, 3)).astype(np.float32)
    T = random_rigid(rng)
    moved = transform_points(T, cloud)
    assert overlap_ratio(cloud, moved, T) == pytest.approx(1.0)
    far = np.eye(4)
    far[0, 3] = 1000.0
    assert overlap_ratio(cloud, moved, far @ T) == 0.0
    # half of the target removed: about half the source keeps a partner
    half = moved[cloud[:, 0] > 0]
    assert overlap_ratio(cloud, half, T) == pytest.approx(np.mean(cloud[:, 0] > 0), abs=0.05)
