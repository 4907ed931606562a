"""SATR, semantic-aware teacher refining (SGLM stage 1; paper eqs. high, recon_loss, low, rerank, explore,
full_loss and Algorithm 1; METHOD.md "SGLM stage 1: SATR").

A small adapter (about 0.07 M parameters at d_geo 32, d_sem 512) is built fresh for every batch of pairs,
trained on that batch alone in an EM loop around DCRM, used, and thrown away:

- E-step: DCRM on the current refined features (module frozen, no gradient) gives C_hat and its candidate sets.
- M-step: a few SGD steps on L_SATR = R_P + R_Q + L_rerank + L_rec with C_hat held fixed.
- Stop when the batch's AR changes by less than ``ar_tolerance`` or after ``max_iterations`` M-steps; a final
  DCRM pass over every voxel on the final features gives the proposals C_tilde.

The cost follows what the losses use: the E-steps inside the loop query a fixed random sample of voxels per
direction (``query_sample``; candidates are still searched among every voxel), each M-step trains L_rerank on a
random part of that C_hat (``training_queries``) with the refiner evaluated on those queries and their candidate
sets only, and L_rec on a sample of voxels per cloud (``reconstruction_sample``), with Phi_g's sparse block
computed only where those rows need it. With the three set to 0 every voxel is used.

Choices the paper leaves open are fields of ``SatrConfig`` or are stated in the docstrings below.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from torch import nn
from torch.autograd.function import once_differentiable

from pipeline.fcgf import BasicBlockBN, HardestContrastiveConfig
from pipeline.labeler.dcrm import (
    DcrmConfig,
    DcrmMatches,
    DcrmResult,
    PairCues,
    average_rank,
    complete_dcrm,
    pair_cues,
    run_dcrm,
)
from pipeline.labeler.inputs import CloudInput, PairInput
from pipeline.rows import take_rows
from pipeline.sparse import CoordinateManager, RowMaps, SparseTensor


class SatrConfig(BaseModel):
    """SATR settings: tau, gamma, lr, the iteration limit and the AR tolerance from the paper's supplement; eps,
    the widths, the steps per M-step and the optimiser details are ours."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    enabled: bool = Field(True, description="off: DCRM on the teacher's features, 0 iterations ('w/o SATR')")
    use_residual_extractor: bool = Field(
        True, description="Phi_g and L_rec; off: h_g = 0, the refiner sees F_geo only ('SATR w/o Phi_g')"
    )
    use_volume_regulariser: bool = Field(True, description="R_P + R_Q in the loss; off: 'SATR w/o R'")
    loss: Literal["rerank", "reg"] = Field(
        "rerank",
        description="'rerank': L_rerank on the candidate sets; 'reg': FCGF's hardest-contrastive loss on the pairs "
        "of C_hat instead ('L_rerank replaced by L_reg')",
    )
    tau: float = Field(0.7, gt=0, description="temperature of L_rerank")
    gamma: float = Field(0.001, ge=0, description="weight of the volume regulariser R")
    eps: float = Field(
        0.1,
        gt=0,
        description="epsilon of R = -gamma/2 logdet(I + Gamma / eps^2) (ours; the paper gives none). 0.1 is the "
        "eps^2 = 0.01 of MCR^2's public code; on unit features Gamma's eigenvalues are ~1/d, so Gamma / eps^2 ~ 3",
    )
    lr: float = Field(0.1, gt=0, description="peak SGD learning rate of the OneCycle schedule")
    momentum: float = Field(0.9, ge=0, lt=1, description="SGD momentum (ours; FCGF's 0.9), cycled by OneCycle")
    steps_per_iteration: int = Field(10, ge=1, description="SGD steps per M-step (ours)")
    max_iterations: int = Field(5, ge=1, description="most M-steps (EM iterations) per batch")
    ar_tolerance: float = Field(0.005, ge=0, description="stop when the batch AR changes by less than this")
    query_sample: int = Field(
        4096,
        ge=0,
        description="query voxels per direction and pair of the E-steps inside the loop: drawn once per batch, so "
        "successive ARs compare the same voxels (AR before SATR is theirs); large enough that the AR change of "
        "the stop rule is not sampling noise. The final pass, which gives C_tilde, queries every voxel. 0: every "
        "voxel in every E-step (ours)",
    )
    training_queries: int = Field(
        1024,
        ge=0,
        description="pairs of C_hat per direction and pair that an M-step trains on, redrawn every M-step from "
        "the E-step's C_hat; the refiner runs on them and their candidate sets only. 0: all of C_hat (ours)",
    )
    reconstruction_sample: int = Field(
        512,
        ge=0,
        description="voxels per cloud on which L_rec is taken, redrawn every M-step; Phi_g's block runs only "
        "where they need it. 0: every voxel (ours)",
    )
    residual_channels: int = Field(24, ge=1, description="width of Phi_g's shared latent space and ResBlock (ours)")
    refiner_hidden: int = Field(128, ge=1, description="hidden width of f_omega's two-layer MLP (ours)")
    bn_momentum: float = Field(0.05, gt=0, le=1, description="BatchNorm momentum of the ResBlock (FCGF's)")
    contrastive: HardestContrastiveConfig = Field(
        default_factory=HardestContrastiveConfig, description="settings of the 'reg' loss"
    )


