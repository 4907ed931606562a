"""SC2-PCR: its stages against float64 numpy references, today's implementation (kept in the benchmark), planted
outliers, and FPFH matches on real pairs."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from pipeline.archives import open_archive
from pipeline.evaluate import EvalConfig, run_evaluation
from pipeline.geometry import random_rigid, transform_points, voxel_downsample_indices
from pipeline.labeler.sc2pcr import (
    DegenerateCorrespondences,
    Sc2PcrConfig,
    common_neighbours,
    compatibility,
    consensus,
    generate_hypotheses,
    inlier_counts,
    leading_eigenvector,
    pick_seeds,
    sc2pcr,
    sc_leading_eigenvector,
    second_order_compatibility,
    weighted_svd,
)
from pipeline.labeler.sc2pcr_cpu import HYPOTHESIS_PART, PositiveEntries
from pipeline.metrics import pose_errors
from pipeline.pairs import pairs_of_archive, with_ground_truth
from pipeline.registration import Features, Fpfh, RansacConfig, Sc2PcrEstimator, make_estimator, match_features


def _as_torch(*arrays):
    return [torch.from_numpy(np.ascontiguousarray(a)) for a in arrays]


@pytest.fixture(scope="module")
def today():
    """The SC2-PCR implementation before the int8 / shared-distance rewrite, as the benchmark keeps it."""
    path = Path(__file__).resolve().parents[3] / "benchmarks" / "bench_sc2pcr.py"
    spec = importlib.util.spec_from_file_location("bench_sc2pcr", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses and pydantic look the module up by name
    spec.loader.exec_module(module)
    return module


# --- weighted SVD ---------------------------------------------------------------------------------------------


def test_weighted_svd_recovers_a_known_transform_and_ignores_zero_weight_rows():
    rng = np.random.default_rng(0)
    T = random_rigid(rng, 180.0, 30.0)
    src = rng.uniform(-20, 20, size=(50, 3))
    tgt = transform_points(T, src)
    tgt[:10] += rng.uniform(-50, 50, size=(10, 3))  # corrupted rows, weight 0
    weights = rng.uniform(0.2, 3.0, size=50)
    weights[:10] = 0
    est = weighted_svd(*_as_torch(src, tgt, weights))
    assert est.dtype == torch.float64 and est.shape == (4, 4)
    np.testing.assert_allclose(est.numpy(), T, atol=1e-9)
    # without the weights the corrupted rows pull the estimate away
    assert np.abs(weighted_svd(*_as_torch(src, tgt)).numpy() - T).max() > 0.1


def test_weighted_svd_is_batched():
    rng = np.random.default_rng(1)
    Ts = np.stack([random_rigid(rng) for _ in range(4)])
    src = rng.normal(size=(4, 12, 3)) * 5
    tgt = np.einsum("bij,bkj->bki", Ts[:, :3, :3], src) + Ts[:, None, :3, 3]
    np.testing.assert_allclose(weighted_svd(*_as_torch(src, tgt)).numpy(), Ts, atol=1e-9)


def test_weighted_svd_turns_a_reflection_into_the_best_rotation():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(40, 3)) * [10.0, 3.0, 1.0]
    tgt = src * [1.0, 1.0, -1.0] + rng.normal(scale=0.01, size=src.shape)  # a mirror image
    weights = rng.uniform(0.5, 1.5, size=40)
    T = weighted_svd(*_as_torch(src, tgt, weights)).numpy()
    R = T[:3, :3]
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    # scipy's weighted Kabsch (a proper rotation by construction) on the weighted-centred sets
    w = weights / weights.sum()
    ref, _ = Rotation.align_vectors(tgt - w @ tgt, src - w @ src, weights=weights)
    np.testing.assert_allclose(R, ref.as_matrix(), atol=1e-6)


# --- compatibility, seeds, SC2 against numpy --------------------------------------------------------------------


def _planted(rng, n, outlier_ratio, noise_m=0.05, points=None):
    """(src, tgt, T, is_inlier): inliers are T src + noise, outliers random within the target cloud's extent."""
    T = random_rigid(rng, 180.0, 20.0)
    src = points[rng.choice(len(points), n, replace=False)].astype(np.float64) if points is not None else None
    if src is None:
        src = rng.uniform(-30, 30, size=(n, 3)) * [1.0, 1.0, 0.1]
    tgt = transform_points(T, src) + rng.normal(scale=noise_m, size=(n, 3))
    outlier = rng.random(n) < outlier_ratio
    tgt[outlier] = rng.uniform(tgt.min(axis=0), tgt.max(axis=0), size=(int(outlier.sum()), 3))
    return src, tgt, T, ~outlier


