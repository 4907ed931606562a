"""DCRM: saliency and the semantic score against float64 numpy references, hand-computed AR and AR_gt, and
reselection on a real synthetic scan pair raising the inlier ratio over the feature nearest neighbour."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from pipeline.archives import open_archive
from pipeline.geometry import invert, transform_points
from pipeline.labeler.dcrm import (
    CloudCues,
    DcrmConfig,
    PairCues,
    average_rank_gt,
    candidate_sets,
    dcrm,
    geometric_saliency,
    inlier_ratio,
    jensen_shannon,
    pair_cues,
    reselect,
    semantic_score,
)
from pipeline.labeler.inputs import PairInput
from pipeline.segmentation.base import SegmenterOutput
from pipeline.segmentation.oracle import OracleSegmenter, one_hot_output
from schemas.scan import Scan
from tests.pipeline.labeler.helpers import (
    MATCH_FIELDS,
    VOXEL_M,
    build_pair,
    clustered_features,
    load_pair,
    make_cloud,
    saliency_sorted,
    true_matches,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ---------------------------------------------------------------------------------------------------------------
# helpers


def degraded(scan: Scan, flip_fraction: float, seed: int) -> Scan:
    """The scan with a fraction of its labels replaced by random classes (a weaker "segmenter")."""
    assert scan.labels is not None
    rng = np.random.default_rng(seed)
    labels = scan.labels.copy()
    flip = rng.random(len(labels)) < flip_fraction
    labels[flip] = rng.integers(1, 20, int(flip.sum()))
    return Scan(**{**scan.__dict__, "labels": labels})


def forward_inlier_ratio(pair: PairInput, config: DcrmConfig, T_target_source: np.ndarray) -> float:
    result = dcrm(pair, config)
    return inlier_ratio(result.forward, pair.source.positions, pair.target.positions, T_target_source, VOXEL_M)


# ---------------------------------------------------------------------------------------------------------------
# saliency and the semantic score


def saliency_reference(points: np.ndarray, k: int) -> np.ndarray:
    _, neighbours = cKDTree(points).query(points, k=k)
    rho = np.empty(len(points))
    for i, rows in enumerate(neighbours):
        local = points[rows] - points[rows].mean(axis=0)
        eigenvalues = np.linalg.eigvalsh(local.T @ local / k)
        rho[i] = eigenvalues[0] / eigenvalues.sum()
    return rho


def test_saliency_matches_a_float64_reference_on_random_points():
    points = np.random.default_rng(0).normal(size=(500, 3)) * np.array([5.0, 2.0, 0.5])
    rho = geometric_saliency(torch.from_numpy(points).float(), 48)
    assert rho.dtype == torch.float32 and rho.shape == (500,)
    np.testing.assert_allclose(
        rho.numpy(), saliency_reference(points.astype(np.float32).astype(np.float64), 48), atol=1e-5
    )


def test_saliency_is_zero_on_a_plane_and_large_on_edges_and_corners():
    rng = np.random.default_rng(1)
    grid = np.stack(np.meshgrid(np.arange(30) * 0.1, np.arange(30) * 0.1), axis=-1).reshape(-1, 2)
    plane = np.column_stack([grid, 1e-4 * rng.standard_normal(len(grid))])
    rho_plane = geometric_saliency(torch.from_numpy(plane).float(), 48).numpy()
    assert rho_plane.max() < 1e-3
    # three faces of a box meeting at the origin: the corner and the edges stand out, the face centres do not
    side = np.stack(np.meshgrid(np.arange(20) * 0.1, np.arange(20) * 0.1), axis=-1).reshape(-1, 2)
    zeros = np.zeros((len(side), 1))
    box = np.unique(
        np.round(
            np.concatenate(
                [np.hstack([zeros, side]), np.hstack([side[:, :1], zeros, side[:, 1:]]), np.hstack([side, zeros])]
            ),
            6,
        ),
        axis=0,
    )
    rho = geometric_saliency(torch.from_numpy(box).float(), 48).numpy()
    corner = np.flatnonzero(np.all(box == 0, axis=1))[0]
    edge = np.flatnonzero(np.all(np.isclose(box, [1.0, 0.0, 0.0]), axis=1))[0]
    face = np.flatnonzero(np.all(np.isclose(box, [1.0, 1.0, 0.0]), axis=1))[0]
    assert rho[corner] > rho[edge] > 0.05 and rho[face] < 1e-3, (rho[corner], rho[edge], rho[face])


def semantic_reference(p: np.ndarray, q: np.ndarray, e_p: np.ndarray, e_q: np.ndarray) -> np.ndarray:
    def entropy(z: np.ndarray) -> np.ndarray:
        safe = np.where(z > 0, z, 1.0)
        return -np.sum(np.where(z > 0, z * np.log(safe), 0.0), axis=1)

    def kl(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        safe_a, safe_b = np.where(a > 0, a, 1.0), np.where(a > 0, b, 1.0)
        return np.sum(np.where(a > 0, a * np.log(safe_a / safe_b), 0.0), axis=1)

    m = (p + q) / 2
    jsd = (kl(p, m) + kl(q, m)) / 2
    w_c = (entropy(p) + entropy(q)) / (2 * np.log(p.shape[1]))
    cos = np.sum(e_p * e_q, axis=1) / (np.linalg.norm(e_p, axis=1) * np.linalg.norm(e_q, axis=1))
    return (1 + cos) / 2 * np.exp(-w_c * jsd)


def test_semantic_score_matches_a_float64_reference():
    rng = np.random.default_rng(2)
    p, q = rng.dirichlet(np.full(20, 0.3), 400), rng.dirichlet(np.full(20, 0.3), 400)
    p[:50] = q[:50]  # identical predictions: JSD 0
    p[50:60], q[50:60] = np.eye(20)[:10], np.eye(20)[10:20]  # confident and disjoint: JSD log 2, w_c 0
    e_p, e_q = rng.normal(size=(400, 64)), rng.normal(size=(400, 64))
    e_q[:50] = 3 * e_p[:50]
    expected = semantic_reference(p, q, e_p, e_q)
    as_tensor = [torch.from_numpy(a).float() for a in (p, q, e_p, e_q)]
    np.testing.assert_allclose(semantic_score(*as_tensor).numpy(), expected, atol=2e-6)
    np.testing.assert_allclose(semantic_score(*as_tensor[:2]).numpy(), semantic_reference(p, q, e_p, e_p), atol=2e-6)
    jsd = jensen_shannon(*as_tensor[:2]).numpy()
    assert np.abs(jsd[:50]).max() < 1e-6 and np.allclose(jsd[50:60], np.log(2), atol=1e-6)
    assert np.allclose(expected[:50], 1.0)


# ---------------------------------------------------------------------------------------------------------------
# AR and AR_gt by hand


def hand_example() -> tuple[torch.Tensor, torch.Tensor, PairCues]:
    """Targets are the unit vectors e_0..e_4, so a source's feature-space order is the order of its entries."""
    features_src = F.normalize(torch.tensor([[5.0, 4, 3, 2, 1], [1, 2, 3, 4, 5], [3, 5, 1, 4, 2]]), dim=1)
    features_tgt = torch.eye(5)
    cues = PairCues(
        source=CloudCues(saliency=torch.ones(3), probabilities=None, embeddings=None),
        target=CloudCues(saliency=torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5]), probabilities=None, embeddings=None),
    )
    return features_src, features_tgt, cues


