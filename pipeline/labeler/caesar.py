"""The CAESAR labeler (DCRM -> SATR -> RLS) and the EYOC-style baseline, through one code path.

Every ablation row of the paper's Table 3 is one config change here (see ``ABLATIONS``); SPD's rows are the
student's (``pipeline.student.spd.SpdConfig``). The plain feature-NN baseline is ``pipeline.labeler.nn``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from pipeline.labeler.base import register_labeler
from pipeline.labeler.dcrm import DcrmConfig, PairCues, pair_cues
from pipeline.labeler.inputs import CloudInput, PairInput, raw_index
from pipeline.labeler.knn import feature_topk
from pipeline.labeler.rls import RlsConfig, RlsResult, reliable_label_selection
from pipeline.labeler.satr import SatrConfig, SatrPairResult, refine_batch
from pipeline.labeler.sc2pcr import DegenerateCorrespondences, Sc2PcrConfig, sc2pcr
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


def _labels(
    source: CloudInput,
    target: CloudInput,
    src_rows: torch.Tensor,
    tgt_rows: torch.Tensor,
    weights: torch.Tensor,
    T: np.ndarray,
    pose_score: float,
    spd: torch.Tensor,
    **fields: Any,
) -> PairLabels:
    """PairLabels from voxel rows; ``spd`` (L,) marks the labels that are SPD targets."""
    w = weights.detach().float().clamp(0, 1).cpu().numpy().astype(np.float32)
    spd_np = spd.cpu().numpy()
    return PairLabels(
        status="ok",
        source_index=raw_index(source, src_rows),
        target_index=raw_index(target, tgt_rows),
        weights=w,
        T_target_source=T,
        pose_score=pose_score,
        spd_source_index=raw_index(source, src_rows[spd]),
        spd_target_index=raw_index(target, tgt_rows[spd]),
        spd_weights=w[spd_np],
        **fields,
    )


class CaesarLabeler:
    """DCRM on the teacher's features, SATR per batch, RLS per pair; one PairLabels per input pair."""

    needs_semantics = True

    def __init__(self, config: CaesarConfig) -> None:
        self.config = config
        dcrm = config.dcrm if config.use_dcrm else config.dcrm.model_copy(update={"k_candidates": 1})
        self.dcrm_config = dcrm

    def label_batch(self, batch: Sequence[PairInput]) -> list[PairLabels]:
        results: list[PairLabels | None] = [None] * len(batch)
        valid = []
        for i, pair in enumerate(batch):
            reason = pair.too_small()
            if reason:
                results[i] = PairLabels.failed(reason)
            else:
                valid.append(i)
        if valid:
            generator = torch.Generator().manual_seed(self.config.seed)
            start = time.perf_counter()
            cues = [pair_cues(batch[i], self.dcrm_config) for i in valid]
            cue_seconds = (time.perf_counter() - start) / len(valid)
            satr = refine_batch([batch[i] for i in valid], self.config.satr, self.dcrm_config, generator, cues)
            # DCRM's cost is the cues and the pass that gives C_tilde; SATR's is its EM loop (shared by the batch)
            dcrm_seconds = cue_seconds + satr.seconds("dcrm") / len(valid)
            satr_seconds = (satr.seconds("satr_e_step") + satr.seconds("satr_m_step")) / len(valid)
            for i, pair_cue, refined in zip(valid, cues, satr.pairs, strict=True):
                timings = (("dcrm", dcrm_seconds), ("satr", satr_seconds))
                results[i] = self._select(batch[i], pair_cue, refined, satr.iterations, timings, generator)
        return [r for r in results if r is not None]

    def _select(
        self,
        pair: PairInput,
        cues: PairCues,
        refined: SatrPairResult,
        iterations: int,
        timings: tuple[tuple[str, float], ...],
        generator: torch.Generator,
    ) -> PairLabels:
        cfg = self.config
        src, tgt, scores = refined.dcrm.proposals()  # C_tilde with c
        start = time.perf_counter()
        common = {"n_proposals": len(src), "ar_before": refined.ar_before, "ar_after": refined.ar_after,
                  "satr_iterations": iterations}  # fmt: skip
        try:
            if cfg.use_rls:
                rls = reliable_label_selection(
                    pair.source.positions, pair.target.positions, src, tgt, scores, cues.score, cfg.rls, generator
                )
                rows_src, rows_tgt, weights = rls.src_rows, rls.tgt_rows, rls.weights
                T, pose_score = rls.T_target_source.cpu().numpy(), rls.pose_score
                common |= {"n_consensus": rls.n_consensus, "pose_margin": rls.margin}
            else:
                order = torch.argsort(scores, descending=True, stable=True)[: cfg.rls.num_labels]
                rows_src, rows_tgt, weights = src[order], tgt[order], scores[order]
                fit = sc2pcr(pair.source.positions[src], pair.target.positions[tgt], cfg.rls.sc2, generator=generator)
                T, pose_score = fit.T_target_source.cpu().numpy(), float(fit.n_inliers)
        except DegenerateCorrespondences as error:
            return PairLabels.failed(f"degenerate geometry: {error}", timings)
        # the final pass searched every voxel on these features: its first candidates are the nearest neighbours
        final = refined.dcrm
        nearest = (final.forward.nearest(len(refined.features_src)), final.backward.nearest(len(refined.features_tgt)))
        spd = _mutual_rows(refined.features_src, refined.features_tgt, rows_src, rows_tgt, *nearest)
        stage = "rls" if cfg.use_rls else "select"
        timings = (*timings, (stage, time.perf_counter() - start))
        return _labels(pair.source, pair.target, rows_src, rows_tgt, weights, T, pose_score, spd,
                       timings=timings, **common)  # fmt: skip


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
        start = time.perf_counter()
        src_feat, tgt_feat = pair.source.features, pair.target.features
        _, nn = feature_topk(src_feat, tgt_feat, 1)
        src = torch.arange(len(src_feat), device=src_feat.device)
        tgt = nn[:, 0]
        near = (pair.source.positions[src].norm(dim=1) <= self.config.max_range_m) & (
            pair.target.positions[tgt].norm(dim=1) <= self.config.max_range_m
        )
        src, tgt = src[near], tgt[near]
        matched = time.perf_counter()
        try:
            rls: RlsResult = reliable_label_selection(
                pair.source.positions, pair.target.positions, src, tgt, torch.ones(len(src)), None, self.rls, generator
            )
        except DegenerateCorrespondences as error:
            return PairLabels.failed(f"degenerate geometry: {error}", (("select", matched - start),))
        spd = _mutual_rows(src_feat, tgt_feat, rls.src_rows, rls.tgt_rows, nearest_src=nn[:, 0])
        timings = (("select", matched - start), ("rls", time.perf_counter() - matched))
        return _labels(pair.source, pair.target, rls.src_rows, rls.tgt_rows, rls.weights,
                       rls.T_target_source.cpu().numpy(), rls.pose_score, spd, n_proposals=len(src),
                       n_consensus=rls.n_consensus, pose_margin=rls.margin, timings=timings)  # fmt: skip


@register_labeler("caesar", CaesarConfig)
def _make_caesar(config: CaesarConfig) -> CaesarLabeler:
    return CaesarLabeler(config)


@register_labeler("eyoc", EyocConfig)
def _make_eyoc(config: EyocConfig) -> EyocLabeler:
    return EyocLabeler(config)
