"""The CAESAR labeler (DCRM -> SATR -> RLS) and the EYOC-style baseline, through one code path.

Every ablation row of the paper's Table 3 is one config change here (see ``ABLATIONS``); SPD's rows are the
student's (``pipeline.student.spd.SpdConfig``). The plain feature-NN baseline is ``pipeline.labeler.nn``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from pipeline.labeler import satr
from pipeline.labeler.base import register_labeler
from pipeline.labeler.dcrm import DcrmConfig, DcrmResult, PairCues, candidate_sets, pair_cues
from pipeline.labeler.inputs import PairInput, raw_index
from pipeline.labeler.knn import feature_topk
from pipeline.labeler.rls import RlsConfig, RlsResult, reliable_label_selection
from pipeline.labeler.satr import SatrConfig, SatrDraws
from pipeline.labeler.sc2pcr import DegenerateCorrespondences, Sc2PcrConfig, sc2pcr
from pipeline.labeler.timing import StageTimes
from schemas.labels import PairLabels


class CaesarConfig(BaseModel):
    """CAESAR's labeler; each switch below is one ablation of the paper's Table 3."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    dcrm: DcrmConfig = DcrmConfig()
    satr: SatrConfig = SatrConfig()
    rls: RlsConfig = RlsConfig()
    use_dcrm: bool = Field(
        True,
        description="off ('w/o DCRM'): one candidate per voxel (K = 1), so the proposals are the feature nearest "
        "neighbours, and c = s_geo s_sem still weighs RLS (SC2-PCR takes the proposals of highest c, the weighted "
        "IC, the top-M cut and the label weights). With K = 1, L_rerank is 0 and AR stays 1, so SATR's stop rule "
        "ends the loop after one M-step, which trains only R and L_rec. The row 'no DCRM scores' instead keeps K "
        "and turns both cues off: c = 1 everywhere, so the proposals are again the feature nearest neighbours (AR "
        "1, one M-step, L_rerank pulling each voxel to its nearest candidate), SC2-PCR's subsample of the "
        "proposals and RLS's top-M cut are random subsets, the hypothesis is chosen by IC alone and every label "
        "weighs 1",
    )
    use_rls: bool = Field(
        True,
        description="off ('w/o RLS'): the labels are the top-M proposals C_tilde by c; SC2-PCR still estimates "
        "the pose that is stored with them",
    )
    seed: int = Field(0, ge=0, description="seeds SATR's fresh adapter and RLS's sampling, per batch")


class EyocConfig(BaseModel):
    """The EYOC-style baseline: feature NN + spatial filter + SC2-PCR + NN under the pose.

    Without EYOC's known defects: its range filter measures from the sensor (EYOC's measures from the scan
    centroid of re-centred scans) and nothing keeps the matches with the largest feature distances.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    max_range_m: float = Field(
        30.0, gt=0, description="spatial filter: both points of a match within this range of their sensor"
    )
    sc2: Sc2PcrConfig = Sc2PcrConfig()
    nn_points: int = Field(5000, ge=1, description="random source voxels searched under the pose (EYOC)")
    nn_max_distance_m: float = Field(2.0, gt=0, description="3-D NN kept when closer than this (EYOC)")
    seed: int = Field(0, ge=0)


ABLATIONS: dict[str, dict[str, Any]] = {
    "CAESAR": {},
    "w/o DCRM": {"use_dcrm": False},
    "no DCRM scores": {"dcrm": {"use_geometric": False, "use_semantic": False}},
    "DCRM s_sem only": {"dcrm": {"use_geometric": False}},
    "DCRM s_geo only": {"dcrm": {"use_semantic": False}},
    "w/o SATR": {"satr": {"enabled": False}},
    "SATR w/o Phi_g": {"satr": {"use_residual_extractor": False}},
    "SATR w/o R": {"satr": {"use_volume_regulariser": False}},
    "L_rerank -> L_reg": {"satr": {"loss": "reg"}},
    "w/o RLS": {"use_rls": False},
    "weighted IC -> IC": {"rls": {"weighted_ic": False}},
    "w/o top-M": {"rls": {"top_m": False}},
}
"""Table 3's labeler rows as CaesarConfig overrides (w/o SPD and SPD -> L1 are the student's), and 'no DCRM
scores' (not a row of the paper): uniform c, which separates DCRM's scoring from its reselection among the top K."""


@dataclass(frozen=True, eq=False)
class Described:
    """The pairs of a batch that can be labeled, on the teacher's features, and the failed rows of the others."""

    pairs: tuple[PairInput, ...]
    failures: tuple[PairLabels | None, ...]  # per input pair: why it cannot be labeled; None: it is in ``pairs``

    def rows(self, labeled: Sequence[PairLabels]) -> list[PairLabels]:
        """One row per input pair, in their order: the failures and ``labeled`` (one per pair of ``pairs``)."""
        labels = iter(labeled)
        return [failure if failure is not None else next(labels) for failure in self.failures]


