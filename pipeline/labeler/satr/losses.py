"""SATR's losses (paper eqs. rerank, explore, recon_loss, full_loss), all on unit refined features: s is the
cosine, as the paper says. ``satr_loss`` assembles L_SATR of a batch from what an M-step fixed (``StepRows``)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from pipeline.fcgf import HardestContrastiveConfig
from pipeline.labeler.dcrm import DcrmResult
from pipeline.labeler.satr.adapter import SatrModule
from pipeline.labeler.satr.batch import StackedBatch, cloud_sizes, directions
from pipeline.labeler.satr.config import SatrConfig
from pipeline.rows import take_rows
from pipeline.sparse import CoordinateManager, RowMaps


def rerank_terms(anchors: torch.Tensor, candidates: torch.Tensor, selected: torch.Tensor, tau: float) -> torch.Tensor:
    """The terms of L_rerank (eq. rerank), whose mean over C_hat is one direction's loss: log(1 + sum_{k != j}
    exp((s_k - s_j) / tau)) for each query of C_hat.

    anchors (S, d) the queries' unit features, candidates (S, K, d) those of their candidate sets, selected (S,)
    int64 the place j of each query's match in its list -> (S,). The sum includes k = j as exp(0) = 1, so a term
    is logsumexp_k(s_k / tau) - s_j / tau.
    """
    # a broadcast product, not einsum: einsum's backward would be a bmm of (d, 1) x (1, K) blocks
    similarity = (candidates * anchors[:, None, :]).sum(dim=2) / tau  # (S, K)
    return torch.logsumexp(similarity, dim=1) - similarity.gather(1, selected[:, None])[:, 0]


def volume_regulariser(refined: torch.Tensor, gamma: float, eps: float) -> torch.Tensor:
    """R = -gamma/2 logdet(I + Gamma / eps^2) (eq. explore), Gamma (d, d) the covariance of the cloud's unit
    refined features (M, d) (centred, divided by M)."""
    centred = refined - refined.mean(dim=0, keepdim=True)
    covariance = centred.T @ centred / max(len(refined), 1)
    identity = torch.eye(covariance.shape[0], dtype=covariance.dtype, device=covariance.device)
    return -gamma / 2 * torch.logdet(identity + covariance / eps**2)


def reconstruction_loss(features_sem: torch.Tensor, reconstruction: torch.Tensor) -> torch.Tensor:
    """L_rec of one cloud (eq. recon_loss): ||F_sem - f_phi(...)||^2, the squared norm summed over channels and
    averaged over voxels (ours: the paper's norm does not say how it is normalised)."""
    return (features_sem - reconstruction).square().sum(dim=1).mean()


def pseudo_contrastive_loss(
    refined_src: torch.Tensor,
    refined_tgt: torch.Tensor,
    positions_src: torch.Tensor,
    positions_tgt: torch.Tensor,
    pairs: torch.Tensor,
    config: HardestContrastiveConfig,
    generator: torch.Generator,
) -> torch.Tensor:
    """The 'L_reg' ablation: FCGF's hardest-contrastive loss with the pairs of C_hat as positives.

    pairs (P, 2) int64 (source row, target row). FCGF masks the negatives of an anchor by distance to the anchor
    mapped into the other frame, which needs the pose; with pseudo-labels only, the anchor's match stands in for
    it: a source anchor's negatives are the pool voxels of the target farther than ``positive_radius_m`` from its
    match, and likewise the other way. Positive: mean relu(||f_p - f_q||^2 - m_pos); negative: the mean over both
    directions of mean relu(m_neg - d_min)^2, as ``pipeline.fcgf.hardest_contrastive_loss``.
    """
    if not len(pairs):
        return (refined_src.sum() + refined_tgt.sum()) * 0.0
    device = refined_src.device
    pairs = pairs[torch.randperm(len(pairs), generator=generator)[: config.num_positive_pairs].to(device)]
    pool_src = torch.randperm(len(refined_src), generator=generator)[: config.pool_size].to(device)
    pool_tgt = torch.randperm(len(refined_tgt), generator=generator)[: config.pool_size].to(device)
    rows_src, rows_tgt = pairs[:, 0], pairs[:, 1]
    f_src, f_tgt = take_rows(refined_src, rows_src), take_rows(refined_tgt, rows_tgt)
    positive = F.relu((f_src - f_tgt).square().sum(dim=1) - config.positive_margin).mean()
    # a source anchor against the target pool, masked around its match; then the other way
    negative_src = _hardest_negative(
        f_src, refined_tgt[pool_tgt], positions_tgt[rows_tgt], positions_tgt[pool_tgt], config
    )
    negative_tgt = _hardest_negative(
        f_tgt, refined_src[pool_src], positions_src[rows_src], positions_src[pool_src], config
    )
    return positive + (negative_src + negative_tgt) / 2


def _hardest_negative(
    anchors: torch.Tensor,
    pool: torch.Tensor,
    match_positions: torch.Tensor,
    pool_positions: torch.Tensor,
    config: HardestContrastiveConfig,
) -> torch.Tensor:
    squared = anchors.square().sum(1)[:, None] + pool.square().sum(1)[None, :] - 2 * anchors @ pool.T
    distances = torch.sqrt(squared.clamp_min(0) + 1e-7)  # (S, Q), finite gradient at 0 as FCGF's pdist
    near = torch.cdist(match_positions.double(), pool_positions.double()) <= config.positive_radius_m
    hardest = distances.masked_fill(near, float("inf")).min(dim=1).values
    valid = torch.isfinite(hardest)
    if not bool(valid.any()):
        return anchors.sum() * 0.0
    return F.relu(config.negative_margin - hardest[valid]).square().mean()


# ---------------------------------------------------------------------------------------------------------------
# L_SATR of a batch


@dataclass(frozen=True, eq=False)
class StepRows:
    """What the losses of one M-step read, fixed for its SGD steps (C_hat and the samples are drawn per M-step)."""

    results: Sequence[DcrmResult]  # the training subsets of C_hat, one per pair, in the rows of each cloud
    rows: torch.Tensor  # (R,) ascending stacked rows the refiner runs on
    refiner_inputs: tuple[torch.Tensor, torch.Tensor | None]  # F_geo (R, d_geo) and the E-step's h_g at ``rows``
    rerank: tuple[RerankTerms, ...]  # ('rerank') every pair's and direction's terms, one entry per list length K
    # per cloud, how many of ``rows`` lie in it (ascending rows: contiguous parts, cut by ``split``, whose backward
    # is one concatenation where indexing each part would fill and add a gradient of every row once per part)
    cloud_sizes: tuple[int, ...]
    reconstruction_sizes: tuple[int, ...]  # per cloud, how many of the L_rec rows lie in it
    # F_geo (S, d_geo) and F_sem (S, d_sem) at the L_rec rows; None without the residual extractor
    reconstruction_inputs: tuple[torch.Tensor, torch.Tensor] | None
    reconstruction_block: BlockRows | None  # f_psi restricted to the L_rec rows; None: L_rec on every voxel


@dataclass(frozen=True, eq=False)
class RerankTerms:
    """The L_rerank terms of every pair and direction of an M-step whose candidate lists have one length K, in the
    rows of the step's refiner rows, so that one gather serves the whole batch (and its backward is one scatter)."""

    anchors: torch.Tensor  # (S,) int64 the queries of C_hat
    candidates: torch.Tensor  # (S, K) int64 their candidate sets
    selected: torch.Tensor  # (S,) int64 0..K-1, the place of each query's match in its list
    weights: torch.Tensor  # (S,) 1 / |C_hat| of the term's direction: the weighted sum is the sum of directions' means


@dataclass(frozen=True, eq=False)
class BlockRows:
    """Phi_g's sparse block restricted to rows: its kernel maps and its inputs at the maps' input rows."""

    manager: CoordinateManager
    rows: torch.Tensor  # (S,) ascending stacked output rows
    maps: RowMaps  # ``BasicBlockBN.row_maps`` at ``rows``
    inputs_sem: torch.Tensor  # (S_in, d_sem) F_sem at maps[0]
    inputs_geo: torch.Tensor  # (S_in, d_geo) F_geo at maps[0]


def step_rows(
    module: SatrModule,
    stacked: StackedBatch,
    results: Sequence[DcrmResult],
    h_g: torch.Tensor | None,
    reconstruction_rows: torch.Tensor | None,
    config: SatrConfig,
) -> StepRows:
    """The M-step's rows and everything the losses read at them that its SGD steps do not change, taken once."""
    rows = _rows_read(stacked, results, config)
    lookup = torch.full((stacked.num_voxels,), -1, dtype=torch.int64, device=rows.device)
    lookup[rows] = torch.arange(len(rows), device=rows.device)
    rerank = _rerank_terms(stacked, results, lookup) if config.loss == "rerank" else ()
    sampled = reconstruction_rows
    if sampled is None:
        sampled = torch.arange(stacked.num_voxels, device=rows.device)
    reconstruction_inputs = block = None
    if module.has_residual and stacked.features_sem is not None and stacked.manager is not None:
        reconstruction_inputs = (stacked.features_geo[sampled], stacked.features_sem[sampled])
        if reconstruction_rows is not None:
            maps = module.f_psi.row_maps(stacked.manager, reconstruction_rows)
            block = BlockRows(stacked.manager, reconstruction_rows, maps, stacked.features_sem[maps[0]],
                               stacked.features_geo[maps[0]])  # fmt: skip
    refiner_inputs = (stacked.features_geo[rows], None if h_g is None else h_g[rows])
    return StepRows(
        results, rows, refiner_inputs, rerank, cloud_sizes(rows, stacked), cloud_sizes(sampled, stacked),
        reconstruction_inputs, block,
    )  # fmt: skip


def _rerank_terms(
    stacked: StackedBatch, results: Sequence[DcrmResult], lookup: torch.Tensor
) -> tuple[RerankTerms, ...]:
    """Both directions of C_hat of every pair as L_rerank terms; ``lookup`` (N,) maps stacked rows to the refiner's
    rows. Grouped by candidate-list length K (one group unless a cloud has fewer than K voxels)."""
    groups: dict[int, list[tuple[torch.Tensor, ...]]] = {}
    for matches, first_query, first_candidate in directions(stacked, results):
        if not matches.num_matches:
            continue
        weights = stacked.features_geo.new_full((matches.num_matches,), 1 / matches.num_matches)
        rows = (lookup[matches.src_rows + first_query], lookup[matches.candidates + first_candidate])
        groups.setdefault(matches.candidates.shape[1], []).append((*rows, matches.ranks - 1, weights))
    return tuple(RerankTerms(*(torch.cat(column) for column in zip(*group, strict=True))) for group in groups.values())


def satr_loss(
    module: SatrModule,
    stacked: StackedBatch,
    step: StepRows,
    config: SatrConfig,
    generator: torch.Generator,
) -> torch.Tensor:
    """L_SATR (eq. full_loss) of the batch: the mean over pairs of R_P + R_Q + L_rerank + L_rec.

    The refiner runs on the rows the losses read (``step.rows``): the queries of C_hat and their candidate sets
    (every voxel for the 'reg' loss, which samples its own pool); R_P and R_Q are the volume of those rows of each
    cloud; L_rec on the rows of ``step.reconstruction_block`` (every voxel without one). The refiner reads the
    E-step's h_g.
    """
    unit = module.refine_unit(*step.refiner_inputs)
    clouds = unit.split(step.cloud_sizes)
    total = unit.new_zeros(())
    for terms in step.rerank:  # L_rerank of every pair and direction
        anchors, candidates = take_rows(unit, terms.anchors), take_rows(unit, terms.candidates)
        total = total + (rerank_terms(anchors, candidates, terms.selected, config.tau) * terms.weights).sum()
    for index, result in enumerate(step.results):
        if config.loss == "reg":
            unit_src, unit_tgt = clouds[2 * index], clouds[2 * index + 1]  # every voxel
            pairs = torch.cat(
                [
                    torch.stack([result.forward.src_rows, result.forward.tgt_rows], dim=1),
                    torch.stack([result.backward.tgt_rows, result.backward.src_rows], dim=1),
                ]
            )
            positions_src, positions_tgt = stacked.positions[2 * index], stacked.positions[2 * index + 1]
            total = total + pseudo_contrastive_loss(
                unit_src, unit_tgt, positions_src, positions_tgt, pairs, config.contrastive, generator
            )
        if config.use_volume_regulariser:
            for cloud in (2 * index, 2 * index + 1):
                total = total + volume_regulariser(clouds[cloud], config.gamma, config.eps)
    if step.reconstruction_inputs is not None:
        # L_rec^P + L_rec^Q of every pair on the sampled rows; the division below makes it a mean over pairs
        sampled_geo, sampled_sem = step.reconstruction_inputs
        block = step.reconstruction_block
        if block is None:
            h_sample = module.residual(stacked.features_geo, stacked.features_sem, stacked.manager)
        else:
            h_sample = module.residual_rows(block.inputs_sem, block.inputs_geo, block.manager, block.rows, block.maps)
        reconstructed = module.reconstruct(sampled_geo, h_sample)
        sizes = step.reconstruction_sizes
        per_cloud = zip(sampled_sem.split(sizes), reconstructed.split(sizes), strict=True)
        total = total + torch.stack([reconstruction_loss(sem, rec) for sem, rec in per_cloud]).sum()
    return total / len(step.results)


def _rows_read(stacked: StackedBatch, results: Sequence[DcrmResult], config: SatrConfig) -> torch.Tensor:
    """Stacked rows (R,) ascending that the refiner losses read: queries and candidates of C_hat of both
    directions of every pair ('reg': every voxel)."""
    if config.loss != "rerank":
        return torch.arange(stacked.num_voxels, device=stacked.features_geo.device)
    parts = []
    for matches, first_query, first_candidate in directions(stacked, results):
        parts += [matches.src_rows + first_query, matches.candidates.reshape(-1) + first_candidate]
    return torch.unique(torch.cat(parts))
