"""RLS on the real HDL-32E pair's voxels with planted proposals and a known pose."""

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from pipeline.geometry import random_rigid, transform_points, voxel_downsample_indices
from pipeline.labeler.rls import RlsConfig, reliable_label_selection
from pipeline.labeler.sc2pcr import DegenerateCorrespondences, top_rows
from pipeline.metrics import inlier_ratio, pose_errors


@pytest.fixture(scope="module")
def voxels(koide_pair):
    """(source voxels (Ms, 3), target voxels (Mt, 3), T_target_source) of the real pair at 0.3 m."""
    source, target, T_target_source = koide_pair
    return source[voxel_downsample_indices(source, 0.3)], target[voxel_downsample_indices(target, 0.3)], T_target_source


def _proposals(voxels, n, inlier_ratio_, rng):
    """Rows (src, tgt) and scores: true matches under the ground truth (NN within 0.3 m) and random pairs."""
    src, tgt, T = voxels
    dist, nn = cKDTree(tgt).query(transform_points(T, src.astype(np.float64)))
    good = np.flatnonzero(dist < 0.3)
    n_in = int(inlier_ratio_ * n)
    src_rows = np.concatenate([rng.choice(good, n_in, replace=False), rng.integers(0, len(src), n - n_in)])
    tgt_rows = np.concatenate([nn[src_rows[:n_in]], rng.integers(0, len(tgt), n - n_in)])
    return src_rows, tgt_rows


def _run(src, tgt, src_rows, tgt_rows, scores, config, pair_score=None, seed=0):
    return reliable_label_selection(
        torch.from_numpy(np.asarray(src, dtype=np.float32)),
        torch.from_numpy(np.asarray(tgt, dtype=np.float32)),
        torch.from_numpy(np.asarray(src_rows, dtype=np.int64)),
        torch.from_numpy(np.asarray(tgt_rows, dtype=np.int64)),
        torch.from_numpy(np.asarray(scores, dtype=np.float32)),
        pair_score,
        config,
        torch.Generator().manual_seed(seed),
    )


def test_rls_finds_the_pose_and_selects_inlier_labels(voxels):
    src, tgt, T = voxels
    rng = np.random.default_rng(0)
    src_rows, tgt_rows = _proposals(voxels, 3000, 0.1, rng)  # 90 % outliers
    result = _run(src, tgt, src_rows, tgt_rows, rng.uniform(0, 1, 3000), RlsConfig())
    rre, rte = pose_errors(result.T_target_source.numpy(), T)
    assert rre < 1.0 and rte < 0.3, (rre, rte)
    assert result.T_target_source.dtype == torch.float64 and result.n_hypotheses == 600
    assert len(result.src_rows) == RlsConfig().num_labels < result.n_candidates  # M respected, and it cut
    assert result.src_rows.dtype == torch.int64 and result.tgt_rows.dtype == torch.int64
    assert result.weights.dtype == torch.float32 and bool((result.weights[:-1] >= result.weights[1:]).all())
    assert float(result.weights.min()) >= 0 and float(result.weights.max()) <= 1
    ratio = inlier_ratio(src, tgt, result.src_rows.numpy(), result.tgt_rows.numpy(), T)  # 0.6 m under the truth
    assert ratio > 0.9, ratio
    assert result.n_consensus >= 250 and result.pose_score > 0


def test_weighted_ic_prefers_a_high_score_cluster_over_a_larger_low_score_one(voxels):
    src_vox, tgt_vox, T_true = voxels
    rng = np.random.default_rng(1)
    T_wrong = random_rigid(rng, 90.0, 20.0)
    n_true, n_wrong, n_random = 150, 250, 1600
    rows = rng.permutation(len(src_vox))
    true_rows, wrong_rows = rows[:n_true], rows[n_true : n_true + n_wrong]
    # targets: exact images (plus noise) of each cluster under its transform, appended to the target voxels
    true_tgt = transform_points(T_true, src_vox[true_rows].astype(np.float64)) + rng.normal(
        scale=0.03, size=(n_true, 3)
    )
    wrong_tgt = transform_points(T_wrong, src_vox[wrong_rows].astype(np.float64))
    wrong_tgt += rng.normal(scale=0.03, size=wrong_tgt.shape)
    tgt = np.concatenate([tgt_vox, true_tgt, wrong_tgt])
    m = len(tgt_vox)
    src_rows = np.concatenate([true_rows, wrong_rows, rng.integers(0, len(src_vox), n_random)])
    tgt_rows = np.concatenate(
        [m + np.arange(n_true), m + n_true + np.arange(n_wrong), rng.integers(0, len(tgt), n_random)]
    )
    scores = np.concatenate([np.full(n_true, 0.9), np.full(n_wrong, 0.1), rng.uniform(0, 0.3, n_random)])

    plain = _run(src_vox, tgt, src_rows, tgt_rows, scores, RlsConfig(weighted_ic=False))
    assert pose_errors(plain.T_target_source.numpy(), T_wrong)[0] < 1.0  # the case is built to fool plain IC
    assert plain.n_consensus >= n_wrong
    weighted = _run(src_vox, tgt, src_rows, tgt_rows, scores, RlsConfig(weighted_ic=True))
    rre, rte = pose_errors(weighted.T_target_source.numpy(), T_true)
    assert rre < 1.0 and rte < 0.3, (rre, rte)
    assert n_true <= weighted.n_consensus < n_wrong
    # weighted score = IC * mean c = the sum of c over the consensus set
    assert weighted.pose_score == pytest.approx(0.9 * n_true, rel=0.15)


