"""SATR: the zero-initialised identity, the stop-gradient split, the losses against hand formulas, the EM loop
lowering AR on a noisy teacher and leaving a good one alone, determinism and the ablation switches."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pipeline.labeler.dcrm import (
    DcrmConfig,
    DcrmMatches,
    average_rank_gt,
    candidate_sets,
    dcrm,
    inlier_ratio,
    pair_cues,
)
from pipeline.labeler.inputs import PairInput
from pipeline.labeler.satr import (
    REFINE_CHUNK_ROWS,
    SatrConfig,
    build_module,
    em,
    num_parameters,
    reconstruction_loss,
    refine_batch,
    rerank_terms,
    volume_regulariser,
)
from pipeline.labeler.satr.batch import stack
from pipeline.labeler.satr.em import training_subset
from pipeline.labeler.satr.losses import satr_loss, step_rows
from pipeline.rows import take_rows
from pipeline.segmentation.oracle import OracleSegmenter
from pipeline.sparse import CoordinateManager
from tests.pipeline.labeler.helpers import (
    MATCH_FIELDS,
    VOXEL_M,
    build_pair,
    clustered_features,
    load_pair,
    saliency_sorted,
    true_matches,
    with_features,
)

# s_sem only: on these synthetic clusters s_geo is a tie-break among same-class candidates by tiny saliency
# differences, which no per-point adapter can learn (with both cues SATR still lifts AR_gt, see below)
SEMANTIC_DCRM = DcrmConfig(use_geometric=False)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def scans(small_archive):
    return load_pair(small_archive)


@pytest.fixture(scope="module")
def noisy_pair(scans) -> PairInput:
    """True match inside the top-5 at a random place; oracle semantics carry the class."""
    source, target, T_target_source = scans
    pair = build_pair(source, target, OracleSegmenter())
    return clustered_features(pair, T_target_source, saliency_sorted(pair, 0), seed=0)


@pytest.fixture(scope="module")
def good_pair(scans) -> PairInput:
    """A discriminative teacher: every target voxel has its own code, the source carries its match's code."""
    source, target, T_target_source = scans
    pair = build_pair(source, target, OracleSegmenter())
    rng = np.random.default_rng(5)
    codes = rng.standard_normal((pair.target.num_voxels, 32))
    match, has_match = true_matches(pair, T_target_source)
    features_src = np.where(
        has_match[:, None],
        codes[match] + 0.05 * rng.standard_normal((len(match), 32)),
        rng.standard_normal((len(match), 32)),
    )
    return PairInput(with_features(pair.source, features_src), with_features(pair.target, codes))


def stacked_inputs(pair: PairInput) -> tuple[torch.Tensor, torch.Tensor, CoordinateManager]:
    assert pair.source.sem_embeddings is not None
    return pair.source.features, pair.source.sem_embeddings, CoordinateManager(pair.source.voxel_coords)


# ---------------------------------------------------------------------------------------------------------------
# the module


def test_parameter_count_is_about_0_07_m_at_the_paper_widths():
    module = build_module(32, 512, SatrConfig(), torch.Generator().manual_seed(0))
    assert num_parameters(module) == pytest.approx(70_000, rel=0.05)
    without_phi_g = build_module(32, 512, SatrConfig(use_residual_extractor=False), torch.Generator().manual_seed(0))
    assert num_parameters(without_phi_g) == 32 * 128 + 128 + 128 * 32 + 32


def test_the_first_pass_returns_the_teacher_features_exactly(noisy_pair):
    features_geo, features_sem, manager = stacked_inputs(noisy_pair)
    module = build_module(32, features_sem.shape[1], SatrConfig(), torch.Generator().manual_seed(0))
    output = module(features_geo, features_sem, manager)
    assert torch.equal(output.refined, features_geo)
    assert output.reconstruction is not None and output.reconstruction.shape == features_sem.shape