def _numpy_cross(src, tgt):
    ds = np.linalg.norm(src[:, None] - src[None], axis=2)
    dt = np.linalg.norm(tgt[:, None] - tgt[None], axis=2)
    return np.abs(ds - dt), ds


@pytest.mark.parametrize("fused", [True, False], ids=["numba", "torch-blocks"])
def test_compatibility_matches_numpy(fused):
    rng = np.random.default_rng(3)
    src, tgt, _, _ = _planted(rng, 90, 0.5, noise_m=0.1)
    d = 0.6
    cross, _ = _numpy_cross(src, tgt)
    compat = compatibility(*_as_torch(src, tgt), d, block_rows=32, fused=fused)  # several torch blocks
    # float32 lengths of ~60 m carry ~5e-6 m of rounding, ~2e-5 in SC
    np.testing.assert_allclose(compat.sc.numpy(), np.clip(1 - cross**2 / d**2, 0, None), atol=1e-4)
    clear = np.abs(cross - d) > 1e-4
    clear_tight = np.abs(cross - d / 2) > 1e-4
    np.testing.assert_array_equal(compat.hard.numpy()[clear], (cross < d)[clear])
    np.testing.assert_array_equal(compat.hard_tight.numpy()[clear_tight], (cross < d / 2)[clear_tight])
    assert 0.2 < compat.hard.numpy().mean() < 0.9  # the case is not trivial


def test_the_fused_kernel_agrees_with_the_torch_blocks_on_a_real_scan(koide_pair):
    """Both paths at 3003 correspondences of real voxels (distances up to ~100 m): SC to float32 rounding, the
    masks equal except within that rounding of a threshold, the NMS pairs (row-major order) equal (3003 rows: the
    NMS kernel's last 8-byte word of marks is part padding)."""
    source, _, _ = koide_pair
    rng = np.random.default_rng(12)
    voxels = source[voxel_downsample_indices(source, 0.3)]
    src, tgt, _, _ = _planted(rng, 3003, 0.8, noise_m=0.1, points=voxels)
    src[1::7] = src[::7][: len(src[1::7])] + 0.01  # close source pairs for the NMS lists
    p, q = _as_torch(src.astype(np.float32), tgt.astype(np.float32))
    fused, blocks = compatibility(p, q, 0.6, 0.1, fused=True), compatibility(p, q, 0.6, 0.1, fused=False)
    np.testing.assert_allclose(fused.sc.numpy(), blocks.sc.numpy(), atol=1e-4, rtol=0)
    cross, _ = _numpy_cross(src, tgt)
    for mine, theirs, threshold in ((fused.hard, blocks.hard, 0.6), (fused.hard_tight, blocks.hard_tight, 0.3)):
        differ = (mine != theirs).numpy()
        assert differ.sum() <= 1e-5 * differ.size and np.all(np.abs(cross[differ] - threshold) < 1e-4)
    assert len(fused.source_near) > 400
    np.testing.assert_array_equal(fused.source_near.numpy(), blocks.source_near.numpy())


def test_the_serial_and_threaded_kernels_give_the_same_result():
    """One torch thread runs the kernels' serial builds, more their OpenMP builds: the same arithmetic per pair, and
    torch's thread count left as it was."""
    rng = np.random.default_rng(15)
    src, tgt, T, _ = _planted(rng, 600, 0.5, noise_m=0.1)
    p, q = _as_torch(src, tgt)
    threads = torch.get_num_threads()
    results = []
    try:
        for n in (1, 3, 2):  # 3 before 2: a first launch of numba's pool (2 threads here) would resize torch's
            torch.set_num_threads(n)
            compat = compatibility(p, q, 0.6, 0.5)
            rows = torch.arange(0, 600, 7)
            sc2 = second_order_compatibility(compat.hard, compat.hard_tight, rows, sparse=True)
            weights = torch.from_numpy(np.random.default_rng(16).random(600))  # sums that depend on their order
            counts = inlier_counts(torch.from_numpy(np.stack([T, np.eye(4)])), p, q, 0.6, weights)
            results.append([compat.sc, compat.hard, compat.hard_tight, compat.source_near, sc2, *counts])
            assert torch.get_num_threads() == n  # numba's OpenMP pool shares torch's libgomp and must not resize it
    finally:
        torch.set_num_threads(threads)
    assert len(results[0][3]) > 0
    for serial, *threaded in zip(*results, strict=True):
        assert all(torch.equal(serial, other) for other in threaded)