# ---------------------------------------------------------------------------------------------------------------
# the adapter


@dataclass(frozen=True, eq=False)
class SatrOutput:
    """The adapter's outputs on the voxels of all clouds of a batch, stacked."""

    refined: torch.Tensor  # (N, d_geo) F_geo_refined = h_r + f_omega(h_r), not re-normalised (eq. low)
    reconstruction: torch.Tensor | None  # (N, d_sem) f_phi(F_geo + sg(tanh(alpha)) h_g); None without Phi_g


class SatrModule(nn.Module):
    """Residual extractor Phi_g (eq. high), reconstruction head f_phi (eq. recon_loss), refiner Phi_r (eq. low).

    h_g = f_psi(F_sem W_sem - F_geo W_geo) W_out, f_psi one FCGF BasicBlock (two k3 sparse convs + BN, identity
    residual) on the voxel grid; h_r = F_geo + tanh(alpha) sg(h_g); F_refined = h_r + f_omega(h_r), f_omega =
    Linear-ReLU-Linear. alpha and f_omega's last layer start at zero, so the first pass returns F_geo exactly.
    The stop-gradients make L_rec train Phi_g and f_phi only, and the refiner losses train alpha and f_omega only.
    W_sem, W_geo, W_out have no bias (the paper writes them as matrices); f_phi is an affine map d_geo -> d_sem.
    """

    def __init__(self, d_geo: int, d_sem: int | None, config: SatrConfig) -> None:
        super().__init__()
        self.d_geo = d_geo
        self.has_residual = config.use_residual_extractor
        if self.has_residual:
            if d_sem is None:
                raise ValueError("the residual extractor needs F_sem (d_sem); set use_residual_extractor=False")
            width = config.residual_channels
            self.w_sem = nn.Linear(d_sem, width, bias=False)
            self.w_geo = nn.Linear(d_geo, width, bias=False)
            self.f_psi = BasicBlockBN(width, config.bn_momentum)
            self.w_out = nn.Linear(width, d_geo, bias=False)
            self.f_phi = nn.Linear(d_geo, d_sem)
            self.alpha = nn.Parameter(torch.zeros(()))
        self.omega_hidden = nn.Linear(d_geo, config.refiner_hidden)
        self.omega_out = nn.Linear(config.refiner_hidden, d_geo)
        with torch.no_grad():  # zero-init: the first pass is the identity
            self.omega_out.weight.zero_()
            self.omega_out.bias.zero_()

    def forward(
        self, features_geo: torch.Tensor, features_sem: torch.Tensor | None, manager: CoordinateManager | None
    ) -> SatrOutput:
        """features_geo (N, d_geo), features_sem (N, d_sem) on the voxels of ``manager.coords(1)`` (N, 4)."""
        h_g = self.residual(features_geo, features_sem, manager) if self.has_residual else None
        reconstruction = None if h_g is None else self.reconstruct(features_geo, h_g)
        return SatrOutput(refined=self.refine(features_geo, h_g), reconstruction=reconstruction)

    def residual(
        self,
        features_geo: torch.Tensor,
        features_sem: torch.Tensor | None,
        manager: CoordinateManager | None,
        rows: torch.Tensor | None = None,
        maps: RowMaps | None = None,
    ) -> torch.Tensor:
        """h_g (eq. high) at the voxels ``rows`` (R,) int64, default every voxel: (R, d_geo).

        features_geo (N, d_geo), features_sem (N, d_sem) on the voxels of ``manager.coords(1)``; with ``rows`` the
        shared latent space and f_psi are computed only where those rows need them (``BasicBlockBN.forward_rows``;
        ``maps``: its restricted kernel maps at ``rows``, when they are reused).
        """
        if features_sem is None or manager is None:
            raise ValueError("the residual extractor needs features_sem and the voxel coordinates")
        if rows is None:
            return self.w_out(self.f_psi(SparseTensor(self.latent(features_sem, features_geo), 1, manager)).features)
        maps = maps or self.f_psi.row_maps(manager, rows)
        return self.residual_rows(features_sem[maps[0]], features_geo[maps[0]], manager, rows, maps)

    def residual_rows(
        self,
        inputs_sem: torch.Tensor,
        inputs_geo: torch.Tensor,
        manager: CoordinateManager,
        rows: torch.Tensor,
        maps: RowMaps,
    ) -> torch.Tensor:
        """h_g (R, d_geo) at the voxels ``rows``, from F_sem (S, d_sem) and F_geo (S, d_geo) already taken at the
        block's input rows ``maps[0]`` (S,) (an M-step takes them once for all its SGD steps)."""
        return self.w_out(self.f_psi.forward_rows(lambda _: self.latent(inputs_sem, inputs_geo), manager, rows, maps))

    def latent(self, features_sem: torch.Tensor, features_geo: torch.Tensor) -> torch.Tensor:
        """The shared latent space F_sem W_sem - F_geo W_geo, row by row: (S, width)."""
        return self.w_sem(features_sem) - self.w_geo(features_geo)

    def refine(self, features_geo: torch.Tensor, h_g: torch.Tensor | None) -> torch.Tensor:
        """F_refined = h_r + f_omega(h_r), h_r = F_geo + tanh(alpha) sg(h_g) (eq. low), row by row (R, d_geo)."""
        refined_input = self.refiner_input(features_geo, h_g)
        return refined_input + self.omega_out(torch.relu(self.omega_hidden(refined_input)))

    def refine_unit(self, features_geo: torch.Tensor, h_g: torch.Tensor | None) -> torch.Tensor:
        """F_refined L2-normalised, (R, d_geo): what DCRM and the losses read. The values and gradients of
        ``F.normalize(self.refine(...))``, computed REFINE_CHUNK_ROWS rows at a time (``_UnitRefine``)."""
        hidden, out = self.omega_hidden, self.omega_out
        return _UnitRefine.apply(
            self.refiner_input(features_geo, h_g), hidden.weight, hidden.bias, out.weight, out.bias
        )

    def refiner_input(self, features_geo: torch.Tensor, h_g: torch.Tensor | None) -> torch.Tensor:
        """h_r = F_geo + tanh(alpha) sg(h_g), F_geo itself without the residual extractor: (R, d_geo)."""
        return features_geo if h_g is None else features_geo + torch.tanh(self.alpha) * h_g.detach()

    def reconstruct(self, features_geo: torch.Tensor, h_g: torch.Tensor) -> torch.Tensor:
        """f_phi(F_geo + sg(tanh(alpha)) h_g) (eq. recon_loss), row by row: (R, d_sem)."""
        return self.f_phi(features_geo + torch.tanh(self.alpha).detach() * h_g)