def test_average_rank_of_a_hand_example():
    features_src, features_tgt, cues = hand_example()
    # K = 3 lists: [t0 t1 t2] -> t2 (rank 3); [t4 t3 t2] -> t4 (rank 1); [t1 t3 t0] -> t3 (rank 2)
    matches = reselect(features_src, features_tgt, cues, DcrmConfig(k_candidates=3))
    assert matches.src_rows.tolist() == [0, 1, 2] and matches.tgt_rows.tolist() == [2, 4, 3]
    assert matches.ranks.tolist() == [3, 1, 2] and matches.average_rank == pytest.approx(2.0)
    assert matches.candidates.tolist() == [[0, 1, 2], [4, 3, 2], [1, 3, 0]]
    np.testing.assert_allclose(matches.scores.numpy(), [0.3, 0.5, 0.4])
    # the threshold is on the feature cosine of the chosen pair: 3, 5 and 4 over sqrt(55)
    kept = reselect(features_src, features_tgt, cues, DcrmConfig(k_candidates=3, similarity_threshold=0.5))
    assert kept.src_rows.tolist() == [1, 2] and kept.average_rank == pytest.approx(1.5) and kept.num_queries == 3


def test_feature_weight_moves_reselection_from_c_to_the_feature_nearest_neighbour():
    features_src, features_tgt, cues = hand_example()
    # source 0: cosines (5, 4, 3) / sqrt(55) and c (0.1, 0.2, 0.3) on [t0 t1 t2]: log c + lambda s ranks t2 first
    # for lambda < 3.0, t1 for 3.0 < lambda < 5.1, t0 above; source 2 keeps t3 (c 0.4) until lambda = 5.1
    picks = {w: reselect(features_src, features_tgt, cues, DcrmConfig(k_candidates=3, feature_weight=w))
             for w in (0.0, 1e-6, 3.5, 100.0)}  # fmt: skip
    paper = reselect(features_src, features_tgt, cues, DcrmConfig(k_candidates=3))
    for w in (0.0, 1e-6):
        assert torch.equal(picks[w].tgt_rows, paper.tgt_rows) and torch.equal(picks[w].scores, paper.scores)
    assert picks[3.5].tgt_rows.tolist() == [1, 4, 3] and picks[3.5].ranks.tolist() == [2, 1, 2]
    assert picks[100.0].tgt_rows.tolist() == [0, 4, 1] and bool((picks[100.0].ranks == 1).all())
    np.testing.assert_allclose(picks[100.0].scores.numpy(), [0.1, 0.5, 0.2])  # the stored score stays c


