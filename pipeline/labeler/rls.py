"""RLS, Reliable Label Selection (CAESAR, SGLM stage 2; eqs. wic and final_sel).

1. SC2-PCR hypotheses from the proposals (DCRM's C_tilde).
2. k* = argmax_k IC(T_k) * mean of the proposal scores c over T_k's consensus set (``weighted_ic``), or
   IC(T_k) alone (the ablation "eq. wic -> IC", and the EYOC-style baseline); T_k* is then refined as
   SC2-PCR's final step does.
3. Under T_k*, the 3-D nearest target voxel of ``nn_points`` random source voxels, kept within
   ``nn_max_distance_m`` (EYOC's 5000 / 2 m), scored by ``pair_score`` (DCRM's c) and cut to the top
   ``num_labels`` (``top_m``; off for the ablation "w/o eq. final_sel" and for the EYOC-style baseline).

Everything runs on the device of the inputs. Degenerate input raises ``DegenerateCorrespondences`` (a
``ValueError``) naming the cause.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from pipeline.labeler.sc2pcr import (
    DegenerateCorrespondences,
    Sc2PcrConfig,
    generate_hypotheses,
    inlier_counts,
    refine,
    top_rows,
)

PairScore = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (src_rows (K,), tgt_rows (K,)) -> (K,) in [0, 1]


class RlsConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    sc2: Sc2PcrConfig = Sc2PcrConfig()
    weighted_ic: bool = Field(True, description="score hypotheses by IC * mean c over the consensus set (False: IC)")
    refine: bool = Field(True, description="refine T_k* on the proposals as SC2-PCR's final step")
    top_m: bool = Field(
        True, description="keep the top num_labels by score, ties at the cut at random (False: every NN within range)"
    )
    num_labels: int = Field(
        2500,
        ge=1,
        description="M. The paper gives no value; half of the 5000 NN candidates, so the cut does select, and "
        "above the 1024 positive pairs the hardest-contrastive loss samples per pair",
    )
    nn_points: int = Field(5000, ge=1, description="random source voxels searched under T_k* (EYOC)")
    nn_max_distance_m: float = Field(2.0, gt=0, description="3-D NN kept when closer than this (EYOC)")
    nn_chunk: int = Field(1024, ge=1, description="source rows per block of the NN distance search")


@dataclass(frozen=True)
class RlsResult:
    T_target_source: torch.Tensor  # (4, 4) float64 T_k* (refined when config.refine)
    pose_score: float  # the selection score of k*: IC * mean c (weighted_ic) or IC
    n_consensus: int  # IC(T_k*): proposals within the inlier threshold under the unrefined T_k*
    margin: float  # 1 - IC of the best hypothesis distinct from T_k* / IC(T_k*) (1 when none is distinct)
    src_rows: torch.Tensor  # (M,) int64 source voxel rows of the labels, highest weight first
    tgt_rows: torch.Tensor  # (M,) int64 target voxel rows
    weights: torch.Tensor  # (M,) float32 in [0, 1], label confidences (descending)
    n_hypotheses: int
    n_candidates: int  # NN pairs within nn_max_distance_m before the top-M cut


def reliable_label_selection(
    src_positions: torch.Tensor,
    tgt_positions: torch.Tensor,
    proposal_src_rows: torch.Tensor,
    proposal_tgt_rows: torch.Tensor,
    proposal_scores: torch.Tensor,
    pair_score: PairScore | None,
    config: RlsConfig,
    generator: torch.Generator | None = None,
) -> RlsResult:
    """Pseudo-labels of one pair from its proposals.

    src_positions (Ms, 3), tgt_positions (Mt, 3): voxel positions in their sensor frames. Proposals are the
    correspondences (proposal_src_rows[i], proposal_tgt_rows[i]) (N,) int64 with scores (N,) >= 0.
    ``pair_score(src_rows, tgt_rows)`` scores the final NN pairs (DCRM's c); when None, the weight is
    1 - d / nn_max_distance_m of the NN distance d under T_k*. ``generator`` (a torch.Generator on any device;
    seed 0 when None) draws the NN source voxels and any SC2-PCR subsample.
    """
    _check_inputs(src_positions, tgt_positions, proposal_src_rows, proposal_tgt_rows, proposal_scores)
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    src = src_positions[proposal_src_rows]
    tgt = tgt_positions[proposal_tgt_rows]
    scores = proposal_scores.float()
    sc2 = config.sc2
    # 1. hypotheses from the proposals (the best-scored ones when there are more than SC2-PCR takes)
    hypotheses = generate_hypotheses(src, tgt, sc2, weights=scores, generator=gen)
    # 2. weighted inlier count over all proposals; k* the first of the maxima
    counts, score_sums = inlier_counts(hypotheses, src, tgt, sc2.inlier_threshold_m, scores)  # (H,), (H,)
    ic = counts.double()
    if config.weighted_ic:
        mean_c = score_sums / ic.clamp(min=1)
        selection = ic * mean_c
    else:
        selection = ic
    best = int(torch.argmax(selection))
    T = hypotheses.T_target_source[best]
    margin = hypothesis_margin(hypotheses.T_target_source, ic, best)
    if config.refine:
        T = refine(T, src, tgt, sc2.refine_threshold_m, sc2.refine_iterations)
    # 3. NN of random source voxels under T_k*, within range, scored and cut to the top M
    src_rows, tgt_rows, distance = nearest_under_pose(
        src_positions, tgt_positions, T, config.nn_points, config.nn_max_distance_m, gen, config.nn_chunk
    )
    if len(src_rows) == 0:
        raise DegenerateCorrespondences(
            f"no source voxel has a target voxel within {config.nn_max_distance_m} m under the chosen pose"
        )
    if pair_score is None:
        weights = 1.0 - distance / config.nn_max_distance_m
    else:
        weights = pair_score(src_rows, tgt_rows)
        if weights.shape != src_rows.shape:
            raise ValueError(f"pair_score returned shape {tuple(weights.shape)}, expected ({len(src_rows)},)")
    weights = weights.float().clamp(0.0, 1.0)
    order = top_rows(weights, config.num_labels if config.top_m else len(weights), gen)
    return RlsResult(
        T_target_source=T,
        pose_score=float(selection[best]),
        n_consensus=int(ic[best]),
        margin=margin,
        src_rows=src_rows[order],
        tgt_rows=tgt_rows[order],
        weights=weights[order],
        n_hypotheses=len(hypotheses),
        n_candidates=len(src_rows),
    )


def hypothesis_margin(
    T_target_source: torch.Tensor, counts: torch.Tensor, best: int, min_angle_deg: float = 5.0, min_shift_m: float = 1.0
) -> float:
    """1 - counts of the best hypothesis distinct from ``best`` / counts[best], in [0, 1].

    T_target_source (H, 4, 4), counts (H,): distinct means rotated more than ``min_angle_deg`` or shifted more
    than ``min_shift_m`` from hypothesis ``best`` (neighbouring seeds give near-copies of one pose). A pose no
    other hypothesis rivals has margin 1; two equally supported, different poses have margin 0.
    """
    T = T_target_source.double()
    relative = T[best, :3, :3].T @ T[:, :3, :3]  # (H, 3, 3)
    cos = ((relative.diagonal(dim1=1, dim2=2).sum(dim=1) - 1) / 2).clamp(-1.0, 1.0)
    distinct = (torch.rad2deg(torch.arccos(cos)) > min_angle_deg) | (
        torch.linalg.vector_norm(T[:, :3, 3] - T[best, :3, 3], dim=1) > min_shift_m
    )
    top = float(counts[best])
    if top <= 0:
        return 0.0
    rival = float(counts.double()[distinct].max()) if bool(distinct.any()) else 0.0
    return min(max(1.0 - rival / top, 0.0), 1.0)


def nearest_under_pose(
    src_positions: torch.Tensor,
    tgt_positions: torch.Tensor,
    T_target_source: torch.Tensor,
    n_points: int,
    max_distance_m: float,
    generator: torch.Generator,
    chunk: int = 1024,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """3-D nearest target voxel of ``n_points`` random source voxels (all when fewer) moved by T_target_source.

    Returns (src_rows (K,) int64 ascending, tgt_rows (K,) int64, distance (K,) float32) of the pairs closer
    than ``max_distance_m``.
    """
    device = src_positions.device
    n = len(src_positions)
    if n > n_points:
        pick = torch.randperm(n, generator=generator, device=generator.device)[:n_points].to(device)
        rows = torch.sort(pick).values
    else:
        rows = torch.arange(n, device=device)
    T = T_target_source.double()
    origin = tgt_positions.double().mean(dim=0)  # float32 distances around the target centroid
    moved = (src_positions[rows].double() @ T[:3, :3].T + T[:3, 3] - origin).float()
    keys = (tgt_positions.double() - origin).float()
    if device.type == "cpu":
        # a k-d tree: the same nearest neighbours as the exhaustive search below, without its K x N distances
        found = cKDTree(keys.numpy()).query(moved.numpy(), k=1, workers=-1)
        distance = torch.from_numpy(np.asarray(found[0], dtype=np.float32))
        tgt_rows = torch.from_numpy(np.asarray(found[1], dtype=np.int64))
    else:
        dist, nn = [], []
        for first in range(0, len(moved), chunk):
            pairwise = torch.cdist(moved[first : first + chunk], keys, compute_mode="donot_use_mm_for_euclid_dist")
            best = pairwise.min(dim=1)
            dist.append(best.values)
            nn.append(best.indices)
        distance, tgt_rows = torch.cat(dist), torch.cat(nn)
    keep = distance < max_distance_m
    return rows[keep], tgt_rows[keep], distance[keep]


def _check_inputs(
    src_positions: torch.Tensor,
    tgt_positions: torch.Tensor,
    src_rows: torch.Tensor,
    tgt_rows: torch.Tensor,
    scores: torch.Tensor,
) -> None:
    for name, positions in (("source", src_positions), ("target", tgt_positions)):
        if positions.ndim != 2 or positions.shape[1] != 3 or len(positions) == 0:
            raise DegenerateCorrespondences(
                f"{name} positions must be a non-empty (M, 3), got {tuple(positions.shape)}"
            )
    n = len(src_rows)
    if src_rows.shape != (n,) or tgt_rows.shape != (n,) or scores.shape != (n,):
        raise DegenerateCorrespondences(
            f"proposal rows and scores must be three (N,) tensors, got "
            f"{tuple(src_rows.shape)}, {tuple(tgt_rows.shape)}, {tuple(scores.shape)}"
        )
    if n < 3:
        raise DegenerateCorrespondences(f"need at least 3 proposals, got {n}")
    for name, rows, m in (("source", src_rows, len(src_positions)), ("target", tgt_rows, len(tgt_positions))):
        if rows.dtype not in (torch.int64, torch.int32):
            raise DegenerateCorrespondences(f"proposal {name} rows must be int64 or int32, got {rows.dtype}")
        low, high = int(rows.min()), int(rows.max())
        if low < 0 or high >= m:
            raise DegenerateCorrespondences(f"proposal {name} rows must be integers in [0, {m}), got [{low}, {high}]")
    if not bool(torch.isfinite(scores).all()) or bool((scores < 0).any()):
        raise DegenerateCorrespondences("proposal scores must be finite and >= 0")