def test_stop_gradients_split_the_losses_between_phi_g_and_the_refiner(noisy_pair):
    features_geo, features_sem, manager = stacked_inputs(noisy_pair)
    module = build_module(32, features_sem.shape[1], SatrConfig(), torch.Generator().manual_seed(0))
    with torch.no_grad():
        module.alpha.fill_(0.5)  # an open gate, so that both paths carry gradient
        module.omega_out.weight.normal_(0, 0.1)
    extractor = [module.w_sem, module.w_geo, module.f_psi, module.w_out, module.f_phi]
    refiner = [module.omega_hidden, module.omega_out]

    def grads(loss: torch.Tensor) -> tuple[float, float, float]:
        module.zero_grad(set_to_none=False)
        for p in module.parameters():
            p.grad = torch.zeros_like(p)
        loss.backward()
        norm = lambda parts: sum(float(p.grad.abs().sum()) for m in parts for p in m.parameters())  # noqa: E731
        return norm(extractor), norm(refiner), float(module.alpha.grad.abs())

    output = module(features_geo, features_sem, manager)
    assert output.reconstruction is not None
    extractor_grad, refiner_grad, alpha_grad = grads(reconstruction_loss(features_sem, output.reconstruction))
    assert extractor_grad > 0 and refiner_grad == 0 and alpha_grad == 0
    output = module(features_geo, features_sem, manager)
    extractor_grad, refiner_grad, alpha_grad = grads(
        output.refined.square().sum(1).sqrt().mean() + output.refined[:, 0].mean()
    )
    assert extractor_grad == 0 and refiner_grad > 0 and alpha_grad > 0


# ---------------------------------------------------------------------------------------------------------------
# the losses


def test_rerank_loss_is_the_paper_formula():
    rng = np.random.default_rng(0)
    src = F.normalize(torch.randn(6, 8, generator=torch.Generator().manual_seed(1)), dim=1)
    tgt = F.normalize(torch.randn(10, 8, generator=torch.Generator().manual_seed(2)), dim=1)
    candidates = torch.from_numpy(np.stack([rng.choice(10, 4, replace=False) for _ in range(6)]))
    ranks = torch.from_numpy(rng.integers(1, 5, 6))
    matches = DcrmMatches(
        src_rows=torch.arange(6),
        tgt_rows=candidates.gather(1, (ranks - 1)[:, None])[:, 0],
        ranks=ranks,
        scores=torch.ones(6),
        similarities=torch.ones(6),
        candidates=candidates,
        candidate_scores=torch.ones(6, 4),
        num_queries=6,
    )
    tau = 0.7
    expected = 0.0
    for i in range(6):
        s = (src[i] @ tgt[candidates[i]].T).double().numpy()
        j = int(ranks[i]) - 1
        expected += math.log(1 + sum(math.exp((s[k] - s[j]) / tau) for k in range(4) if k != j)) / 6
    assert float(rerank_direction(src, tgt, matches, tau)) == pytest.approx(expected, rel=1e-5)


def rerank_direction(refined_src, refined_tgt, matches: DcrmMatches, tau: float) -> torch.Tensor:
    """L_rerank of one direction: the mean of its terms."""
    anchors, candidates = take_rows(refined_src, matches.src_rows), take_rows(refined_tgt, matches.candidates)
    return rerank_terms(anchors, candidates, matches.ranks - 1, tau).mean()