def test_average_rank_gt_of_a_hand_example():
    features_src, features_tgt, cues = hand_example()
    matches = reselect(features_src, features_tgt, cues, DcrmConfig(k_candidates=3))
    positions_tgt = torch.tensor([[10.0 * j, 0.0, 0.0] for j in range(5)])
    # true targets: source 0 -> t1 (rank 2 in its list), source 1 -> none, source 2 -> t3 (rank 2, chosen)
    true_in_tgt = np.array([[10.0, 0, 0], [100.0, 0, 0], [30.0, 0, 0]])
    T_target_source = np.eye(4)
    T_target_source[:3, :3] = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    T_target_source[:3, 3] = [1.0, 2.0, 3.0]
    positions_src = torch.from_numpy(transform_points(invert(T_target_source), true_in_tgt)).float()
    assert average_rank_gt(matches, positions_src, positions_tgt, T_target_source) == pytest.approx(2.0)
    assert inlier_ratio(matches, positions_src, positions_tgt, T_target_source) == pytest.approx(1 / 3)


# ---------------------------------------------------------------------------------------------------------------
# reselection on a real synthetic pair


def test_without_cues_dcrm_is_the_feature_nearest_neighbour(small_archive):
    source, target, T_target_source = load_pair(small_archive)
    pair = build_pair(source, target, OracleSegmenter())
    pair = clustered_features(pair, T_target_source, saliency_sorted(pair, 0), seed=0)
    result = dcrm(pair, DcrmConfig(use_geometric=False, use_semantic=False))
    nearest = (pair.source.features @ pair.target.features.T).argmax(dim=1)
    assert torch.equal(result.forward.tgt_rows, nearest) and bool((result.forward.ranks == 1).all())
    assert result.average_rank == 1.0 and bool((result.forward.candidate_scores == 1).all())


def test_feature_weight_zero_is_the_papers_rule_and_a_large_one_the_feature_nn(small_archive):
    source, target, T_target_source = load_pair(small_archive)
    pair = build_pair(source, target, OracleSegmenter())
    pair = clustered_features(pair, T_target_source, saliency_sorted(pair, 0), seed=0)
    paper = dcrm(pair, DcrmConfig())
    assert float(paper.average_rank) > 1.5  # the cues do reselect on this pair
    zero = dcrm(pair, DcrmConfig(feature_weight=0.0))
    assert torch.equal(zero.forward.tgt_rows, paper.forward.tgt_rows)
    assert torch.equal(zero.backward.tgt_rows, paper.backward.tgt_rows)
    large = dcrm(pair, DcrmConfig(feature_weight=1e6)).forward
    positive = large.candidate_scores[:, 0] > 0
    assert bool(positive.float().mean() > 0.9) and float(large.ranks.double().mean()) < 1.01
    # where c of the nearest neighbour is not 0, the pick is as similar as it (the clusters hold exact ties)
    nearest = (pair.source.features[large.src_rows] * pair.target.features[large.candidates[:, 0]]).sum(dim=1)
    torch.testing.assert_close(large.similarities[positive], nearest[positive], atol=1e-4, rtol=0)