REFINE_CHUNK_ROWS = 8192  # the refiner's (rows, refiner_hidden) activations stay in cache: 2.4x faster at 108k rows
NORM_EPS = 1e-12  # F.normalize's


class _UnitRefine(torch.autograd.Function):
    """normalize(h_r + W_2 relu(W_1 h_r + b_1) + b_2) of rows h_r (R, d), REFINE_CHUNK_ROWS rows at a time.

    The backward recomputes each chunk's hidden activations instead of keeping all of them, so that a chunk's
    (rows, hidden) block is still in cache when it is used: forward and backward together take 55 ms against
    120 ms of autograd through ``SatrModule.refine`` and F.normalize at 75k rows (an M-step's; 2 threads), with
    the same values.
    """

    @staticmethod
    def forward(
        ctx: Any, rows: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor, b2: torch.Tensor
    ) -> torch.Tensor:
        unit, norms = torch.empty_like(rows), rows.new_empty(len(rows))
        for chunk in _chunks(len(rows)):
            hidden = torch.addmm(b1, rows[chunk], w1.T).clamp_min_(0)
            refined = torch.addmm(b2, hidden, w2.T).add_(rows[chunk])
            norms[chunk] = torch.linalg.vector_norm(refined, dim=1)
            torch.div(refined, norms[chunk].clamp_min(NORM_EPS)[:, None], out=unit[chunk])
        ctx.save_for_backward(rows, w1, b1, w2, unit, norms)
        return unit

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_unit: torch.Tensor) -> tuple[torch.Tensor, ...]:
        rows, w1, b1, w2, unit, norms = ctx.saved_tensors
        grad_unit = grad_unit.contiguous()
        grad_rows = torch.empty_like(rows)
        grad_w1, grad_b1, grad_w2 = torch.zeros_like(w1), torch.zeros_like(b1), torch.zeros_like(w2)
        grad_b2 = rows.new_zeros(w2.shape[0])
        for chunk in _chunks(len(rows)):
            x, g, y, norm = rows[chunk], grad_unit[chunk], unit[chunk], norms[chunk]
            before_relu = torch.addmm(b1, x, w1.T)
            # through the normalisation: (g - y <y, g>) / |z|; where |z| was clamped to eps, g / eps
            radial = (y * g).sum(dim=1, keepdim=True) * (norm > NORM_EPS)[:, None]
            grad_refined = (g - y * radial) / norm.clamp_min(NORM_EPS)[:, None]
            grad_w2.addmm_(grad_refined.T, before_relu.clamp_min(0))
            grad_b2 += grad_refined.sum(dim=0)
            grad_hidden = torch.ops.aten.threshold_backward(grad_refined @ w2, before_relu, 0)  # relu's
            grad_w1.addmm_(grad_hidden.T, x)
            grad_b1 += grad_hidden.sum(dim=0)
            torch.addmm(grad_refined, grad_hidden, w1, out=grad_rows[chunk])  # the identity path plus f_omega's
        return grad_rows, grad_w1, grad_b1, grad_w2, grad_b2