def test_the_batch_loss_is_every_pairs_losses_taken_one_by_one(noisy_pair, good_pair):
    """The M-step gathers every pair's L_rerank terms at once; its loss and gradients are those of the paper's
    sum, pair by pair and direction by direction, on the refined features of every voxel."""
    config = SatrConfig(training_queries=0, reconstruction_sample=0)  # every pair of C_hat: sizes differ
    batch = [noisy_pair, good_pair]
    stacked = stack(batch, needs_semantics=True)
    stacked = replace(stacked, features_geo=stacked.features_geo.double(), features_sem=stacked.features_sem.double())
    generator = torch.Generator().manual_seed(0)
    module = build_module(32, stacked.d_sem, config, generator).double()
    with torch.no_grad():  # an adapter some steps into training
        module.alpha.fill_(0.3)
        module.omega_out.weight.normal_(0, 0.1, generator=generator)
    with torch.no_grad():
        h_g = module.residual(stacked.features_geo, stacked.features_sem, stacked.manager)
    results = [
        training_subset(candidate_sets(p.source.features, p.target.features, pair_cues(p, SEMANTIC_DCRM),
                                       SEMANTIC_DCRM), config.training_queries, generator)
        for p in batch
    ]  # fmt: skip
    step = step_rows(module, stacked, results, h_g, None, config)

    def gradients(loss: torch.Tensor) -> list[torch.Tensor]:
        return list(torch.autograd.grad(loss, list(module.parameters()), allow_unused=True, materialize_grads=True))

    batched = satr_loss(module, stacked, step, config, generator)
    unit = F.normalize(module.refine(stacked.features_geo, h_g), dim=1)  # every voxel, by autograd
    h_now = module.residual(stacked.features_geo, stacked.features_sem, stacked.manager)
    reconstructed = module.reconstruct(stacked.features_geo, h_now)
    reference = unit.new_zeros(())
    for index, result in enumerate(results):
        clouds = [slice(stacked.offsets[2 * index + side], stacked.offsets[2 * index + side + 1]) for side in (0, 1)]
        unit_src, unit_tgt = unit[clouds[0]], unit[clouds[1]]
        reference = reference + rerank_direction(unit_src, unit_tgt, result.forward, config.tau)
        reference = reference + rerank_direction(unit_tgt, unit_src, result.backward, config.tau)
        read = [  # the voxels of each cloud that the losses read: its queries and the other direction's candidates
            torch.unique(torch.cat([queries.src_rows, other.candidates.flatten()]))
            for queries, other in ((result.forward, result.backward), (result.backward, result.forward))
        ]
        for cloud_unit, rows in zip((unit_src, unit_tgt), read, strict=True):
            reference = reference + volume_regulariser(cloud_unit[rows], config.gamma, config.eps)
        for cloud in clouds:
            reference = reference + reconstruction_loss(stacked.features_sem[cloud], reconstructed[cloud])
    reference = reference / len(batch)
    assert float(batched.detach()) == pytest.approx(float(reference.detach()), rel=1e-12)
    for got, expected in zip(gradients(batched), gradients(reference), strict=True):
        torch.testing.assert_close(got, expected, rtol=1e-9, atol=1e-12)


def test_volume_regulariser_is_the_paper_formula():
    features = F.normalize(torch.randn(200, 16, generator=torch.Generator().manual_seed(3)), dim=1)
    x = features.double().numpy()
    covariance = np.cov(x.T, bias=True)
    expected = -0.001 / 2 * np.linalg.slogdet(np.eye(16) + covariance / 0.1**2)[1]
    assert float(volume_regulariser(features, 0.001, 0.1)) == pytest.approx(expected, rel=1e-4)
    # more spread -> lower (better) R: the regulariser rewards volume
    collapsed = F.normalize(features + 5 * torch.ones(16), dim=1)
    assert float(volume_regulariser(features, 0.001, 0.1)) < float(volume_regulariser(collapsed, 0.001, 0.1))


# ---------------------------------------------------------------------------------------------------------------
# the EM loop


def test_satr_lowers_ar_on_a_noisy_teacher_with_informative_semantics(noisy_pair, scans):
    T_target_source = scans[2]
    result = refine_batch([noisy_pair], SatrConfig(), SEMANTIC_DCRM, torch.Generator().manual_seed(0))
    (pair_result,) = result.pairs
    before = dcrm(noisy_pair, SEMANTIC_DCRM)
    # the E-steps query every voxel of these small clouds (query_sample is larger), so AR before is the teacher's
    assert pair_result.ar_before == pytest.approx(before.average_rank) == pytest.approx(result.ar_history[0])
    assert pair_result.ar_after == pytest.approx(result.ar_history[-1])
    positions = (noisy_pair.source.positions, noisy_pair.target.positions)
    ratio_before = inlier_ratio(before.forward, *positions, T_target_source, VOXEL_M)
    ratio_after = inlier_ratio(pair_result.dcrm.forward, *positions, T_target_source, VOXEL_M)
    rank_gt_before = average_rank_gt(before.forward, *positions, T_target_source, VOXEL_M)
    rank_gt_after = average_rank_gt(pair_result.dcrm.forward, *positions, T_target_source, VOXEL_M)
    # measured: AR 1.65 -> 1.02, inlier ratio 0.42 -> 0.58, AR_gt 2.91 -> 1.64 in 4 iterations
    assert pair_result.ar_after < pair_result.ar_before - 0.3
    assert ratio_after > ratio_before + 0.08 and rank_gt_after < rank_gt_before - 0.8
    assert 1 <= result.iterations <= 5 and len(result.ar_history) == result.iterations + 1
    assert result.seconds("satr_m_step") > 0 and result.seconds("satr_e_step") > 0
    norms = pair_result.features_src.norm(dim=1)
    assert torch.allclose(norms, torch.ones_like(norms), atol=1e-5)