def test_the_reused_buffers_give_the_fresh_arrays_results():
    """Growing (300 -> 500 rows) and shrinking (500 -> 200) the thread's buffers: each call equals a fresh one, for
    the compatibilities, SC's positive entries (mostly outliers: the sparse power iteration) and the SC2 rows."""
    rng = np.random.default_rng(17)
    for n in (300, 500, 200):
        p, q = _as_torch(*_planted(rng, n, 0.9)[:2])
        fresh, reused = compatibility(p, q, 0.6, 0.5), compatibility(p, q, 0.6, 0.5, reuse=True)
        for name in ("sc", "hard", "hard_tight", "source_near", "sc_positive"):
            assert torch.equal(getattr(fresh, name), getattr(reused, name)), name
        assert reused.sc.shape == (n, n) and int(reused.sc_positive.sum()) < 0.15 * n * n
        assert torch.equal(sc_leading_eigenvector(fresh, 20), sc_leading_eigenvector(reused, 20, reuse=True))
        rows = torch.arange(0, n, 3)
        sc2 = second_order_compatibility(reused.hard, reused.hard_tight, rows, sparse=True, reuse=True)
        assert sc2.shape == (len(rows), n)
        assert torch.equal(second_order_compatibility(fresh.hard, fresh.hard_tight, rows, sparse=True), sc2)


@pytest.mark.parametrize("sparse", [True, False], ids=["bit-packed", "int8"])
def test_second_order_compatibility_matches_numpy(sparse):
    rng = np.random.default_rng(4)
    src, tgt, _, _ = _planted(rng, 70, 0.6, noise_m=0.1)
    compat = compatibility(*_as_torch(src, tgt), 0.6)
    rows = torch.tensor([0, 5, 17, 33, 69])
    hard, tight = compat.hard.numpy().astype(np.float64), compat.hard_tight.numpy().astype(np.float64)
    expected = (tight[rows.numpy()] @ tight) * hard[rows.numpy()]
    np.testing.assert_array_equal(
        second_order_compatibility(compat.hard, compat.hard_tight, rows, chunk=2, sparse=sparse).numpy(), expected
    )
    assert expected.max() > 5  # 70 rows: two 64-bit words per packed row, the second one partly padding


@pytest.mark.parametrize("sparse", [True, False], ids=["bit-packed", "int8"])
def test_the_counts_are_exact_beyond_the_int8_range(sparse):
    # a 700-row inlier block: the tight neighbours of the inliers number ~500, common counts far above 127 / 255
    rng = np.random.default_rng(10)
    src, tgt, _, _ = _planted(rng, 700, 0.3, noise_m=0.02)
    compat = compatibility(*_as_torch(src, tgt), 0.6, block_rows=64)
    rows = torch.from_numpy(rng.choice(700, 150, replace=False))
    tight = compat.hard_tight.numpy().astype(np.float64)
    expected = (tight[rows.numpy()] @ tight) * compat.hard.numpy()[rows.numpy()]
    assert expected.max() > 300
    got = second_order_compatibility(compat.hard, compat.hard_tight, rows, chunk=64, sparse=sparse)
    assert got.dtype == torch.float32
    np.testing.assert_array_equal(got.numpy(), expected)
    counts = common_neighbours(compat.hard_tight[rows], compat.hard_tight)
    assert counts.dtype == torch.int32
    np.testing.assert_array_equal(counts.numpy(), tight[rows.numpy()] @ tight)