def _chunks(num_rows: int) -> list[slice]:
    return [slice(first, first + REFINE_CHUNK_ROWS) for first in range(0, num_rows, REFINE_CHUNK_ROWS)]


def num_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def build_module(d_geo: int, d_sem: int | None, config: SatrConfig, generator: torch.Generator) -> SatrModule:
    """A freshly initialised adapter on the CPU: PyTorch's default initialisation drawn from a seed taken from
    ``generator``, with the global RNG left as it was (so equal generators give equal modules)."""
    seed = int(torch.randint(0, 2**62, (1,), generator=generator))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return SatrModule(d_geo, d_sem, config)


# ---------------------------------------------------------------------------------------------------------------
# losses (all on unit refined features: s is the cosine, as the paper says)


def rerank_terms(anchors: torch.Tensor, candidates: torch.Tensor, selected: torch.Tensor, tau: float) -> torch.Tensor:
    """The terms of L_rerank (eq. rerank), whose mean over C_hat is one direction's loss: log(1 + sum_{k != j}
    exp((s_k - s_j) / tau)) for each query of C_hat.

    anchors (S, d) the queries' unit features, candidates (S, K, d) those of their candidate sets, selected (S,)
    int64 the place j of each query's match in its list -> (S,). The sum includes k = j as exp(0) = 1, so a term
    is logsumexp_k(s_k / tau) - s_j / tau.
    """
    # a broadcast product, not einsum: einsum's backward is a bmm of (d, 1) x (1, K) blocks, 1.5x slower here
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
# the batch-specific EM optimisation (Algorithm 1)


@dataclass(frozen=True, eq=False)
class SatrPairResult:
    """One pair after SATR."""

    features_src: torch.Tensor  # (M, d_geo) refined source features, L2-normalised
    features_tgt: torch.Tensor  # (N, d_geo) refined target features, L2-normalised
    dcrm: DcrmResult  # the final DCRM pass on the refined features: the proposals C_tilde
    ar_before: float  # AR of DCRM on the teacher's features
    ar_after: float  # AR of the final pass (== ar_before when SATR is off)


@dataclass(frozen=True, eq=False)
class SatrResult:
    """A batch after SATR; the adapter itself is not kept."""

    pairs: tuple[SatrPairResult, ...]
    iterations: int  # M-steps run (0 when SATR is off)
    converged: bool  # the AR change fell under ar_tolerance before max_iterations
    ar_history: tuple[float, ...]  # the batch AR at every E-step, teacher first
    losses: tuple[float, ...]  # L_SATR at the last SGD step of every M-step
    timings: tuple[tuple[str, float], ...]  # ("satr_e_step" | "satr_m_step", seconds) in the order they ran
    num_parameters: int  # trainable parameters of the adapter (0 when SATR is off)

    def seconds(self, stage: str) -> float:
        return sum(s for name, s in self.timings if name == stage)