def test_satr_with_both_cues_moves_true_matches_up_the_candidate_lists(noisy_pair, scans):
    T_target_source = scans[2]
    # three iterations whatever the AR change: under OneCycle's warm-up the first M-step moves AR by a few
    # thousandths or a few tenths depending on the seed, so the stop rule alone may end the loop there
    config = SatrConfig(max_iterations=3, ar_tolerance=0.0)
    (pair_result,) = refine_batch([noisy_pair], config, DcrmConfig(), torch.Generator().manual_seed(0)).pairs
    positions = (noisy_pair.source.positions, noisy_pair.target.positions)
    before = average_rank_gt(dcrm(noisy_pair, DcrmConfig()).forward, *positions, T_target_source, VOXEL_M)
    after = average_rank_gt(pair_result.dcrm.forward, *positions, T_target_source, VOXEL_M)
    assert after < before - 0.8, (before, after)  # measured 2.91 -> 1.6


def test_satr_leaves_a_good_teacher_nearly_alone(good_pair):
    result = refine_batch([good_pair], SatrConfig(), SEMANTIC_DCRM, torch.Generator().manual_seed(0))
    (pair_result,) = result.pairs
    # measured: AR 1.164 -> 1.159 after one iteration, refined features at cosine 0.998 to the teacher's
    assert pair_result.ar_before < 1.25 and pair_result.ar_after < pair_result.ar_before + 0.02
    cosine = (pair_result.features_src * good_pair.source.features).sum(dim=1)
    assert float(cosine.mean()) > 0.98


def test_two_calls_with_the_same_seed_agree_and_another_seed_differs(noisy_pair):
    config = SatrConfig(max_iterations=2, steps_per_iteration=3)
    runs = [refine_batch([noisy_pair], config, SEMANTIC_DCRM, torch.Generator().manual_seed(s)) for s in (4, 4, 5)]
    first, again, other = (run.pairs[0] for run in runs)
    assert torch.equal(first.features_src, again.features_src) and torch.equal(first.features_tgt, again.features_tgt)
    assert torch.equal(first.dcrm.forward.tgt_rows, again.dcrm.forward.tgt_rows)
    assert runs[0].losses == runs[1].losses and runs[0].ar_history == runs[1].ar_history
    assert not torch.equal(first.features_src, other.features_src)