def test_leading_eigenvector_matches_eigh():
    rng = np.random.default_rng(5)
    src, tgt, _, _ = _planted(rng, 60, 0.5)
    sc = compatibility(*_as_torch(src, tgt), 0.6).sc
    _, vectors = np.linalg.eigh(sc.double().numpy())
    reference = np.abs(vectors[:, -1])  # Perron vector of a non-negative matrix, sign fixed
    np.testing.assert_allclose(leading_eigenvector(sc.double(), 200).numpy(), reference, atol=1e-6)


def test_positive_entries_are_the_rows_nonzeros_and_products_their_sequential_sums():
    """301 columns (the last block of eight is short), rows empty, full, positive only at either end: the CSR rows
    are numpy's nonzeros, and a product is each row's float64 sum in column order, rounded once to float32 (bit
    for bit), at one thread and at two."""
    rng = np.random.default_rng(18)
    n = 301
    matrix = np.where(rng.random((n, n)) < 0.05, rng.random((n, n)), 0.0).astype(np.float32)
    matrix[3] = 0.0
    matrix[4] = rng.random(n) + 0.5
    matrix[5, :] = 0.0
    matrix[5, [0, n - 1]] = 0.25
    x = rng.random(n).astype(np.float32)
    rows, columns = np.nonzero(matrix)
    terms = np.zeros((n, n))
    terms[rows, columns] = matrix[rows, columns].astype(np.float64) * x[columns].astype(np.float64)
    sequential = np.cumsum(terms, axis=1)[:, -1].astype(np.float32)  # zeros add nothing to a float64 sum
    threads = torch.get_num_threads()
    try:
        for count in (1, 2):
            torch.set_num_threads(count)
            positive = PositiveEntries(torch.from_numpy(matrix), torch.from_numpy((matrix > 0).sum(axis=1)))
            np.testing.assert_array_equal(positive.offsets, np.concatenate([[0], np.cumsum((matrix > 0).sum(axis=1))]))
            np.testing.assert_array_equal(positive.columns, columns)
            np.testing.assert_array_equal(positive.values, matrix[rows, columns])
            np.testing.assert_array_equal((positive @ torch.from_numpy(x)).numpy(), sequential)
    finally:
        torch.set_num_threads(threads)


def test_sc_eigenvector_reads_the_positive_entries_where_most_correspondences_are_outliers():
    """The fused pass counts SC's positive entries per row; mostly-outlier correspondences (a small positive share)
    take the sparse power iteration, equal to the dense one to float32 rounding; inlier-rich ones, and the torch
    blocks (no counts), the dense one itself."""
    rng = np.random.default_rng(19)
    for outlier_ratio in (0.95, 0.1):
        p, q = _as_torch(*_planted(rng, 400, outlier_ratio, noise_m=0.05)[:2])
        compat = compatibility(p, q, 0.6)
        np.testing.assert_array_equal(compat.sc_positive.numpy(), (compat.sc > 0).sum(dim=1).numpy())
        share = float(compat.sc_positive.sum()) / 400**2
        dense = leading_eigenvector(compat.sc, 20)
        if outlier_ratio > 0.5:
            assert share < 0.15
            np.testing.assert_allclose(sc_leading_eigenvector(compat, 20).numpy(), dense.numpy(), rtol=0, atol=1e-6)
            assert not torch.equal(sc_leading_eigenvector(compat, 20), dense)  # the other summation was taken
        else:
            assert share > 0.15
            assert torch.equal(sc_leading_eigenvector(compat, 20), dense)
        blocks = compatibility(p, q, 0.6, fused=False)
        assert blocks.sc_positive is None
        assert torch.equal(sc_leading_eigenvector(blocks, 20), leading_eigenvector(blocks.sc, 20))