def refine_batch(
    batch: Sequence[PairInput],
    config: SatrConfig,
    dcrm_config: DcrmConfig,
    generator: torch.Generator,
    cues: Sequence[PairCues] | None = None,
) -> SatrResult:
    """Algorithm 1 on a batch of pairs: one fresh adapter, trained jointly on every pair, then discarded.

    ``generator`` (a CPU torch.Generator) seeds the adapter, the voxel samples and the 'reg' loss's sampling: equal
    generator states give equal results. ``cues`` (one per pair, from ``dcrm.pair_cues``) avoid recomputing
    saliency. Choices: the first E-step runs on the teacher's features themselves (the zero-initialised adapter
    returns them exactly); refined features are L2-normalised before DCRM, the losses and the result, since the
    paper's s is a cosine and the teacher's FCGF features are unit vectors; the loss of a batch is the mean over
    its pairs of R_P + R_Q + L_rerank(P->Q) + L_rerank(Q->P) + L_rec^P + L_rec^Q; within an M-step the refiner
    reads h_g as the E-step computed it (the paper's stop-gradients make the two modules' updates an alternating
    optimisation, "each loss updates one module while treating the other as fixed"), while L_rec trains Phi_g at
    its current parameters; the BatchNorm of f_psi uses the statistics of the voxels it is run on (every voxel of
    the batch in the E-steps); one OneCycle schedule spans max_iterations x steps_per_iteration SGD steps (an
    early stop leaves it unfinished).

    Timings: "satr_e_step" and "satr_m_step" for the loop (the first E-step on the teacher included), "dcrm" for
    the pass over every voxel that gives C_tilde (the only pass when SATR is off).
    """
    if not batch:
        return SatrResult((), 0, True, (), (), (), 0)
    pair_cue_list = list(cues) if cues is not None else [pair_cues(pair, dcrm_config) for pair in batch]
    if len(pair_cue_list) != len(batch):
        raise ValueError(f"cues must hold one entry per pair ({len(batch)}), got {len(pair_cue_list)}")
    timings: list[tuple[str, float]] = []
    teacher = [(pair.source.features, pair.target.features) for pair in batch]
    if not config.enabled:
        start = time.perf_counter()
        results = _dcrm_all(teacher, pair_cue_list, dcrm_config, [None] * len(batch))
        timings.append(("dcrm", time.perf_counter() - start))
        pairs = tuple(
            SatrPairResult(features_src, features_tgt, result, result.average_rank, result.average_rank)
            for (features_src, features_tgt), result in zip(teacher, results, strict=True)
        )
        return SatrResult(pairs, 0, False, (_batch_rank(results),), (), tuple(timings), 0)

    stacked = _stack(batch, config.use_residual_extractor)
    module = build_module(stacked.d_geo, stacked.d_sem, config, generator).to(stacked.features_geo.device)
    module.train()  # batch statistics in f_psi's BatchNorm, in the E-steps too
    optimiser = torch.optim.SGD(module.parameters(), lr=config.lr, momentum=config.momentum)
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimiser, max_lr=config.lr, total_steps=config.max_iterations * config.steps_per_iteration
    )
    queries = [_query_sample(pair, config.query_sample, generator) for pair in batch]

    # E-step 0 on the teacher's features, and h_g of the fresh adapter for the first M-step's refiner
    start = time.perf_counter()
    with torch.no_grad():
        h_g = _residual_everywhere(module, stacked)
    results = _dcrm_all(teacher, pair_cue_list, dcrm_config, queries)
    timings.append(("satr_e_step", time.perf_counter() - start))
    ar_before = [result.average_rank for result in results]
    history = [_batch_rank(results)]
    refined = teacher
    losses: list[float] = []
    iterations, converged, last = 0, False, False
    while iterations < config.max_iterations:
        # M-step: C_hat and the candidate sets fixed
        start = time.perf_counter()
        reconstruction_rows = _reconstruction_sample(stacked, config.reconstruction_sample, generator)
        training = [_training_subset(result, config.training_queries, generator) for result in results]
        step = _step_rows(module, stacked, training, h_g, reconstruction_rows, config)
        for _ in range(config.steps_per_iteration):
            optimiser.zero_grad(set_to_none=True)
            loss = _satr_loss(module, stacked, step, config, generator)
            loss.backward()
            optimiser.step()
            schedule.step()
        losses.append(float(loss.detach()))
        iterations += 1
        timings.append(("satr_m_step", time.perf_counter() - start))
        # E-step: the refined features of every voxel, the adapter frozen, then DCRM on the sampled queries. After
        # the last M-step allowed the loop ends whatever AR does, so that E-step's DCRM is the final pass over every
        # voxel, and the stop rule's AR is taken on the sampled queries of it
        last = iterations == config.max_iterations
        start = time.perf_counter()
        with torch.no_grad():
            h_g = _residual_everywhere(module, stacked)
            refined = _split(module.refine_unit(stacked.features_geo, h_g), stacked)
        if last:
            timings.append(("satr_e_step", time.perf_counter() - start))
            start = time.perf_counter()
            results = _dcrm_all(refined, pair_cue_list, dcrm_config, [None] * len(batch))
            timings.append(("dcrm", time.perf_counter() - start))
            history.append(
                _batch_rank([r if q is None else r.of_queries(q) for r, q in zip(results, queries, strict=True)])
            )
        else:
            results = _dcrm_all(refined, pair_cue_list, dcrm_config, queries)
            timings.append(("satr_e_step", time.perf_counter() - start))
            history.append(_batch_rank(results))
        if _settled(history[-2], history[-1], config.ar_tolerance):
            converged = True
            break
    if not last:
        # the final pass over every voxel gives C_tilde: the last E-step ran on these features, so only the voxels
        # it did not query are searched (pairs whose E-steps queried every voxel keep theirs)
        start = time.perf_counter()
        results = [
            result if rows is None else complete_dcrm(features_src, features_tgt, cue, dcrm_config, result, rows)
            for (features_src, features_tgt), cue, rows, result in zip(
                refined, pair_cue_list, queries, results, strict=True
            )
        ]
        timings.append(("dcrm", time.perf_counter() - start))
    pairs = tuple(
        SatrPairResult(features_src, features_tgt, result, ar, result.average_rank)
        for (features_src, features_tgt), result, ar in zip(refined, results, ar_before, strict=True)
    )
    return SatrResult(
        pairs, iterations, converged, tuple(history), tuple(losses), tuple(timings), num_parameters(module)
    )