def test_two_calls_agree_on_two_torch_threads(noisy_pair):
    """The losses' row gathers backpropagate in a fixed order (``pipeline.rows``): with x[index], whose gradient
    sums a repeated row in a varying order on more than one thread, the same call gave other EM iterations."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        config = SatrConfig(max_iterations=2, steps_per_iteration=3)
        runs = [
            refine_batch([noisy_pair] * 2, config, DcrmConfig(), torch.Generator().manual_seed(4)) for _ in range(3)
        ]
    finally:
        torch.set_num_threads(threads)
    first = runs[0]
    for again in runs[1:]:
        assert again.losses == first.losses and again.ar_history == first.ar_history
        for mine, theirs in zip(first.pairs, again.pairs, strict=True):
            assert torch.equal(mine.features_src, theirs.features_src)
            assert torch.equal(mine.dcrm.forward.tgt_rows, theirs.dcrm.forward.tgt_rows)


def test_disabled_satr_is_dcrm_on_the_teacher(noisy_pair):
    result = refine_batch([noisy_pair], SatrConfig(enabled=False), DcrmConfig(), torch.Generator().manual_seed(0))
    (pair_result,) = result.pairs
    assert result.iterations == 0 and result.num_parameters == 0 and result.losses == ()
    assert pair_result.ar_after == pair_result.ar_before == dcrm(noisy_pair, DcrmConfig()).average_rank
    assert pair_result.features_src is noisy_pair.source.features


def test_every_ablation_switch_runs_and_changes_the_result(noisy_pair):
    quick = SatrConfig(max_iterations=2, steps_per_iteration=4, ar_tolerance=0.0)
    variants = {
        "full": quick,
        "w/o Phi_g": quick.model_copy(update={"use_residual_extractor": False}),
        "w/o R": quick.model_copy(update={"use_volume_regulariser": False}),
        "L_reg": quick.model_copy(update={"loss": "reg"}),
    }
    results = {
        name: refine_batch([noisy_pair], config, SEMANTIC_DCRM, torch.Generator().manual_seed(0))
        for name, config in variants.items()
    }
    full = results["full"].pairs[0].features_src
    for name, result in results.items():
        assert result.iterations == 2 and all(math.isfinite(loss) for loss in result.losses), name
        if name != "full":
            assert not torch.equal(result.pairs[0].features_src, full), name
    assert results["w/o Phi_g"].num_parameters < results["full"].num_parameters
    assert results["full"].losses != results["w/o R"].losses


def test_a_batch_of_pairs_shares_one_adapter(noisy_pair, good_pair):
    config = SatrConfig(max_iterations=1, steps_per_iteration=2)
    result = refine_batch([noisy_pair, good_pair], config, SEMANTIC_DCRM, torch.Generator().manual_seed(0))
    assert len(result.pairs) == 2 and result.iterations == 1
    for pair, pair_result in zip((noisy_pair, good_pair), result.pairs, strict=True):
        assert pair_result.features_src.shape == pair.source.features.shape
        assert pair_result.features_tgt.shape == pair.target.features.shape
        assert int(pair_result.dcrm.forward.tgt_rows.max()) < pair.target.num_voxels


def test_the_residual_extractor_needs_semantics(scans):
    source, target, T_target_source = scans
    bare = build_pair(source, target, None)
    pair = clustered_features(bare, T_target_source, saliency_sorted(bare, 0), seed=0)
    with pytest.raises(ValueError, match="use_residual_extractor=False"):
        refine_batch([pair], SatrConfig(), DcrmConfig(), torch.Generator().manual_seed(0))
    result = refine_batch(
        [pair],
        SatrConfig(use_residual_extractor=False, max_iterations=1),
        DcrmConfig(),
        torch.Generator().manual_seed(0),
    )
    assert result.iterations == 1


def test_with_the_samples_off_every_e_step_queries_every_voxel(noisy_pair):
    config = SatrConfig(
        max_iterations=2, steps_per_iteration=3, query_sample=0, training_queries=0, reconstruction_sample=0
    )
    result = refine_batch([noisy_pair], config, SEMANTIC_DCRM, torch.Generator().manual_seed(0))
    (pair_result,) = result.pairs
    assert pair_result.ar_before == result.ar_history[0] == dcrm(noisy_pair, SEMANTIC_DCRM).average_rank
    assert pair_result.ar_after == result.ar_history[-1]
    assert result.seconds("dcrm") >= 0 and pair_result.dcrm.forward.num_queries == noisy_pair.source.num_voxels


def test_sampled_e_and_m_steps_lower_ar_like_the_full_ones(noisy_pair):
    full = SatrConfig(max_iterations=3, query_sample=0, training_queries=0, reconstruction_sample=0)
    sampled = SatrConfig(max_iterations=3, query_sample=1000, training_queries=300, reconstruction_sample=100)
    runs = {
        name: refine_batch([noisy_pair], config, SEMANTIC_DCRM, torch.Generator().manual_seed(0))
        for name, config in (("full", full), ("sampled", sampled))
    }
    for name, run in runs.items():
        (pair_result,) = run.pairs
        assert pair_result.ar_after < pair_result.ar_before - 0.3, name
        assert pair_result.dcrm.forward.num_queries == noisy_pair.source.num_voxels, name  # the final pass
    assert runs["sampled"].pairs[0].ar_before == runs["sampled"].ar_history[0]
    assert abs(runs["full"].pairs[0].ar_after - runs["sampled"].pairs[0].ar_after) < 0.2


def test_after_the_last_m_step_allowed_the_e_step_is_the_final_pass(noisy_pair, monkeypatch):
    """The loop ends after its last M-step whatever AR does, so that E-step's DCRM queries every voxel and is the
    final pass (nothing is completed after it): C_tilde is DCRM over every voxel of the final features, and the
    stop rule's last AR is still the sampled queries'."""
    calls = []
    dcrm_all, candidate_sets_of = em.dcrm_all, em.candidate_sets

    def recording(features, cues, config, queries):
        calls.append(list(queries))
        return dcrm_all(features, cues, config, queries)

    def never_completing(*args, known=None):
        if known is not None:
            pytest.fail("completed a pass over every voxel")
        return candidate_sets_of(*args)

    monkeypatch.setattr(em, "dcrm_all", recording)
    monkeypatch.setattr(em, "candidate_sets", never_completing)
    config = SatrConfig(max_iterations=2, steps_per_iteration=3, ar_tolerance=0.0, query_sample=1000,
                        training_queries=300, reconstruction_sample=100)  # fmt: skip
    result = refine_batch([noisy_pair], config, SEMANTIC_DCRM, torch.Generator().manual_seed(0))
    assert result.iterations == 2 and not result.converged
    [sample] = calls[0]  # E-step 0 on the teacher: the sampled queries
    assert sample is not None and calls[-1] == [None] and len(calls) == 3
    [pair_result] = result.pairs
    features, cues = (pair_result.features_src, pair_result.features_tgt), pair_cues(noisy_pair, SEMANTIC_DCRM)
    full = candidate_sets(*features, cues, SEMANTIC_DCRM)
    for got, expected in ((pair_result.dcrm.forward, full.forward), (pair_result.dcrm.backward, full.backward)):
        for name in MATCH_FIELDS:
            assert torch.equal(getattr(got, name), getattr(expected, name)), name
    assert pair_result.ar_after == full.average_rank
    sampled = candidate_sets(*features, cues, SEMANTIC_DCRM, sample)
    assert result.ar_history[-1] == sampled.average_rank != full.average_rank
    assert result.seconds("dcrm") > 0


@pytest.mark.parametrize("train_mode", [False, True])
def test_phi_g_on_some_rows_equals_phi_g_everywhere_on_those_rows(noisy_pair, train_mode):
    features_geo, features_sem, manager = stacked_inputs(noisy_pair)
    module = build_module(32, features_sem.shape[1], SatrConfig(), torch.Generator().manual_seed(0)).double()
    geo, sem = features_geo.double(), features_sem.double()
    with torch.no_grad():  # a trained-looking block: non-trivial BatchNorm statistics
        for norm in (module.f_psi.norm1.norm, module.f_psi.norm2.norm):
            norm.running_mean.uniform_(-0.5, 0.5)
            norm.running_var.uniform_(0.5, 2.0)
    module.train(train_mode)
    everywhere = module.residual(geo, sem, manager)
    # BatchNorm takes batch statistics in training mode, so there the rows must be every voxel
    count = len(geo) if train_mode else len(geo) // 7
    rows = torch.sort(torch.randperm(len(geo), generator=torch.Generator().manual_seed(2))[:count]).values
    restricted = module.residual(geo, sem, manager, rows)
    torch.testing.assert_close(restricted, everywhere[rows], rtol=1e-10, atol=1e-10)
    # the gradient of L_rec on those rows reaches Phi_g's parameters as through the full block
    grads = [
        torch.autograd.grad(module.reconstruct(geo[rows], h).square().sum(), module.f_psi.conv1.weight)[0]
        for h in (restricted, module.residual(geo, sem, manager)[rows])
    ]
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-9, atol=1e-9)


def test_the_chunked_unit_refiner_gives_autograd_values_and_gradients_through_refine():
    generator = torch.Generator().manual_seed(4)
    module = build_module(32, 16, SatrConfig(), generator)
    with torch.no_grad():  # a trained-looking refiner: alpha and f_omega's last layer away from their zero init
        module.alpha.fill_(0.4)
        module.omega_out.weight.normal_(0, 0.1, generator=generator)
    rows = 2 * REFINE_CHUNK_ROWS + 37  # two full chunks and a short one
    features_geo = F.normalize(torch.randn(rows, 32, generator=generator, dtype=torch.float64), dim=1)
    h_g = torch.randn(rows, 32, generator=generator, dtype=torch.float64)
    weights = torch.randn(rows, 32, generator=generator, dtype=torch.float64)  # a loss that weighs every entry
    module = module.double()
    for residual in (h_g, None):
        inputs = features_geo.clone().requires_grad_()
        results = []
        for unit in (module.refine_unit(inputs, residual), F.normalize(module.refine(inputs, residual))):
            loss = (unit * weights).sum() + unit[:, 0].square().sum()
            grads = torch.autograd.grad(loss, [inputs, *module.parameters()], allow_unused=True, materialize_grads=True)
            results.append((unit.detach(), *grads))
        for got, expected in zip(*results, strict=True):
            torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-12)
    assert float(results[0][1].abs().sum()) > 0  # the refiner's rows get a gradient (alpha's path is h_g's)