@dataclass(frozen=True, eq=False)
class CandidateSets:
    """DCRM on the teacher's features of every pair, over SATR's query sample when SATR runs."""

    results: tuple[DcrmResult, ...]
    draws: SatrDraws | None  # what SATR drew before these (its adapter's seed, the query sample); None: SATR off


@dataclass(frozen=True, eq=False)
class Reselection:
    """One pair's final DCRM over every voxel, which gives the proposals C_tilde, and the features it ran on."""

    features_src: torch.Tensor  # (M, d_geo) unit rows: the teacher's, or SATR's refined ones
    features_tgt: torch.Tensor  # (N, d_geo)
    dcrm: DcrmResult
    ar_before: float  # AR on the teacher's features
    ar_after: float  # AR of this pass (== ar_before when SATR is off)
    satr_iterations: int  # M-steps of the batch's SATR (0 when off)


@dataclass(frozen=True, eq=False)
class Selection:
    """A pair's labels as voxel rows, with the pose estimated from them."""

    src_rows: torch.Tensor  # (L,) int64
    tgt_rows: torch.Tensor  # (L,) int64
    weights: torch.Tensor  # (L,) label confidence c
    T_target_source: np.ndarray  # (4, 4) float64
    pose_score: float
    n_proposals: int
    n_consensus: int = 0
    pose_margin: float = float("nan")

    @classmethod
    def of_rls(cls, rls: RlsResult, n_proposals: int) -> Selection:
        return cls(rls.src_rows, rls.tgt_rows, rls.weights, rls.T_target_source.cpu().numpy(), rls.pose_score,
                   n_proposals, rls.n_consensus, rls.margin)  # fmt: skip


def _mutual_rows(
    features_src: torch.Tensor,
    features_tgt: torch.Tensor,
    src_rows: torch.Tensor,
    tgt_rows: torch.Tensor,
    nearest_src: torch.Tensor | None = None,
    nearest_tgt: torch.Tensor | None = None,
) -> torch.Tensor:
    """(L,) bool: label (src_rows[i], tgt_rows[i]) is a mutual nearest neighbour in the given feature space.

    nearest_src (M,), nearest_tgt (N,) int64: each voxel's feature nearest neighbour in the other cloud where a
    search on these features already found it, -1 where not; only the labels' voxels without one are searched.
    """
    forward = _nearest(features_src, features_tgt, src_rows, nearest_src)
    backward = _nearest(features_tgt, features_src, tgt_rows, nearest_tgt)
    return (forward == tgt_rows) & (backward == src_rows)


def _nearest(
    features: torch.Tensor, others: torch.Tensor, rows: torch.Tensor, known: torch.Tensor | None
) -> torch.Tensor:
    """(L,) int64: the feature nearest neighbour among ``others`` of each voxel ``rows``, from ``known`` (-1: not
    known) or searched."""
    found = torch.full_like(rows, -1) if known is None else known[rows]
    missing = torch.nonzero(found < 0).flatten()
    if len(missing):
        found[missing] = feature_topk(features[rows[missing]], others, 1)[1][:, 0]
    return found


def _labels(pair: PairInput, selection: Selection, spd: torch.Tensor, **fields: Any) -> PairLabels:
    """PairLabels from a selection's voxel rows; ``spd`` (L,) marks the labels that are SPD targets."""
    source, target, src_rows, tgt_rows = pair.source, pair.target, selection.src_rows, selection.tgt_rows
    w = selection.weights.detach().float().clamp(0, 1).cpu().numpy().astype(np.float32)
    return PairLabels(
        status="ok",
        source_index=raw_index(source, src_rows),
        target_index=raw_index(target, tgt_rows),
        weights=w,
        T_target_source=selection.T_target_source,
        pose_score=selection.pose_score,
        spd_source_index=raw_index(source, src_rows[spd]),
        spd_target_index=raw_index(target, tgt_rows[spd]),
        spd_weights=w[spd.cpu().numpy()],
        n_proposals=selection.n_proposals,
        n_consensus=selection.n_consensus,
        pose_margin=selection.pose_margin,
        **fields,
    )


