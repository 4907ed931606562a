"""SATR's batch-specific EM optimisation (Algorithm 1): E-step, M-step, the final pass, and ``refine_batch`` that
runs them on a batch of pairs from the teacher's features.

- E-step: DCRM on the current refined features (adapter frozen, no gradient) gives C_hat and its candidate sets.
- M-step: a few SGD steps on L_SATR = R_P + R_Q + L_rerank + L_rec with C_hat held fixed.
- Stop when the batch's AR changes by less than ``ar_tolerance`` or after ``max_iterations`` M-steps; the final
  pass, DCRM over every voxel on the final features, gives the proposals C_tilde.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from pipeline.labeler.dcrm import DcrmConfig, DcrmMatches, DcrmResult, PairCues, average_rank, candidate_sets, pair_cues
from pipeline.labeler.inputs import PairInput
from pipeline.labeler.satr.adapter import SatrModule, module_of_seed, module_seed, num_parameters
from pipeline.labeler.satr.batch import StackedBatch, split, stack
from pipeline.labeler.satr.config import SatrConfig
from pipeline.labeler.satr.losses import satr_loss, step_rows
from pipeline.labeler.timing import StageTimes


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
    cue_list = list(cues) if cues is not None else [pair_cues(pair, dcrm_config) for pair in batch]
    if len(cue_list) != len(batch):
        raise ValueError(f"cues must hold one entry per pair ({len(batch)}), got {len(cue_list)}")
    teacher = [(pair.source.features, pair.target.features) for pair in batch]
    times = StageTimes()
    if not config.enabled:
        with times.timed("dcrm"):
            results = dcrm_all(teacher, cue_list, dcrm_config, [None] * len(batch))
        pairs = tuple(SatrPairResult(*features, result, result.average_rank, result.average_rank)
                      for features, result in zip(teacher, results, strict=True))  # fmt: skip
        return SatrResult(pairs, 0, False, (batch_rank(results),), (), tuple(times.entries), 0)
    draws = draw(batch, config, generator)
    with times.timed("satr_e_step"):
        start = dcrm_all(teacher, cue_list, dcrm_config, draws.queries)
    refinement = refine(batch, cue_list, start, draws, config, dcrm_config, generator, times)
    with times.timed("dcrm"):
        final = final_pass(refinement, cue_list, draws.queries, dcrm_config)
    pairs = tuple(SatrPairResult(*features, result, first.average_rank, result.average_rank)
                  for features, result, first in zip(refinement.features, final, start, strict=True))  # fmt: skip
    return SatrResult(pairs, refinement.iterations, refinement.converged, refinement.ar_history, refinement.losses,
                      tuple(times.entries), refinement.num_parameters)  # fmt: skip


QueryRows = tuple[torch.Tensor, torch.Tensor] | None  # a pair's sampled query rows (source, target); None: all


def query_sample(pair: PairInput, size: int, generator: torch.Generator) -> QueryRows:
    """``size`` random voxel rows of each cloud, ascending; None when ``size`` is 0 or covers both clouds."""
    counts = (pair.source.num_voxels, pair.target.num_voxels)
    if size == 0 or max(counts) <= size:
        return None
    device = pair.source.features.device
    rows = [torch.sort(torch.randperm(n, generator=generator)[:size]).values.to(device) for n in counts]
    return rows[0], rows[1]


def training_subset(result: DcrmResult, size: int, generator: torch.Generator) -> DcrmResult:
    """``size`` random pairs of C_hat of each direction (with their candidate sets); all when fewer or size is 0."""

    def subset(matches: DcrmMatches) -> DcrmMatches:
        if size == 0 or matches.num_matches <= size:
            return matches
        return matches.take(torch.randperm(matches.num_matches, generator=generator)[:size].to(matches.src_rows.device))

    return DcrmResult(subset(result.forward), subset(result.backward), result.average_rank)


def reconstruction_sample(stacked: StackedBatch, size: int, generator: torch.Generator) -> torch.Tensor | None:
    """Stacked rows (R,) ascending: ``size`` random voxels of every cloud; None (every voxel) when size is 0 or
    covers every cloud."""
    counts = [b - a for a, b in zip(stacked.offsets[:-1], stacked.offsets[1:], strict=True)]
    if size == 0 or max(counts) <= size:
        return None
    rows = [torch.randperm(n, generator=generator)[:size] + a for n, a in zip(counts, stacked.offsets, strict=False)]
    return torch.sort(torch.cat(rows)).values.to(stacked.features_geo.device)


def residual_everywhere(module: SatrModule, stacked: StackedBatch) -> torch.Tensor | None:
    """h_g (N, d_geo) at every voxel of the batch; None without the residual extractor."""
    if not module.has_residual:
        return None
    return module.residual(stacked.features_geo, stacked.features_sem, stacked.manager)


def dcrm_all(
    features: Sequence[tuple[torch.Tensor, torch.Tensor]],
    cues: Sequence[PairCues],
    config: DcrmConfig,
    queries: Sequence[QueryRows],
) -> tuple[DcrmResult, ...]:
    """DCRM of every pair on its (source, target) features, querying each pair's sampled rows."""
    return tuple(
        candidate_sets(features_src, features_tgt, cue, config, rows)
        for (features_src, features_tgt), cue, rows in zip(features, cues, queries, strict=True)
    )