def test_reselection_gains_more_with_the_oracle_than_with_a_degraded_one(small_archive):
    source, target, T_target_source = load_pair(small_archive)
    oracle = OracleSegmenter()
    config = DcrmConfig()
    plain = DcrmConfig(use_geometric=False, use_semantic=False)
    gains = {}
    for name, (src, tgt) in {
        "oracle": (source, target),
        "degraded": (degraded(source, 0.5, 1), degraded(target, 0.5, 2)),
    }.items():
        pair = build_pair(src, tgt, oracle)
        pair = clustered_features(pair, T_target_source, saliency_sorted(pair, 0), seed=0)
        _, has_match = true_matches(pair, T_target_source)
        # the construction: true matches inside the top-5 nearly always, first about 1 time in 5
        result = dcrm(pair, plain)
        ranks = average_rank_gt(result.forward, pair.source.positions, pair.target.positions, T_target_source, VOXEL_M)
        assert has_match.mean() > 0.5 and 2.5 < ranks < 3.5
        nn_ratio = forward_inlier_ratio(pair, plain, T_target_source)
        gains[name] = forward_inlier_ratio(pair, config, T_target_source) - nn_ratio
    # measured: NN 0.20, oracle +0.22, half the labels random +0.07 (all labels random: +0.01)
    assert gains["oracle"] > gains["degraded"] + 0.05 and gains["degraded"] > 0.03, gains


def test_the_geometric_cue_alone_picks_salient_matches(small_archive):
    source, target, T_target_source = load_pair(small_archive)
    pair = build_pair(source, target, None)
    # clusters of random target voxels; the sources that sit on edges and corners gain from s_geo
    order = np.random.default_rng(3).permutation(pair.target.num_voxels)
    pair = clustered_features(pair, T_target_source, order, seed=1)
    result_nn = dcrm(pair, DcrmConfig(use_geometric=False, use_semantic=False))
    result_geo = dcrm(pair, DcrmConfig(use_semantic=False))
    rho = geometric_saliency(pair.source.positions, 48)
    salient = torch.nonzero(rho > torch.quantile(rho, 0.7)).flatten()
    ratios = []
    for result in (result_nn, result_geo):
        forward = result.forward
        hits = _chosen_hits(forward, pair, T_target_source)
        ratios.append(float(hits[salient].double().mean()))
    # measured on the 30 % most salient sources: 0.17 -> 0.49
    assert ratios[1] > ratios[0] + 0.15, ratios
    # with semantics absent, the semantic switch changes nothing
    assert torch.equal(dcrm(pair, DcrmConfig()).forward.tgt_rows, result_geo.forward.tgt_rows)


def _chosen_hits(matches, pair: PairInput, T_target_source: np.ndarray) -> torch.Tensor:
    moved = transform_points(T_target_source, pair.source.positions[matches.src_rows].numpy().astype(np.float64))
    chosen = pair.target.positions[matches.tgt_rows].numpy()
    return torch.from_numpy(np.linalg.norm(chosen - moved, axis=1) <= VOXEL_M)


def test_both_directions_cues_reuse_and_proposals(small_archive):
    source, target, T_target_source = load_pair(small_archive)
    pair = build_pair(source, target, OracleSegmenter())
    pair = clustered_features(pair, T_target_source, saliency_sorted(pair, 0), seed=0)
    config = DcrmConfig()
    cues = pair_cues(pair, config)
    result = candidate_sets(pair.source.features, pair.target.features, cues, config)
    assert result.forward.num_queries == pair.source.num_voxels
    assert result.backward.num_queries == pair.target.num_voxels
    assert bool((result.backward.tgt_rows < pair.source.num_voxels).all())
    # the backward direction is the forward one on the swapped pair
    swapped = dcrm(PairInput(pair.target, pair.source), config)
    assert torch.equal(swapped.forward.tgt_rows, result.backward.tgt_rows)
    # both directions come from one pass over the similarities: the matches of two separate searches
    separate = (
        reselect(pair.source.features, pair.target.features, cues, config),
        reselect(pair.target.features, pair.source.features, cues.reversed(), config),
    )
    for got, expected in zip((result.forward, result.backward), separate, strict=True):
        assert got.num_queries == expected.num_queries
        for name in MATCH_FIELDS:
            assert torch.equal(getattr(got, name), getattr(expected, name)), name
    # pair_score reproduces the candidate scores, and AR pools both directions
    rows = result.forward.src_rows.repeat_interleave(5)
    np.testing.assert_allclose(
        cues.score(rows, result.forward.candidates.reshape(-1)).numpy(),
        result.forward.candidate_scores.reshape(-1).numpy(),
        rtol=1e-5,
    )
    pooled = torch.cat([result.forward.ranks, result.backward.ranks]).double().mean()
    assert result.average_rank == pytest.approx(float(pooled))
    src, tgt, score = result.proposals()
    keys = set(zip(src.tolist(), tgt.tolist(), strict=True))
    expected = set(zip(result.forward.src_rows.tolist(), result.forward.tgt_rows.tolist(), strict=True)) | set(
        zip(result.backward.tgt_rows.tolist(), result.backward.src_rows.tolist(), strict=True)
    )
    assert keys == expected and len(src) == len(expected)
    np.testing.assert_allclose(score.numpy(), cues.score(src, tgt).numpy(), rtol=1e-5)