def describe(batch: Sequence[PairInput]) -> Described:
    """The pairs with enough voxels to label; the others fail with the reason."""
    reasons = [pair.too_small() for pair in batch]
    return Described(
        pairs=tuple(pair for pair, reason in zip(batch, reasons, strict=True) if not reason),
        failures=tuple(PairLabels.failed(reason) if reason else None for reason in reasons),
    )


class CaesarLabeler:
    """DCRM on the teacher's features, SATR per batch, the final reselection and RLS per pair."""

    needs_semantics = True

    def __init__(self, config: CaesarConfig) -> None:
        self.config = config
        dcrm = config.dcrm if config.use_dcrm else config.dcrm.model_copy(update={"k_candidates": 1})
        self.dcrm_config = dcrm

    def label_batch(self, batch: Sequence[PairInput]) -> list[PairLabels]:
        described = describe(batch)  # the teacher's features of the pairs large enough to label
        if not described.pairs:
            return described.rows([])
        pairs, times = described.pairs, StageTimes()
        generator = torch.Generator().manual_seed(self.config.seed)
        with times.timed("dcrm"):  # semantics and saliency (from the scan cache): DCRM's per-cloud cues
            cues = tuple(pair_cues(pair, self.dcrm_config) for pair in pairs)
        with times.timed("dcrm"):  # DCRM's candidate sets and scores on the teacher's features
            candidates = self._candidate_sets(pairs, cues, generator)
        with times.timed("satr"):  # SATR's refinement of the features, None when SATR is off
            refinement = self._refinement(pairs, cues, candidates, generator)
        with times.timed("dcrm"):  # the final reselection over every voxel: the proposals C_tilde
            final = self._final_reselection(pairs, cues, candidates, refinement)
        shared = times.totals(len(pairs))  # the batch's stages, a share per pair
        # RLS and the rows, pair by pair
        labeled = [self._label_pair(*inputs, shared, generator) for inputs in zip(pairs, cues, final, strict=True)]
        return described.rows(labeled)

    def _candidate_sets(
        self, pairs: Sequence[PairInput], cues: Sequence[PairCues], generator: torch.Generator
    ) -> CandidateSets:
        """Over every voxel; with SATR, over the query sample its E-steps compare, drawn after the adapter's seed
        (Algorithm 1's order of draws)."""
        draws = satr.draw(pairs, self.config.satr, generator) if self.config.satr.enabled else None
        queries = draws.queries if draws is not None else (None,) * len(pairs)
        results = tuple(
            candidate_sets(pair.source.features, pair.target.features, cue, self.dcrm_config, rows)
            for pair, cue, rows in zip(pairs, cues, queries, strict=True)
        )
        return CandidateSets(results, draws)

    def _refinement(
        self,
        pairs: Sequence[PairInput],
        cues: Sequence[PairCues],
        candidates: CandidateSets,
        generator: torch.Generator,
    ) -> satr.Refinement | None:
        if candidates.draws is None:
            return None
        return satr.refine(pairs, cues, candidates.results, candidates.draws, self.config.satr, self.dcrm_config,
                           generator)  # fmt: skip

    def _final_reselection(
        self,
        pairs: Sequence[PairInput],
        cues: Sequence[PairCues],
        candidates: CandidateSets,
        refinement: satr.Refinement | None,
    ) -> tuple[Reselection, ...]:
        """Without SATR, the candidate sets are over every voxel already."""
        if refinement is None or candidates.draws is None:
            return tuple(
                Reselection(
                    pair.source.features, pair.target.features, result, result.average_rank, result.average_rank, 0
                )
                for pair, result in zip(pairs, candidates.results, strict=True)
            )
        final = satr.final_pass(refinement, cues, candidates.draws.queries, self.dcrm_config)
        return tuple(
            Reselection(*features, result, teacher.average_rank, result.average_rank, refinement.iterations)
            for features, result, teacher in zip(refinement.features, final, candidates.results, strict=True)
        )

    def _label_pair(
        self,
        pair: PairInput,
        cues: PairCues,
        final: Reselection,
        shared: tuple[tuple[str, float], ...],
        generator: torch.Generator,
    ) -> PairLabels:
        """RLS on C_tilde (the top M by c without it), then the rows with their SPD targets."""
        times, stage = StageTimes(), "rls" if self.config.use_rls else "select"
        try:
            with times.timed(stage):
                selection = self._select(pair, cues, final, generator)
        except DegenerateCorrespondences as error:
            return PairLabels.failed(f"degenerate geometry: {error}", shared)
        with times.timed(stage):
            spd = _spd_targets(final, selection)
        return _labels(pair, selection, spd, ar_before=final.ar_before, ar_after=final.ar_after,
                       satr_iterations=final.satr_iterations, timings=shared + times.totals())  # fmt: skip

    def _select(self, pair: PairInput, cues: PairCues, final: Reselection, generator: torch.Generator) -> Selection:
        cfg = self.config
        src, tgt, scores = final.dcrm.proposals()  # C_tilde with c
        positions_src, positions_tgt = pair.source.positions, pair.target.positions
        if cfg.use_rls:
            rls = reliable_label_selection(positions_src, positions_tgt, src, tgt, scores, cues.score, cfg.rls,
                                           generator)  # fmt: skip
            return Selection.of_rls(rls, len(src))
        order = torch.argsort(scores, descending=True, stable=True)[: cfg.rls.num_labels]
        fit = sc2pcr(positions_src[src], positions_tgt[tgt], cfg.rls.sc2, generator=generator)
        return Selection(src[order], tgt[order], scores[order], fit.T_target_source.cpu().numpy(),
                         float(fit.n_inliers), len(src))  # fmt: skip