def test_without_top_m_every_nn_within_range_is_kept(voxels):
    src, tgt, _ = voxels
    rng = np.random.default_rng(2)
    src_rows, tgt_rows = _proposals(voxels, 2000, 0.2, rng)
    config = RlsConfig(top_m=False, weighted_ic=False, nn_points=len(src) + 10)  # every source voxel
    result = _run(src, tgt, src_rows, tgt_rows, np.ones(2000), config)
    T_est = result.T_target_source.numpy()
    dist, nn = cKDTree(tgt).query(transform_points(T_est, src.astype(np.float64)))
    clear = np.abs(dist - 2.0) > 1e-4
    expected = set(np.flatnonzero((dist < 2.0) & clear))
    got = set(result.src_rows.numpy().tolist())
    assert expected <= got and got - expected <= set(np.flatnonzero(~clear))
    assert len(got) == len(result.src_rows) == result.n_candidates > RlsConfig().num_labels
    np.testing.assert_array_equal(result.tgt_rows.numpy(), nn[result.src_rows.numpy()])
    # the default weight is 1 - d / 2 m of the NN distance
    np.testing.assert_allclose(result.weights.numpy(), 1 - dist[result.src_rows.numpy()] / 2.0, atol=1e-4)


def test_top_m_keeps_the_best_scored_pairs_of_pair_score(voxels):
    src, tgt, _ = voxels
    rng = np.random.default_rng(3)
    src_rows, tgt_rows = _proposals(voxels, 2000, 0.2, rng)
    per_voxel = torch.from_numpy(rng.uniform(0, 1, len(src)).astype(np.float32))
    calls = []

    def pair_score(s, t):
        calls.append(len(s))
        return per_voxel[s]

    full = _run(src, tgt, src_rows, tgt_rows, np.ones(2000), RlsConfig(top_m=False), pair_score)
    top = _run(src, tgt, src_rows, tgt_rows, np.ones(2000), RlsConfig(num_labels=300), pair_score)
    assert len(top.src_rows) == 300 and calls[1] == full.n_candidates
    np.testing.assert_array_equal(top.weights.numpy(), per_voxel[top.src_rows].numpy())
    np.testing.assert_array_equal(top.src_rows.numpy(), full.src_rows.numpy()[:300])  # same draw, same order
    assert float(top.weights.min()) >= float(full.weights[300:].max())


def test_top_rows_breaks_a_tie_at_the_cut_at_random(voxels):
    generator = torch.Generator().manual_seed(0)
    weights = torch.tensor([0.9, 0.5, 0.5, 0.1, 0.5, 0.7])
    state = generator.get_state()
    assert top_rows(weights, 2, generator).tolist() == [0, 5]  # no tie at the cut: the top 2, no draw
    assert torch.equal(generator.get_state(), state)
    picks = {tuple(top_rows(weights, 3, generator).tolist()) for _ in range(40)}
    assert {p[:2] for p in picks} == {(0, 5)} and {p[2] for p in picks} == {1, 2, 4}
    # equal weights (uniform c): the labels are a random part of the NN pairs, not the lowest voxel rows
    src, tgt, _ = voxels
    src_rows, tgt_rows = _proposals(voxels, 2000, 0.5, np.random.default_rng(5))
    uniform = _run(src, tgt, src_rows, tgt_rows, np.ones(2000), RlsConfig(num_labels=500),
                   lambda s, t: torch.ones(len(s)))  # fmt: skip
    rows = uniform.src_rows.numpy()
    assert len(rows) == 500 and 0.35 < float(np.mean(rows < len(src) / 2)) < 0.65


def test_rls_is_deterministic_given_the_generator(voxels):
    src, tgt, _ = voxels
    src_rows, tgt_rows = _proposals(voxels, 1500, 0.2, np.random.default_rng(4))
    a = _run(src, tgt, src_rows, tgt_rows, np.ones(1500), RlsConfig(nn_points=1000), seed=5)
    b = _run(src, tgt, src_rows, tgt_rows, np.ones(1500), RlsConfig(nn_points=1000), seed=5)
    c = _run(src, tgt, src_rows, tgt_rows, np.ones(1500), RlsConfig(nn_points=1000), seed=6)
    np.testing.assert_array_equal(a.src_rows.numpy(), b.src_rows.numpy())
    np.testing.assert_array_equal(a.T_target_source.numpy(), b.T_target_source.numpy())
    assert set(a.src_rows.numpy().tolist()) != set(c.src_rows.numpy().tolist())


def test_degenerate_cases_name_their_cause(voxels):
    src, tgt, _ = voxels
    src_rows, tgt_rows = _proposals(voxels, 500, 0.3, np.random.default_rng(6))
    ones = np.ones(500)
    with pytest.raises(DegenerateCorrespondences, match="at least 3 proposals"):
        _run(src, tgt, src_rows[:2], tgt_rows[:2], ones[:2], RlsConfig())
    with pytest.raises(DegenerateCorrespondences, match="proposal target rows must be integers in"):
        _run(src, tgt, src_rows, tgt_rows + len(tgt), ones, RlsConfig())
    with pytest.raises(DegenerateCorrespondences, match="scores must be finite and >= 0"):
        _run(src, tgt, src_rows, tgt_rows, -ones, RlsConfig())
    with pytest.raises(DegenerateCorrespondences, match="no source voxel has a target voxel within"):
        _run(src, tgt, src_rows, tgt_rows, ones, RlsConfig(nn_max_distance_m=1e-6))
    bad = src.copy()
    bad[src_rows[0]] = np.nan
    with pytest.raises(ValueError, match="source points are NaN"):
        _run(bad, tgt, src_rows, tgt_rows, ones, RlsConfig())
    with pytest.raises(ValueError, match=r"pair_score returned shape \(3,\)"):
        _run(src, tgt, src_rows, tgt_rows, ones, RlsConfig(), pair_score=lambda s, t: torch.ones(3))