QueryRows = tuple[torch.Tensor, torch.Tensor] | None  # a pair's sampled query rows (source, target); None: all


def _query_sample(pair: PairInput, size: int, generator: torch.Generator) -> QueryRows:
    """``size`` random voxel rows of each cloud, ascending; None when ``size`` is 0 or covers both clouds."""
    counts = (pair.source.num_voxels, pair.target.num_voxels)
    if size == 0 or max(counts) <= size:
        return None
    device = pair.source.features.device
    rows = [torch.sort(torch.randperm(n, generator=generator)[:size]).values.to(device) for n in counts]
    return rows[0], rows[1]


def _training_subset(result: DcrmResult, size: int, generator: torch.Generator) -> DcrmResult:
    """``size`` random pairs of C_hat of each direction (with their candidate sets); all when fewer or size is 0."""

    def subset(matches: DcrmMatches) -> DcrmMatches:
        if size == 0 or matches.num_matches <= size:
            return matches
        return matches.take(torch.randperm(matches.num_matches, generator=generator)[:size].to(matches.src_rows.device))

    return DcrmResult(subset(result.forward), subset(result.backward), result.average_rank)


def _reconstruction_sample(stacked: _Stacked, size: int, generator: torch.Generator) -> torch.Tensor | None:
    """Stacked rows (R,) ascending: ``size`` random voxels of every cloud; None (every voxel) when size is 0 or
    covers every cloud."""
    counts = [b - a for a, b in zip(stacked.offsets[:-1], stacked.offsets[1:], strict=True)]
    if size == 0 or max(counts) <= size:
        return None
    rows = [torch.randperm(n, generator=generator)[:size] + a for n, a in zip(counts, stacked.offsets, strict=False)]
    return torch.sort(torch.cat(rows)).values.to(stacked.features_geo.device)


def _residual_everywhere(module: SatrModule, stacked: _Stacked) -> torch.Tensor | None:
    """h_g (N, d_geo) at every voxel of the batch; None without the residual extractor."""
    if not module.has_residual:
        return None
    return module.residual(stacked.features_geo, stacked.features_sem, stacked.manager)


def _dcrm_all(
    features: Sequence[tuple[torch.Tensor, torch.Tensor]],
    cues: Sequence[PairCues],
    config: DcrmConfig,
    queries: Sequence[QueryRows],
) -> list[DcrmResult]:
    """DCRM of every pair on its (source, target) features, querying each pair's sampled rows."""
    return [
        run_dcrm(features_src, features_tgt, cue, config, rows)
        for (features_src, features_tgt), cue, rows in zip(features, cues, queries, strict=True)
    ]