@pytest.mark.parametrize("fused", [True, False], ids=["numba", "torch-blocks"])
def test_pick_seeds_matches_a_numpy_nms(fused):
    rng = np.random.default_rng(6)
    src = rng.uniform(0, 10, size=(120, 3))
    scores = rng.random(120)
    radius = 2.0
    _, dist = _numpy_cross(src, src)
    is_max = np.all((scores[:, None] >= scores[None, :]) | (dist >= radius), axis=1)
    expected = np.argsort(-(scores * is_max), kind="stable")[:40]
    # the NMS neighbours come from the compatibility pass over the source distances, block by block
    near = compatibility(*_as_torch(src, src + 1.0), 0.6, near_radius_m=radius, block_rows=50, fused=fused).source_near
    pairs = {tuple(pair) for pair in near.tolist()}
    assert pairs == {(i, j) for i, j in zip(*np.nonzero(dist < radius), strict=True) if i != j}
    seeds = pick_seeds(torch.from_numpy(scores), near, 40)
    np.testing.assert_array_equal(seeds.numpy(), expected)
    assert 5 < is_max.sum() < 40  # suppression happened and the tail is filled as in the reference


def test_consensus_matches_numpy_residuals():
    rng = np.random.default_rng(7)
    src, tgt, T, _ = _planted(rng, 200, 0.5, noise_m=0.3)
    Ts = np.stack([T, random_rigid(rng), np.eye(4)])
    mask = consensus(torch.from_numpy(Ts), *_as_torch(src, tgt), 0.6).numpy()
    residual = np.linalg.norm(np.einsum("hij,nj->hni", Ts[:, :3, :3], src) + Ts[:, None, :3, 3] - tgt, axis=2)
    clear = np.abs(residual - 0.6) > 1e-6
    np.testing.assert_array_equal(mask[clear], (residual < 0.6)[clear])


def test_the_default_sc2_path_follows_the_share_of_hard_entries():
    """Mostly-outlier correspondences (few hard entries) take the bit-packed path, inlier-rich ones the int8
    product; both give the dense counts."""
    rng = np.random.default_rng(13)
    for outlier_ratio in (0.95, 0.1):
        src, tgt, _, _ = _planted(rng, 400, outlier_ratio, noise_m=0.05)
        compat = compatibility(*_as_torch(src, tgt), 0.6)
        rows = torch.arange(0, 400, 5)
        tight = compat.hard_tight.numpy().astype(np.float64)
        expected = (tight[rows.numpy()] @ tight) * compat.hard.numpy()[rows.numpy()]
        share = float(compat.hard[rows].float().mean())
        assert (share < 0.25) == (outlier_ratio > 0.5)
        got = second_order_compatibility(compat.hard, compat.hard_tight, rows)
        np.testing.assert_array_equal(got.numpy(), expected)


def test_inlier_counts_match_the_consensus_masks():
    """Counts and weight sums of each hypothesis, the sums in ascending correspondence order (a sequential float64
    sum, bit for bit), over more hypotheses than one vectorised part and a last part filled with padding."""
    rng = np.random.default_rng(14)
    src, tgt, T, _ = _planted(rng, 500, 0.5, noise_m=0.3)
    others = [random_rigid(rng, 3.0, 0.5) @ T for _ in range(HYPOTHESIS_PART + 3)]
    Ts = torch.from_numpy(np.stack([T, random_rigid(rng), np.eye(4), T, *others]))
    p, q = _as_torch(src, tgt)
    weights = torch.from_numpy(rng.random(500))
    mask = consensus(Ts, p, q, 0.6)
    counts, sums = inlier_counts(Ts, p, q, 0.6, weights)
    assert counts.dtype == torch.int64 and sums.dtype == torch.float64 and counts.shape == (len(Ts),)
    np.testing.assert_array_equal(counts.numpy(), mask.sum(dim=1).numpy())
    np.testing.assert_array_equal(sums.numpy(), np.cumsum(mask.double().numpy() * weights.numpy(), axis=1)[:, -1])
    assert 100 < counts[0] < 500 and counts[0] == counts[3] and len(set(counts[4:].tolist())) > 10
    np.testing.assert_array_equal(inlier_counts(Ts[0], p, q, 0.6)[1].numpy(), counts[:1].double().numpy())


