import numpy as np
import pytest

from pipeline.geometry import random_rigid, rotation_about, transform_points
from pipeline.metrics import (
    bin_of,
    bootstrap_recall,
    feature_match_recall,
    inlier_ratio,
    is_success,
    pose_errors,
    rre_deg,
    rte_m,
    summarize,
)

Z = np.array([0.0, 0.0, 1.0])


@pytest.mark.parametrize("angle", [0.0, 3.0, 30.0, 90.0, 179.0])
def test_rre_of_a_known_rotation(angle):
    R = rotation_about(Z, np.radians(angle))
    assert rre_deg(R, np.eye(3)) == pytest.approx(angle, abs=1e-5)
    assert rre_deg(np.eye(3), R) == pytest.approx(angle, abs=1e-5)


def test_rre_is_relative_and_rte_is_euclidean():
    R1 = rotation_about(np.array([1.0, 0.0, 0.0]), 0.3)
    R2 = R1 @ rotation_about(Z, np.radians(4.0))
    assert rre_deg(R2, R1) == pytest.approx(4.0, abs=1e-6)
    assert rte_m([1.0, 2.0, 2.0], [0.0, 0.0, 0.0]) == pytest.approx(3.0)


def test_pose_errors_and_success_thresholds():
    T_gt = np.eye(4)
    T_est = np.eye(4)
    T_est[:3, :3] = rotation_about(Z, np.radians(4.9))
    T_est[:3, 3] = [1.9, 0.0, 0.0]
    rre, rte = pose_errors(T_est, T_gt)
    assert rre == pytest.approx(4.9) and rte == pytest.approx(1.9)
    assert is_success(rre, rte)
    assert not is_success(5.0, 1.0) and not is_success(1.0, 2.0)


def test_bins():
    assert bin_of(5.0) == "[5,10)"
    assert bin_of(9.999) == "[5,10)"
    assert bin_of(10.0) == "[10,20)"
    assert bin_of(4.9) is None and bin_of(50.0) is None


def test_summarize_hand_computed():
    distances = [6, 7, 8, 9, 12, 15, 45]
    success = [True, True, True, False, True, False, False]
    rre = [1.0, 2.0, 3.0, 50.0, 4.0, 90.0, 10.0]
    rte = [0.1, 0.2, 0.3, 9.0, 0.4, 9.0, 9.0]
    s = summarize(distances, success, rre, rte)
    per_bin = {b.label: b for b in s.per_bin}
    assert per_bin["[5,10)"].rr == pytest.approx(0.75) and per_bin["[5,10)"].n_pairs == 4
    assert per_bin["[10,20)"].rr == pytest.approx(0.5)
    assert per_bin["[40,50)"].rr == 0.0
    assert per_bin["[20,30)"].rr is None and s.empty_bins == ("[20,30)", "[30,40)")
    assert s.mrr == pytest.approx((0.75 + 0.5 + 0.0) / 3)
    assert s.rr == pytest.approx(4 / 7)
    assert s.mean_rre_deg == pytest.approx(2.5) and s.mean_rte_m == pytest.approx(0.25)


def test_summarize_means_both_ways_on_hand_made_pairs():
    # (RRE deg, RTE m): a success, a success, a failure by rotation only, a failure by translation only, a miss
    rre = [1.0, 3.0, 8.0, 2.0, 120.0]
    rte = [0.2, 0.6, 0.4, 5.0, 30.0]
    success = [True, True, False, False, False]
    s = summarize([6, 7, 8, 9, 12], success, rre, rte)
    assert s.mean_rre_deg == pytest.approx((1 + 3) / 2) and s.mean_rte_m == pytest.approx((0.2 + 0.6) / 2)
    # EYOC's test script: RRE over the pairs with RRE < 5 deg, RTE over the pairs with RTE < 2 m, each on its own
    assert s.eyoc_mean_rre_deg == pytest.approx((1 + 3 + 2) / 3)
    assert s.eyoc_mean_rte_m == pytest.approx((0.2 + 0.6 + 0.4) / 3)


def test_summarize_counts_pairs_outside_every_bin_apart():
    # a 3 m and a 60 m pair in no bin, each with a perfect estimate: they must not lift RR or the means
    s = summarize([3, 6, 7, 60], [True, True, False, True], [0.0, 2.0, 50.0, 0.0], [0.0, 1.0, 9.0, 0.0])
    assert s.n_outside_bins == 2 and s.n_pairs == 2 and s.rr == pytest.approx(0.5)
    assert s.mean_rre_deg == pytest.approx(2.0) and s.eyoc_mean_rre_deg == pytest.approx(2.0)
    # EYOC's rule: a pair counts in the bin it was sampled for, its distance notwithstanding
    s = summarize(
        [3, 6, 7, 60], [True, True, False, True], [0.0, 2.0, 50.0, 0.0], [0.0, 1.0, 9.0, 0.0], assigned=[0, 0, 0, None]
    )
    assert s.per_bin[0].n_pairs == 3 and s.per_bin[0].rr == pytest.approx(2 / 3)
    assert s.n_off_bin == 1 and s.n_outside_bins == 1