@dataclass(frozen=True, eq=False)
class _Stacked:
    """All clouds of a batch stacked in the order (source 0, target 0, source 1, ...)."""

    features_geo: torch.Tensor  # (N, d_geo) teacher features
    features_sem: torch.Tensor | None  # (N, d_sem)
    manager: CoordinateManager | None  # voxels of all clouds, batch column = cloud number
    offsets: tuple[int, ...]  # first row of every cloud, then N
    positions: tuple[torch.Tensor, ...]  # (M_c, 3) per cloud

    @property
    def d_geo(self) -> int:
        return int(self.features_geo.shape[1])

    @property
    def num_voxels(self) -> int:
        return self.offsets[-1]

    def rows_of(self, cloud: int) -> torch.Tensor:
        """(M_c,) the stacked rows of cloud ``cloud``."""
        first, stop = self.offsets[cloud], self.offsets[cloud + 1]
        return torch.arange(first, stop, device=self.features_geo.device)

    @property
    def d_sem(self) -> int | None:
        return None if self.features_sem is None else int(self.features_sem.shape[1])


def _stack(batch: Sequence[PairInput], needs_semantics: bool) -> _Stacked:
    clouds: list[CloudInput] = [cloud for pair in batch for cloud in (pair.source, pair.target)]
    offsets = [0]
    for cloud in clouds:
        offsets.append(offsets[-1] + cloud.num_voxels)
    features_geo = torch.cat([cloud.features for cloud in clouds])
    features_sem, manager = None, None
    if needs_semantics:
        missing = [i for i, cloud in enumerate(clouds) if cloud.sem_embeddings is None]
        if missing:
            raise ValueError(
                f"SATR's residual extractor needs F_sem, and clouds {missing} of the batch (source, target, ...) "
                "have none; give the pairs semantics or set use_residual_extractor=False"
            )
        widths = sorted({int(cloud.sem_embeddings.shape[1]) for cloud in clouds if cloud.sem_embeddings is not None})
        if len(widths) != 1:
            raise ValueError(f"all clouds of a batch need one F_sem width, got {widths}")
        features_sem = torch.cat([cloud.sem_embeddings for cloud in clouds if cloud.sem_embeddings is not None])
        coords = torch.cat(
            [
                torch.cat([torch.full_like(cloud.voxel_coords[:, :1], index), cloud.voxel_coords[:, 1:]], dim=1)
                for index, cloud in enumerate(clouds)
            ]
        )
        manager = CoordinateManager(coords)
    return _Stacked(features_geo, features_sem, manager, tuple(offsets), tuple(cloud.positions for cloud in clouds))


def _split(features: torch.Tensor, stacked: _Stacked) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Stacked rows back to (source, target) per pair."""
    rows = [features[a:b] for a, b in zip(stacked.offsets[:-1], stacked.offsets[1:], strict=True)]
    return [(rows[2 * i], rows[2 * i + 1]) for i in range(len(rows) // 2)]


@dataclass(frozen=True, eq=False)
class _StepRows:
    """What the losses of one M-step read, fixed for its SGD steps (C_hat and the samples are drawn per M-step)."""

    results: Sequence[DcrmResult]  # the training subsets of C_hat, one per pair, in the rows of each cloud
    rows: torch.Tensor  # (R,) ascending stacked rows the refiner runs on
    refiner_inputs: tuple[torch.Tensor, torch.Tensor | None]  # F_geo (R, d_geo) and the E-step's h_g at ``rows``
    rerank: tuple[_RerankTerms, ...]  # ('rerank') every pair's and direction's terms, one entry per list length K
    # per cloud, how many of ``rows`` lie in it (ascending rows: contiguous parts, cut by ``split``, whose backward
    # is one concatenation where indexing each part would fill and add a gradient of every row once per part)
    cloud_sizes: tuple[int, ...]
    reconstruction_sizes: tuple[int, ...]  # per cloud, how many of the L_rec rows lie in it
    # F_geo (S, d_geo) and F_sem (S, d_sem) at the L_rec rows; None without the residual extractor
    reconstruction_inputs: tuple[torch.Tensor, torch.Tensor] | None
    reconstruction_block: _BlockRows | None  # f_psi restricted to the L_rec rows; None: L_rec on every voxel


@dataclass(frozen=True, eq=False)
class _RerankTerms:
    """The L_rerank terms of every pair and direction of an M-step whose candidate lists have one length K, in the
    rows of the step's refiner rows, so that one gather serves the whole batch (and its backward is one scatter)."""

    anchors: torch.Tensor  # (S,) int64 the queries of C_hat
    candidates: torch.Tensor  # (S, K) int64 their candidate sets
    selected: torch.Tensor  # (S,) int64 0..K-1, the place of each query's match in its list
    weights: torch.Tensor  # (S,) 1 / |C_hat| of the term's direction: the weighted sum is the sum of directions' means