@dataclass(frozen=True, eq=False)
class SatrDraws:
    """What a batch draws from its generator before the first E-step, in this order."""

    seed: int  # the fresh adapter's initialisation
    queries: tuple[QueryRows, ...]  # per pair, the query voxels of the E-steps inside the loop


def draw(batch: Sequence[PairInput], config: SatrConfig, generator: torch.Generator) -> SatrDraws:
    """The adapter's seed, then every pair's query sample (``query_sample``)."""
    seed = module_seed(generator)
    return SatrDraws(seed, tuple(query_sample(pair, config.query_sample, generator) for pair in batch))


@dataclass(frozen=True, eq=False)
class Refinement:
    """The EM loop's end: every pair's refined features and the last E-step's DCRM on them."""

    features: tuple[tuple[torch.Tensor, torch.Tensor], ...]  # (source (M, d_geo), target (N, d_geo)), unit rows
    results: tuple[DcrmResult, ...]  # the last E-step's, over the sampled queries unless ``complete``
    complete: bool  # the last E-step queried every voxel (it ran after the last M-step allowed)
    iterations: int  # M-steps run
    converged: bool  # the AR change fell under ar_tolerance before max_iterations
    ar_history: tuple[float, ...]  # the batch AR at every E-step, teacher first
    losses: tuple[float, ...]  # L_SATR at the last SGD step of every M-step
    num_parameters: int  # trainable parameters of the adapter


class _Adapter:
    """The batch's fresh adapter with its optimiser and schedule, and h_g of its latest E-step."""

    def __init__(self, batch: Sequence[PairInput], config: SatrConfig, seed: int) -> None:
        self.stacked = stack(batch, config.use_residual_extractor)
        stacked = self.stacked
        self.module = module_of_seed(stacked.d_geo, stacked.d_sem, config, seed).to(stacked.features_geo.device)
        self.module.train()  # batch statistics in f_psi's BatchNorm, in the E-steps too
        self.optimiser = torch.optim.SGD(self.module.parameters(), lr=config.lr, momentum=config.momentum)
        self.schedule = torch.optim.lr_scheduler.OneCycleLR(
            self.optimiser, max_lr=config.lr, total_steps=config.max_iterations * config.steps_per_iteration
        )
        with torch.no_grad():  # the fresh adapter's h_g, which the first M-step's refiner reads
            self.h_g = residual_everywhere(self.module, stacked)