def test_hypotheses_and_poses_are_todays(today, koide_pair):
    """Against the implementation before the rewrite: the same seeds and winner, poses equal to 1e-8.

    The seeds are compared as a set, each with its hypothesis: the two compute SC with different float32
    roundings, so two seeds whose confidences tie to a few ulp may come in either order (seen on an AVX2 CPU).
    """
    source, _, _ = koide_pair
    voxels = source[voxel_downsample_indices(source, 0.3)]
    rng = np.random.default_rng(11)
    for n, outlier_ratio, config in ((1500, 0.9, Sc2PcrConfig()), (900, 0.7, Sc2PcrConfig(max_correspondences=600))):
        src, tgt, _, _ = _planted(rng, n, outlier_ratio, noise_m=0.05, points=voxels)
        p, q = _as_torch(src.astype(np.float32), tgt.astype(np.float32))
        weights = torch.from_numpy(rng.random(n))
        ours, theirs = sc2pcr(p, q, config, weights), today.reference_sc2pcr(p, q, config, weights)
        seeds_ours, seeds_theirs = ours.hypotheses.seed_rows.numpy(), theirs.hypotheses.seed_rows.numpy()
        by_seed_ours, by_seed_theirs = np.argsort(seeds_ours), np.argsort(seeds_theirs)
        np.testing.assert_array_equal(seeds_ours[by_seed_ours], seeds_theirs[by_seed_theirs])
        np.testing.assert_allclose(
            ours.hypotheses.T_target_source.numpy()[by_seed_ours],
            theirs.hypotheses.T_target_source.numpy()[by_seed_theirs],
            atol=1e-3,
        )
        assert seeds_ours[ours.best_hypothesis] == seeds_theirs[theirs.best_hypothesis]
        assert ours.n_inliers == theirs.n_inliers
        np.testing.assert_allclose(ours.T_target_source.numpy(), theirs.T_target_source.numpy(), atol=1e-8)
        hyps = generate_hypotheses(p, q, config, weights)
        np.testing.assert_array_equal(hyps.used_rows.numpy(), theirs.hypotheses.used_rows.numpy())


# --- end to end -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("outlier_ratio", [0.9, 0.95])
@pytest.mark.parametrize("seed", [0, 1])
def test_sc2pcr_recovers_a_known_transform_among_outliers(koide_pair, outlier_ratio, seed):
    source, _, _ = koide_pair
    voxels = source[voxel_downsample_indices(source, 0.3)]
    rng = np.random.default_rng(seed)
    src, tgt, T, inlier = _planted(rng, 3000, outlier_ratio, noise_m=0.05, points=voxels)
    result = sc2pcr(*_as_torch(src.astype(np.float32), tgt.astype(np.float32)))
    rre, rte = pose_errors(result.T_target_source.numpy(), T)
    assert rre < 5.0 and rte < 2.0, (rre, rte)
    assert rre < 1.0 and rte < 0.2, (rre, rte)  # tighter than success: the refinement uses all inliers
    assert result.T_target_source.dtype == torch.float64
    # the inlier mask is the planted inlier set, up to outliers that happen to land near their true match
    mask = result.inlier_mask.numpy()
    assert mask[inlier].mean() > 0.95 and (mask & ~inlier).sum() <= 0.02 * inlier.sum() + 3
    assert result.n_inliers == mask.sum()
    assert len(result.hypotheses) == int(0.2 * 3000)


def test_subsampling_above_max_correspondences_keeps_the_best_weighted():
    rng = np.random.default_rng(8)
    src, tgt, T, inlier = _planted(rng, 1500, 0.9)
    weights = np.where(inlier, 0.9, 0.1) + rng.uniform(0, 0.05, size=1500)
    result = sc2pcr(*_as_torch(src, tgt), Sc2PcrConfig(max_correspondences=400), torch.from_numpy(weights))
    assert len(result.hypotheses.used_rows) == 400 and len(result.inlier_mask) == 1500
    assert inlier[result.hypotheses.used_rows.numpy()].sum() == inlier.sum()  # every inlier kept (~150 < 400)
    assert pose_errors(result.T_target_source.numpy(), T)[0] < 1.0