def test_completing_a_sampled_pass_equals_the_pass_over_every_voxel(small_archive):
    """SATR's final pass reuses its last sampled E-step: searching only the other rows and merging gives exactly
    the matches of the pass over every voxel, with feature_weight's criterion and a threshold that drops rows."""
    source, target, T_target_source = load_pair(small_archive)
    pair = build_pair(source, target, OracleSegmenter())
    pair = clustered_features(pair, T_target_source, saliency_sorted(pair, 0), seed=0)
    generator = torch.Generator().manual_seed(4)
    rows = tuple(
        torch.sort(torch.randperm(n, generator=generator)[: n // 3]).values
        for n in (pair.source.num_voxels, pair.target.num_voxels)
    )
    for config in (DcrmConfig(), DcrmConfig(feature_weight=2.0, similarity_threshold=0.6)):
        cues = pair_cues(pair, config)
        features = (pair.source.features, pair.target.features)
        full = candidate_sets(*features, cues, config)
        sampled = candidate_sets(*features, cues, config, rows)
        completed = candidate_sets(*features, cues, config, rows, known=sampled)
        for got, expected in ((completed.forward, full.forward), (completed.backward, full.backward)):
            assert got.num_queries == expected.num_queries
            for name in MATCH_FIELDS:
                assert torch.equal(getattr(got, name), getattr(expected, name)), name
        assert completed.average_rank == full.average_rank
        if config.similarity_threshold > 0:  # the threshold dropped query rows on both sides of the split
            assert full.forward.num_matches < pair.source.num_voxels


@pytest.mark.slow
def test_reselection_gains_more_with_oracle_labels_than_with_the_built_in_unets(small_archive, tmp_path):
    from pipeline.segmentation.unet import TrainConfig, UNetConfig, load_unet_segmenter, scan_keys, train_unet
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    # the tiny UNet of tests/pipeline/segmentation, trained on 4 scans of another street (another world seed)
    synthesize(
        tmp_path,
        SynthConfig(seed=8, layouts=("kitti",), sequences=(SynthSequence(name="00", split="train", frames=4),)),
    )
    archive = open_archive("kitti", tmp_path / "kitti")
    checkpoint = tmp_path / "tiny.pt"
    unet_config = UNetConfig(voxel_size=0.4, encoder_channels=(8, 16, 24, 32), decoder_channels=(16, 16, 24))
    train = TrainConfig(epochs=8, batch_size=2, learning_rate=0.02, lr_decay=1.0, weight_scans=4)
    train_unet(archive, scan_keys(archive, ["00"], max_scans=4), unet_config, train, checkpoint)
    unet = load_unet_segmenter(checkpoint)
    oracle = OracleSegmenter()
    source, target, T_target_source = load_pair(small_archive)

    def unet_labels(scan: Scan) -> SegmenterOutput:
        """The UNet's predicted classes in the oracle's encoding: only the label quality differs."""
        return one_hot_output(unet(scan).semantickitti_ids(), oracle.embedding_table, oracle.logit_scale)

    plain = DcrmConfig(use_geometric=False, use_semantic=False)
    gains = {}
    for name, segmenter in {"oracle": oracle, "unet labels": unet_labels, "unet": unet}.items():
        pair = PairInput(make_cloud(source, None, segmenter(source)), make_cloud(target, None, segmenter(target)))
        pair = clustered_features(pair, T_target_source, saliency_sorted(pair, 0), seed=0)
        gains[name] = forward_inlier_ratio(pair, DcrmConfig(), T_target_source) - forward_inlier_ratio(
            pair, plain, T_target_source
        )
    # measured: oracle +0.22, the UNet's labels (77 % right) +0.12, the UNet's soft outputs +0.25: its
    # probabilities and embeddings vary within a class, and the clusters here mix same-class places, which the
    # class-constant oracle cannot tell apart
    assert gains["oracle"] > gains["unet labels"] + 0.03 and gains["unet labels"] > 0.0, gains
    assert gains["unet"] > 0.1, gains