def refine(
    batch: Sequence[PairInput],
    cues: Sequence[PairCues],
    teacher: Sequence[DcrmResult],
    draws: SatrDraws,
    config: SatrConfig,
    dcrm_config: DcrmConfig,
    generator: torch.Generator,
    times: StageTimes | None = None,
) -> Refinement:
    """The EM loop from E-step 0, ``teacher``: DCRM of the teacher's features on ``draws.queries``. Stages of
    ``times``: "satr_e_step", "satr_m_step", and "dcrm" for an E-step that is the final pass."""
    times = times or StageTimes()
    with times.timed("satr_e_step"):
        adapter = _Adapter(batch, config, draws.seed)
    features = tuple((pair.source.features, pair.target.features) for pair in batch)
    results, history, losses = tuple(teacher), [batch_rank(teacher)], list[float]()
    converged = last = False
    while len(losses) < config.max_iterations:
        with times.timed("satr_m_step"):
            losses.append(m_step(adapter, results, config, generator))
        last = len(losses) == config.max_iterations  # the loop ends here whatever AR does
        features, results, rank = e_step(adapter, cues, dcrm_config, draws.queries, last, times)
        history.append(rank)
        if settled(history[-2], history[-1], config.ar_tolerance):
            converged = True
            break
    return Refinement(features, results, last, len(losses), converged, tuple(history), tuple(losses),
                      num_parameters(adapter.module))  # fmt: skip


def m_step(adapter: _Adapter, results: Sequence[DcrmResult], config: SatrConfig, generator: torch.Generator) -> float:
    """SGD steps on L_SATR with C_hat (a training subset of it) and the voxel samples fixed; the last step's loss."""
    stacked = adapter.stacked
    reconstruction_rows = reconstruction_sample(stacked, config.reconstruction_sample, generator)
    training = [training_subset(result, config.training_queries, generator) for result in results]
    step = step_rows(adapter.module, stacked, training, adapter.h_g, reconstruction_rows, config)
    for _ in range(config.steps_per_iteration):
        adapter.optimiser.zero_grad(set_to_none=True)
        loss = satr_loss(adapter.module, stacked, step, config, generator)
        loss.backward()
        adapter.optimiser.step()
        adapter.schedule.step()
    return float(loss.detach())


def e_step(
    adapter: _Adapter,
    cues: Sequence[PairCues],
    dcrm_config: DcrmConfig,
    queries: Sequence[QueryRows],
    every_voxel: bool,
    times: StageTimes,
) -> tuple[tuple[tuple[torch.Tensor, torch.Tensor], ...], tuple[DcrmResult, ...], float]:
    """The refined features of every voxel (adapter frozen), then DCRM on the sampled queries: (features, DCRM per
    pair, the batch AR of the stop rule). ``every_voxel``: DCRM queries every voxel, the final pass, and the
    stop rule's AR is still taken on the sampled queries of it."""
    with times.timed("satr_e_step"):
        with torch.no_grad():
            adapter.h_g = residual_everywhere(adapter.module, adapter.stacked)
            features = tuple(
                split(adapter.module.refine_unit(adapter.stacked.features_geo, adapter.h_g), adapter.stacked)
            )
        if not every_voxel:
            results = dcrm_all(features, cues, dcrm_config, queries)
            return features, results, batch_rank(results)
    with times.timed("dcrm"):
        results = dcrm_all(features, cues, dcrm_config, [None] * len(features))
    sampled = [
        result if rows is None else result.of_queries(rows) for result, rows in zip(results, queries, strict=True)
    ]
    return features, results, batch_rank(sampled)


def final_pass(
    refinement: Refinement, cues: Sequence[PairCues], queries: Sequence[QueryRows], config: DcrmConfig
) -> tuple[DcrmResult, ...]:
    """DCRM over every voxel of the final features, which gives C_tilde: the last E-step's where it queried every
    voxel, else completed from it (only the voxels it did not query are searched)."""
    if refinement.complete:
        return refinement.results
    return tuple(
        result if rows is None else candidate_sets(features_src, features_tgt, cue, config, rows, known=result)
        for (features_src, features_tgt), cue, rows, result in zip(
            refinement.features, cues, queries, refinement.results, strict=True
        )
    )


def batch_rank(results: Sequence[DcrmResult]) -> float:
    """AR over every selected pair of the batch, both directions; NaN when C_hat is empty everywhere."""
    return average_rank([m for result in results for m in (result.forward, result.backward)])


def settled(previous: float, current: float, tolerance: float) -> bool:
    """The stopping rule |AR_t - AR_t-1| < tolerance; two empty C_hat (NaN) count as settled."""
    if math.isnan(previous) or math.isnan(current):
        return math.isnan(previous) and math.isnan(current)
    return abs(current - previous) < tolerance