@dataclass(frozen=True, eq=False)
class _BlockRows:
    """Phi_g's sparse block restricted to rows: its kernel maps and its inputs at the maps' input rows."""

    manager: CoordinateManager
    rows: torch.Tensor  # (S,) ascending stacked output rows
    maps: RowMaps  # ``BasicBlockBN.row_maps`` at ``rows``
    inputs_sem: torch.Tensor  # (S_in, d_sem) F_sem at maps[0]
    inputs_geo: torch.Tensor  # (S_in, d_geo) F_geo at maps[0]


def _step_rows(
    module: SatrModule,
    stacked: _Stacked,
    results: Sequence[DcrmResult],
    h_g: torch.Tensor | None,
    reconstruction_rows: torch.Tensor | None,
    config: SatrConfig,
) -> _StepRows:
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
            block = _BlockRows(stacked.manager, reconstruction_rows, maps, stacked.features_sem[maps[0]],
                               stacked.features_geo[maps[0]])  # fmt: skip
    refiner_inputs = (stacked.features_geo[rows], None if h_g is None else h_g[rows])
    return _StepRows(
        results, rows, refiner_inputs, rerank, _cloud_sizes(rows, stacked), _cloud_sizes(sampled, stacked),
        reconstruction_inputs, block,
    )  # fmt: skip


def _rerank_terms(stacked: _Stacked, results: Sequence[DcrmResult], lookup: torch.Tensor) -> tuple[_RerankTerms, ...]:
    """Both directions of C_hat of every pair as L_rerank terms; ``lookup`` (N,) maps stacked rows to the refiner's
    rows. Grouped by candidate-list length K (one group unless a cloud has fewer than K voxels)."""
    groups: dict[int, list[tuple[torch.Tensor, ...]]] = {}
    for index, result in enumerate(results):
        first_src, first_tgt = stacked.offsets[2 * index], stacked.offsets[2 * index + 1]
        for matches, first_query, first_candidate in ((result.forward, first_src, first_tgt),
                                                      (result.backward, first_tgt, first_src)):  # fmt: skip
            if not matches.num_matches:
                continue
            weights = stacked.features_geo.new_full((matches.num_matches,), 1 / matches.num_matches)
            rows = (lookup[matches.src_rows + first_query], lookup[matches.candidates + first_candidate])
            groups.setdefault(matches.candidates.shape[1], []).append((*rows, matches.ranks - 1, weights))
    return tuple(_RerankTerms(*(torch.cat(column) for column in zip(*group, strict=True))) for group in groups.values())


def _cloud_sizes(rows: torch.Tensor, stacked: _Stacked) -> tuple[int, ...]:
    """Per cloud, how many of ascending stacked ``rows`` lie in it."""
    bounds = torch.searchsorted(rows, torch.tensor(stacked.offsets, device=rows.device)).tolist()
    return tuple(b - a for a, b in itertools.pairwise(bounds))


def _satr_loss(
    module: SatrModule,
    stacked: _Stacked,
    step: _StepRows,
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


def _rows_read(stacked: _Stacked, results: Sequence[DcrmResult], config: SatrConfig) -> torch.Tensor:
    """Stacked rows (R,) ascending that the refiner losses read: queries and candidates of C_hat of both
    directions of every pair ('reg': every voxel)."""
    if config.loss != "rerank":
        return torch.arange(stacked.num_voxels, device=stacked.features_geo.device)
    parts = []
    for index, result in enumerate(results):
        first_src, first_tgt = stacked.offsets[2 * index], stacked.offsets[2 * index + 1]
        for matches, first_query, first_candidate in ((result.forward, first_src, first_tgt),
                                                      (result.backward, first_tgt, first_src)):  # fmt: skip
            parts += [matches.src_rows + first_query, matches.candidates.reshape(-1) + first_candidate]
    return torch.unique(torch.cat(parts))


def _batch_rank(results: Sequence[DcrmResult]) -> float:
    """AR over every selected pair of the batch, both directions; NaN when C_hat is empty everywhere."""
    return average_rank([m for result in results for m in (result.forward, result.backward)])


def _settled(previous: float, current: float, tolerance: float) -> bool:
    """The stopping rule |AR_t - AR_t-1| < tolerance; two empty C_hat (NaN) count as settled."""
    if math.isnan(previous) or math.isnan(current):
        return math.isnan(previous) and math.isnan(current)
    return abs(current - previous) < tolerance