@pytest.mark.parametrize(
    ("src", "tgt", "message"),
    [
        (np.zeros((2, 3)), np.zeros((2, 3)), "at least 3 correspondences"),
        (np.zeros((5, 3)), np.zeros((4, 3)), r"two \(N, 3\) tensors of one shape"),
        (np.zeros((5, 2)), np.zeros((5, 2)), r"two \(N, 3\) tensors of one shape"),
        (np.ones((6, 3)), np.arange(18.0).reshape(6, 3) ** 1.5, "all 6 source points are identical"),
        (np.outer(np.arange(6.0), [1, 2, 3]), np.arange(18.0).reshape(6, 3) ** 1.5, "source points are collinear"),
        (np.arange(18.0).reshape(6, 3) ** 1.5, np.outer(np.arange(6.0), [1, 0, 0]) + 4, "target points are collinear"),
        (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [np.nan, 0, 0]]), np.eye(4, 3), "1 of 4 source points are NaN"),
    ],
)
def test_degenerate_input_raises_a_clear_value_error(src, tgt, message):
    with pytest.raises(DegenerateCorrespondences, match=message) as error:
        sc2pcr(*_as_torch(np.asarray(src, dtype=np.float32), np.asarray(tgt, dtype=np.float32)))
    assert isinstance(error.value, ValueError)


def test_the_estimator_raises_on_too_few_keypoints():
    few = Features(np.eye(3, dtype=np.float64)[:2], np.ones((2, 33), dtype=np.float32))
    with pytest.raises(ValueError, match="at least 3 correspondences"):
        Sc2PcrEstimator()(few, few, 0)


def test_match_features_is_the_euclidean_nearest_neighbour():
    rng = np.random.default_rng(9)
    a = rng.uniform(0, 200, size=(300, 33)).astype(np.float32)  # FPFH-like: unnormalised histograms
    b = rng.uniform(0, 200, size=(400, 33)).astype(np.float32)
    src_rows, tgt_rows = match_features(*_as_torch(a, b))
    expected = np.linalg.norm(a[:, None].astype(np.float64) - b[None], axis=2).argmin(axis=1)
    np.testing.assert_array_equal(src_rows.numpy(), np.arange(300))
    np.testing.assert_array_equal(tgt_rows.numpy(), expected)
    src_m, tgt_m = match_features(*_as_torch(a, b), mutual=True)
    back = np.linalg.norm(b[:, None].astype(np.float64) - a[None], axis=2).argmin(axis=1)
    np.testing.assert_array_equal(src_m.numpy(), np.flatnonzero(back[expected] == np.arange(300)))
    np.testing.assert_array_equal(tgt_m.numpy(), expected[src_m.numpy()])


# --- FPFH correspondences: synthetic pairs > 10 m apart and the real HDL-32E pair ------------------------------


def test_sc2_registers_fpfh_on_synthetic_pairs_beyond_10m(synthetic_archive):
    archive = open_archive("kitti", synthetic_archive / "kitti")
    dense = pairs_of_archive(archive, ["08"], "eval", seed=0, sampler="dense")
    far = [p for p in dense if 10.0 < p.distance_m < 15.0]
    assert len(far) >= 2
    fpfh, estimator = Fpfh(), make_estimator("sc2")
    for pair in far[:2]:
        source = fpfh(archive.load(pair.sequence, pair.source).points)
        target = fpfh(archive.load(pair.sequence, pair.target).points)
        result = estimator(source, target, 0)
        rre, rte = pose_errors(result.T_target_source, pair.T_target_source)
        assert rre < 5.0 and rte < 2.0, (pair, rre, rte)


def test_sc2_registers_fpfh_on_the_real_hdl32e_pair(koide_pair):
    source, target, T_gt = koide_pair
    fpfh = Fpfh()
    a, b = fpfh(source), fpfh(target)
    estimator = make_estimator("sc2", config=RansacConfig())  # as the evaluator builds it
    result = estimator(a, b, 0)
    rre, rte = pose_errors(result.T_target_source, T_gt)
    assert rre < 2.5 and rte < 0.3, (rre, rte)  # the bounds the RANSAC test holds on this pair
    assert result.n_inliers > 100
    np.testing.assert_array_equal(estimator(a, b, 0).T_target_source, result.T_target_source)  # seeded


def test_the_evaluator_runs_the_sc2_estimator(koide_folder):
    archive = open_archive("folder", koide_folder)
    config = EvalConfig(estimator="sc2")
    report = run_evaluation(archive, [with_ground_truth(archive.index("koide"), 0, 1)], config, progress=False)
    (row,) = report.pairs
    assert report.n_errors == 0 and row.error is None
    assert row.success and row.rre_deg < 2.5 and row.rte_m < 0.3, row
    assert report.config["estimator"] == "sc2"