def test_summarize_empty():
    s = summarize([], [], [], [])
    assert s.rr is None and s.mrr is None and s.mean_rre_deg is None and len(s.empty_bins) == 5


def test_inlier_ratio_under_a_known_pose():
    rng = np.random.default_rng(0)
    src = rng.uniform(-10, 10, size=(100, 3)).astype(np.float32)
    T = random_rigid(rng)
    tgt = transform_points(T, src)
    idx_src = np.arange(8)
    idx_tgt = np.array([0, 1, 2, 3, 4, 5, 50, 60])  # 6 right, 2 wrong
    assert inlier_ratio(src, tgt, idx_src, idx_tgt, T) == pytest.approx(6 / 8)
    assert inlier_ratio(src, tgt, idx_src[:0], idx_tgt[:0], T) == 0.0
    with pytest.raises(ValueError, match="idx_tgt"):
        inlier_ratio(src, tgt, idx_src, idx_tgt[:3], T)


def test_feature_match_recall_top1_and_top5():
    rng = np.random.default_rng(3)
    n = 200
    src = rng.uniform(-30, 30, size=(n, 3)).astype(np.float32)
    T = random_rigid(rng)
    tgt = transform_points(T, src)
    feats = rng.normal(size=(n, 16)).astype(np.float32)
    # exact features: the true match is always the nearest
    assert feature_match_recall(src, tgt, feats, feats, T) == {1: 1.0, 5: 1.0}
    # three decoys per point, close in feature space but far away in space, push the true match to rank 4
    target_points = np.concatenate([tgt, np.full((3 * n, 3), 1e4, np.float32)])
    target_feats = np.concatenate([feats + 0.01] + [feats + 1e-3 * (s + 1) for s in range(3)])
    rho = feature_match_recall(src, target_points, feats, target_feats, T, ks=(1, 3, 4, 5))
    assert rho[1] == 0.0 and rho[3] == 0.0
    assert rho[4] == 1.0 and rho[5] == 1.0


def test_feature_match_recall_on_a_subset_estimates_the_whole():
    rng = np.random.default_rng(4)
    src = rng.uniform(-30, 30, size=(5000, 3)).astype(np.float32)
    feats = rng.normal(size=(5000, 8)).astype(np.float32)
    noisy = feats + rng.normal(scale=0.5, size=feats.shape).astype(np.float32)
    whole = feature_match_recall(src, src, feats, noisy, np.eye(4))
    part = feature_match_recall(src, src, feats, noisy, np.eye(4), max_points=1000, seed=1)
    assert 0.1 < whole[1] < 0.95
    assert part[1] == pytest.approx(whole[1], abs=0.05) and part[5] == pytest.approx(whole[5], abs=0.05)


def test_bootstrap_intervals_match_the_normal_approximation_of_a_binomial():
    """A bin of 400 pairs at RR 0.5: the percentile interval is about +- 1.96 sqrt(p (1 - p) / n) = +- 0.049."""
    distances = np.full(400, 7.0)
    success = np.zeros((1, 400), dtype=bool)
    success[0, ::2] = True
    intervals = bootstrap_recall(distances, success, bins=((5, 10),), resamples=4000, seed=1)
    low, high = intervals.mrr[0]
    assert low == pytest.approx(0.451, abs=0.012) and high == pytest.approx(0.549, abs=0.012)
    assert intervals.per_bin[0][0] == (low, high)  # one bin: mRR is its RR


def test_bootstrap_is_stratified_paired_and_leaves_empty_bins_out():
    rng = np.random.default_rng(0)
    distances = np.concatenate([np.full(30, 7.0), np.full(30, 15.0)])  # [5,10) and [10,20); the rest empty
    a = rng.random(60) < np.where(distances < 10, 0.8, 0.3)
    success = np.stack([a, a, np.ones(60, dtype=bool)])
    intervals = bootstrap_recall(distances, success, resamples=500, seed=0)
    assert intervals.per_bin[0][2:] == (None, None, None)
    point = (a[:30].mean() + a[30:].mean()) / 2  # the bins' mean, as summarize's mRR
    low, high = intervals.mrr[0]
    assert low <= point <= high and high - low > 0.05
    assert intervals.mrr_difference[1] == (0.0, 0.0)  # the same outcomes under the same draws
    assert intervals.mrr[2] == (1.0, 1.0) and intervals.mrr_difference[2][0] > 0
    with pytest.raises(ValueError, match="rows, 60 pairs"):
        bootstrap_recall(distances, a)