def _spd_targets(final: Reselection, selection: Selection) -> torch.Tensor:
    """(L,) bool: the labels that are mutual feature nearest neighbours on the final features (SPD's targets). The
    final pass searched every voxel on them: its first candidates are the nearest neighbours."""
    dcrm = final.dcrm
    nearest = (dcrm.forward.nearest(len(final.features_src)), dcrm.backward.nearest(len(final.features_tgt)))
    return _mutual_rows(final.features_src, final.features_tgt, selection.src_rows, selection.tgt_rows, *nearest)


class EyocLabeler:
    """Feature NN, the spatial filter, SC2-PCR with plain inlier counting, then every NN under the pose."""

    needs_semantics = False

    def __init__(self, config: EyocConfig) -> None:
        self.config = config
        self.rls = RlsConfig(
            sc2=config.sc2,
            weighted_ic=False,
            top_m=False,
            nn_points=config.nn_points,
            nn_max_distance_m=config.nn_max_distance_m,
        )

    def label_batch(self, batch: Sequence[PairInput]) -> list[PairLabels]:
        generator = torch.Generator().manual_seed(self.config.seed)
        return [self.label_pair(pair, generator) for pair in batch]

    def label_pair(self, pair: PairInput, generator: torch.Generator) -> PairLabels:
        reason = pair.too_small()
        if reason:
            return PairLabels.failed(reason)
        times = StageTimes()
        with times.timed("select"):
            src, tgt, nearest = self._matches(pair)
        try:
            with times.timed("rls"):
                rls: RlsResult = reliable_label_selection(pair.source.positions, pair.target.positions, src, tgt,
                                                          torch.ones(len(src)), None, self.rls, generator)  # fmt: skip
        except DegenerateCorrespondences as error:
            return PairLabels.failed(f"degenerate geometry: {error}", times.totals())
        with times.timed("rls"):
            features = (pair.source.features, pair.target.features)
            spd = _mutual_rows(*features, rls.src_rows, rls.tgt_rows, nearest_src=nearest)
        return _labels(pair, Selection.of_rls(rls, len(src)), spd, timings=times.totals())

    def _matches(self, pair: PairInput) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(source rows, target rows) of the feature NN matches that pass the spatial filter, and every source
        voxel's feature NN (M,)."""
        src_feat, tgt_feat = pair.source.features, pair.target.features
        _, nn = feature_topk(src_feat, tgt_feat, 1)
        src = torch.arange(len(src_feat), device=src_feat.device)
        tgt = nn[:, 0]
        near = (pair.source.positions[src].norm(dim=1) <= self.config.max_range_m) & (
            pair.target.positions[tgt].norm(dim=1) <= self.config.max_range_m
        )
        return src[near], tgt[near], nn[:, 0]


@register_labeler("caesar", CaesarConfig)
def make_caesar(config: CaesarConfig) -> CaesarLabeler:
    return CaesarLabeler(config)


@register_labeler("eyoc", EyocConfig)
def make_eyoc(config: EyocConfig) -> EyocLabeler:
    return EyocLabeler(config)
