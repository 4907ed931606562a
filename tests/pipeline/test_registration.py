"""FPFH + RANSAC against known transforms: a real scan moved by random rigid transforms, and the real pair."""

import re

import numpy as np
import pytest

from pipeline.geometry import random_rigid, transform_points
from pipeline.metrics import feature_match_recall, pose_errors
from pipeline.o3d import open3d
from pipeline.registration import Features, Fpfh, FpfhConfig, Ransac, RansacConfig, make_estimator, make_features


def test_fpfh_matches_the_real_pair_far_above_chance(koide_pair):
    source, target, T_gt = koide_pair
    fpfh = Fpfh()
    a, b = fpfh(source), fpfh(target)
    assert a.descriptors.shape == (len(a.points), 33) and a.descriptors.dtype == np.float32
    rho = feature_match_recall(a.points, b.points, a.descriptors, b.descriptors, T_gt)
    shuffled = b.descriptors[np.random.default_rng(0).permutation(len(b.points))]
    rho_chance = feature_match_recall(a.points, b.points, a.descriptors, shuffled, T_gt)
    assert rho[1] > 0.08 and rho[5] > 2 * rho[1] * 0.9  # top-5 recall roughly twice top-1 (measured 0.15 / 0.32)
    assert rho_chance[5] < 0.02


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ransac_recovers_a_known_random_transform(koide_pair, seed):
    source, _, _ = koide_pair
    rng = np.random.default_rng(seed)
    T_target_source = random_rigid(rng, max_angle_deg=180.0, max_translation_m=20.0)
    # the target is the same scan moved, with independent noise and a different random subset of points
    target = transform_points(T_target_source, source) + rng.normal(scale=0.02, size=source.shape).astype(np.float32)
    target = target[rng.random(len(target)) < 0.7]
    fpfh = Fpfh()
    result = Ransac(RansacConfig(max_iterations=200_000))(fpfh(source), fpfh(target), seed)
    rre, rte = pose_errors(result.T_target_source, T_target_source)
    assert rre < 3.0 and rte < 0.5, (rre, rte)  # RANSAC alone, no refinement
    assert result.n_inliers > 100


def test_ransac_on_the_real_hdl32e_pair(koide_pair):
    source, target, T_gt = koide_pair
    fpfh = make_features("fpfh", FpfhConfig())
    result = make_estimator("ransac", config=RansacConfig(max_iterations=400_000))(fpfh(source), fpfh(target), 0)
    rre, rte = pose_errors(result.T_target_source, T_gt)
    # small_gicp's own test accepts 2.5 deg / 0.2 m around this reference; RANSAC alone is coarser in t
    assert rre < 2.5 and rte < 0.3, (rre, rte)


def test_ransac_is_deterministic_given_a_seed(koide_pair):
    source, target, _ = koide_pair
    fpfh = Fpfh()
    a, b = fpfh(source), fpfh(target)
    est = Ransac(RansacConfig(max_iterations=50_000))
    np.testing.assert_array_equal(est(a, b, 7).T_target_source, est(a, b, 7).T_target_source)


def _validations(capfd: pytest.CaptureFixture[str], config: RansacConfig, source: Features) -> int:
    """Hypotheses RANSAC validated, from Open3D's debug log ("RANSAC exits after N validations")."""
    o3d = open3d()
    level = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Debug)
    try:
        capfd.readouterr()
        Ransac(config)(source, source, 0)
        log = capfd.readouterr().out
    finally:
        o3d.utility.set_verbosity_level(level)
    [count] = re.findall(r"RANSAC exits after (\d+) validations", log)
    return int(count)


def test_confidence_one_runs_every_iteration(capfd):
    """EYOC's protocol: confidence 1.0, so the early stop never triggers and all max_iterations run.

    Every hypothesis passes the checkers here (edge-length similarity ~0, a huge distance threshold) and each
    match is right (a scan against itself, one-hot descriptors), so Open3D's count of validated hypotheses is
    the count of iterations run: with confidence 0.999 the first perfect hypothesis ends RANSAC at once.
    """
    points = np.random.default_rng(0).uniform(-20, 20, size=(300, 3))
    source = Features(points, np.eye(300, dtype=np.float32))
    every = RansacConfig(n_points=300, distance_m=1e6, edge_length=1e-9, max_iterations=2500)
    eyoc = open3d().pipelines.registration.RANSACConvergenceCriteria(4000000, 10000)  # EYOC's test script
    assert RansacConfig().confidence == eyoc.confidence == 1.0  # Open3D clamps the 10000 to 1.0
    assert _validations(capfd, every, source) == 2500
    assert _validations(capfd, every.model_copy(update={"confidence": 0.999}), source) < 50
    with pytest.raises(ValueError, match="less than or equal to 1"):
        RansacConfig(confidence=1.5)


def test_unknown_names_list_the_valid_ones():
    with pytest.raises(ValueError, match="valid: fpfh, or the path of an FCGF checkpoint"):
        make_features("fcgf2")
    with pytest.raises(ValueError, match="valid: ransac"):
        make_estimator("icp")
