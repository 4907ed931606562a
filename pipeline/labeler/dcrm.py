"""DCRM, dual-cue guided re-matching (paper eqs. score, sem_score, ar; METHOD.md "DCRM").

For every source voxel, the K nearest target voxels in (teacher) feature space form its candidate set S_i;
each candidate is scored by c = s_geo * s_sem, the best one is kept (reselection instead of rejection), and a
similarity threshold gives C_hat. The average rank AR of the kept candidates in their feature-space lists
diagnoses how discriminative the feature space is. Both directions (P -> Q and Q -> P) are run: ``candidate_sets``
gives both, ``reselect`` one.

The per-cloud cues (geometric saliency rho, class probabilities with their entropies, unit semantic
embeddings) depend on the geometry and the segmenter only, so they are computed once per cloud
(``cloud_cues``) and reused across SATR's EM iterations, which re-run DCRM with new features.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from pipeline.labeler.inputs import CloudInput, PairInput
from pipeline.labeler.knn import DEFAULT_CHUNK, feature_topk, feature_topk_both

LOG_EPS = 1e-12  # floor inside logarithms of probabilities


class DcrmConfig(BaseModel):
    """DCRM settings; K and k from the paper's supplement, the threshold is ours (the paper gives no value)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    k_candidates: int = Field(5, ge=1, description="K: feature-space nearest neighbours per source voxel")
    saliency_neighbours: int = Field(48, ge=3, description="k: spatial neighbours (the voxel itself included) of rho")
    similarity_threshold: float = Field(
        0.0,
        ge=-1.0,
        le=1.0,
        description="C_hat keeps a reselected pair when the cosine similarity of its two feature vectors is at "
        "least this. The paper: 'applying similarity thresholds [EYOC, INTEGER], we obtain the refined set', "
        "citing the feature-similarity filters of those works, so it acts on feature similarity, not on c. The "
        "value is ours: 0 drops only anti-correlated matches, so reselection never starves the pose search",
    )
    use_geometric: bool = Field(True, description="use s_geo = rho(p) rho(q); off: the factor is 1 (ablation)")
    use_semantic: bool = Field(
        True,
        description="use s_sem; off, or a cloud without F_sem: the factor is 1. Both cues off: c = 1 for every "
        "pair ('no DCRM scores'): reselection keeps the feature nearest neighbour and c weighs nothing after it",
    )
    feature_weight: float = Field(
        0.0,
        ge=0.0,
        description="lambda, beyond the paper: reselection keeps the candidate that maximises c * exp(lambda * s), "
        "s its feature cosine, i.e. c times a softmax over the candidate set at temperature 1 / lambda (L_rerank's "
        "candidate distribution at lambda = 1 / tau). 0: the paper's rule, argmax c; large: the feature nearest "
        "neighbour unless its c is 0. The stored score stays c, which RLS weighs by either way",
    )
    chunk: int = Field(DEFAULT_CHUNK, ge=1, description="query rows per similarity matmul of the top-K search")


# ---------------------------------------------------------------------------------------------------------------
# per-voxel and per-pair cues (pure functions)


def geometric_saliency(positions: torch.Tensor, k: int) -> torch.Tensor:
    """rho = lambda1 / (lambda1 + lambda2 + lambda3), the smallest-eigenvalue share of the local covariance.

    positions (M, 3) -> (M,) float32 in [0, 1/3] on positions' device: ~0 on planes, larger on edges and corners.
    The neighbourhood is the k nearest points (cKDTree, the point itself included; all M when M < k); the
    covariance and its eigenvalues are taken in float64. A degenerate neighbourhood (all points equal) gives 0.
    """
    num_points = len(positions)
    if num_points == 0:
        return positions.new_zeros(0)
    k = min(k, num_points)
    points = positions.detach().cpu().double().numpy()
    _, neighbours = cKDTree(points).query(points, k=k, workers=-1)
    neighbours = torch.from_numpy(np.asarray(neighbours, dtype=np.int64).reshape(num_points, k))
    local = torch.from_numpy(points)[neighbours]  # (M, k, 3)
    centred = local - local.mean(dim=1, keepdim=True)
    covariance = torch.einsum("mki,mkj->mij", centred, centred) / k  # (M, 3, 3)
    eigenvalues = torch.linalg.eigvalsh(covariance).clamp_min(0.0)  # (M, 3) ascending
    total = eigenvalues.sum(dim=1)
    rho = torch.where(total > 0, eigenvalues[:, 0] / total.clamp_min(1e-300), torch.zeros_like(total))
    return rho.float().to(positions.device)


def entropy(probabilities: torch.Tensor) -> torch.Tensor:
    """H(z) = -sum z log z in nats; probabilities (..., C) -> (...)."""
    return -(probabilities * probabilities.clamp_min(LOG_EPS).log()).sum(dim=-1)


def jensen_shannon(prob_p: torch.Tensor, prob_q: torch.Tensor) -> torch.Tensor:
    """JSD(p, q) = (KL(p || m) + KL(q || m)) / 2 with m = (p + q) / 2, in nats (0..log 2); (S, C) -> (S,)."""
    mixture = (prob_p + prob_q) / 2
    log_mixture = mixture.clamp_min(LOG_EPS).log()
    kl_p = (prob_p * (prob_p.clamp_min(LOG_EPS).log() - log_mixture)).sum(dim=-1)
    kl_q = (prob_q * (prob_q.clamp_min(LOG_EPS).log() - log_mixture)).sum(dim=-1)
    return ((kl_p + kl_q) / 2).clamp_min(0.0)


def semantic_score(
    prob_p: torch.Tensor,
    prob_q: torch.Tensor,
    emb_p: torch.Tensor | None = None,
    emb_q: torch.Tensor | None = None,
) -> torch.Tensor:
    """s_sem = w_e * exp(-w_c * JSD(z_p, z_q)) of aligned rows (eq. sem_score).

    prob_p, prob_q (S, C) softmax probabilities; emb_p, emb_q (S, d_sem) embeddings (any scale) -> (S,) in [0, 1].
    w_c = (H(z_p) + H(z_q)) / (2 log C) weighs the divergence up for uncertain predictions; w_e =
    (1 + cos(emb_p, emb_q)) / 2 (1 without embeddings). With C = 1 the divergence is 0 and w_c is taken as 0.
    """
    cosine = None
    if emb_p is not None and emb_q is not None:
        cosine = F.cosine_similarity(emb_p, emb_q, dim=-1, eps=1e-8)
    return _semantic_factor(prob_p, prob_q, entropy(prob_p), entropy(prob_q), cosine)


def _semantic_factor(
    prob_p: torch.Tensor,
    prob_q: torch.Tensor,
    entropy_p: torch.Tensor,
    entropy_q: torch.Tensor,
    cosine: torch.Tensor | None,
) -> torch.Tensor:
    """s_sem from the probabilities (S, C), their entropies (S,) and the embedding cosines (S,) or None."""
    num_classes = prob_p.shape[-1]
    divergence = jensen_shannon(prob_p, prob_q)
    if num_classes > 1:
        confidence_weight = (entropy_p + entropy_q) / (2 * math.log(num_classes))
    else:
        confidence_weight = torch.zeros_like(divergence)
    score = torch.exp(-confidence_weight * divergence)
    return score if cosine is None else score * (1 + cosine) / 2


@dataclass(frozen=True, eq=False)
class CloudCues:
    """What DCRM needs of one cloud besides its features; computed once per cloud by ``cloud_cues``."""

    saliency: torch.Tensor | None  # (M,) float32 rho; None when the geometric cue is off
    probabilities: torch.Tensor | None  # (M, C) float32 softmax of F_sem; None without semantics / cue off
    embeddings: torch.Tensor | None  # (M, d_sem) float32 unit F_sem embeddings; None likewise
    entropies: torch.Tensor | None = None  # (M,) float32 H(z); computed from probabilities when None

    @property
    def has_semantics(self) -> bool:
        return self.probabilities is not None

    def rows(self, index: torch.Tensor) -> CloudCues:
        """The cues of the voxels ``index`` (R,) int64, in that order."""

        def pick(values: torch.Tensor | None) -> torch.Tensor | None:
            return None if values is None else values[index]

        return CloudCues(pick(self.saliency), pick(self.probabilities), pick(self.embeddings), pick(self.entropies))


def cloud_cues(cloud: CloudInput, config: DcrmConfig) -> CloudCues:
    """Saliency of ``cloud.positions`` (the scan cache's when its k is the config's) and its semantic outputs,
    as the config's switches ask."""
    saliency = None
    if config.use_geometric:
        precomputed = cloud.saliency is not None and cloud.saliency_neighbours == config.saliency_neighbours
        saliency = cloud.saliency if precomputed else geometric_saliency(cloud.positions, config.saliency_neighbours)
    probabilities = embeddings = None
    if config.use_semantic and cloud.has_semantics:
        assert cloud.sem_probabilities is not None and cloud.sem_embeddings is not None
        probabilities = cloud.sem_probabilities.float()
        embeddings = F.normalize(cloud.sem_embeddings.float(), dim=1, eps=1e-8)
    entropies = None if probabilities is None else entropy(probabilities)
    return CloudCues(saliency=saliency, probabilities=probabilities, embeddings=embeddings, entropies=entropies)


@dataclass(frozen=True, eq=False)
class PairCues:
    """The cues of a source and a target cloud; ``score`` gives c for any (source row, target row) pairs."""

    source: CloudCues
    target: CloudCues

    def reversed(self) -> PairCues:
        """The cues of the Q -> P direction."""
        return PairCues(source=self.target, target=self.source)

    def score(self, src_rows: torch.Tensor, tgt_rows: torch.Tensor) -> torch.Tensor:
        """c = s_geo * s_sem of pairs (src_rows (S,), tgt_rows (S,) int64) -> (S,) float32 (eq. score)."""
        return pair_score(self.source, self.target, src_rows, tgt_rows)


def pair_cues(pair: PairInput, config: DcrmConfig) -> PairCues:
    return PairCues(source=cloud_cues(pair.source, config), target=cloud_cues(pair.target, config))


def pair_score(
    source: CloudCues, target: CloudCues, src_rows: torch.Tensor, tgt_rows: torch.Tensor, chunk: int = 1 << 16
) -> torch.Tensor:
    """c = s_geo * s_sem of the pairs (src_rows[i], tgt_rows[i]); (S,) int64 each -> (S,) float32.

    s_geo = rho(p) rho(q); s_sem as in ``semantic_score``. A cue missing on either side contributes a factor 1,
    so with both cues off every pair scores 1. Pairs are scored in blocks of ``chunk`` (memory: chunk x d_sem).
    ``CloudCues.embeddings`` must be unit rows (``cloud_cues`` makes them so).
    """
    score = torch.ones(len(src_rows), dtype=torch.float32, device=src_rows.device)
    saliencies = _saliencies(source, target)
    if saliencies is not None:
        score = score * saliencies[0][src_rows] * saliencies[1][tgt_rows]
    semantics = _semantic_inputs(source, target)
    if semantics is not None:
        prob_src, prob_tgt, entropy_src, entropy_tgt = semantics
        semantic = torch.empty_like(score)
        for first in range(0, len(src_rows), chunk):
            rows_p, rows_q = src_rows[first : first + chunk], tgt_rows[first : first + chunk]
            cosine = None
            if source.embeddings is not None and target.embeddings is not None:
                # unit embeddings: the cosine is a row-wise dot product
                cosine = (source.embeddings[rows_p] * target.embeddings[rows_q]).sum(dim=1)
            semantic[first : first + chunk] = _semantic_factor(
                prob_src[rows_p], prob_tgt[rows_q], entropy_src[rows_p], entropy_tgt[rows_q], cosine
            )
        score = score * semantic
    return score


def candidate_scores(source: CloudCues, target: CloudCues, candidates: torch.Tensor, chunk: int = 8192) -> torch.Tensor:
    """c of every query row i against its candidates: candidates (M, K) int64 target rows -> (M, K) float32.

    The same values as ``pair_score`` on the flattened pairs, without repeating the query rows (each query's
    embedding is gathered once); ``chunk`` queries at a time (memory: chunk x K x d_sem).
    """
    num_queries, k = candidates.shape
    score = torch.ones((num_queries, k), dtype=torch.float32, device=candidates.device)
    saliencies = _saliencies(source, target)
    if saliencies is not None:
        score = score * saliencies[0][:, None] * saliencies[1][candidates]
    semantics = _semantic_inputs(source, target)
    if semantics is not None:
        prob_src, prob_tgt, entropy_src, entropy_tgt = semantics
        for first in range(0, num_queries, chunk):
            rows = slice(first, first + chunk)
            block = candidates[rows]  # (B, K)
            cosine = None
            if source.embeddings is not None and target.embeddings is not None:
                cosine = torch.einsum("bd,bkd->bk", source.embeddings[rows], target.embeddings[block])
            prob_p = prob_src[rows][:, None, :].expand(-1, k, -1)
            entropy_p = entropy_src[rows][:, None].expand(-1, k)
            score[rows] = score[rows] * _semantic_factor(prob_p, prob_tgt[block], entropy_p, entropy_tgt[block], cosine)
    return score


def _saliencies(source: CloudCues, target: CloudCues) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(rho of source, rho of target) when s_geo applies (both sides carry rho); None: the factor is 1."""
    if source.saliency is None or target.saliency is None:
        return None
    return source.saliency, target.saliency


def _semantic_inputs(
    source: CloudCues, target: CloudCues
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """(probabilities, probabilities, entropies, entropies) of source and target when s_sem applies (both sides
    carry F_sem), the entropies computed where the cues do not hold them; None: the factor is 1."""
    if source.probabilities is None or target.probabilities is None:
        return None
    entropy_src = source.entropies if source.entropies is not None else entropy(source.probabilities)
    entropy_tgt = target.entropies if target.entropies is not None else entropy(target.probabilities)
    return source.probabilities, target.probabilities, entropy_src, entropy_tgt


# ---------------------------------------------------------------------------------------------------------------
# reselection


@dataclass(frozen=True, eq=False)
class DcrmMatches:
    """C_hat of one direction with its candidate sets S_hat. "src" is the direction's query cloud: for the
    backward (Q -> P) direction src_rows index the target cloud Q and tgt_rows the source cloud P."""

    src_rows: torch.Tensor  # (S,) int64 query rows kept in C_hat
    tgt_rows: torch.Tensor  # (S,) int64 the reselected match of each
    ranks: torch.Tensor  # (S,) int64 1..K, the match's place in the query's feature-space list
    scores: torch.Tensor  # (S,) float32 c of the match
    similarities: torch.Tensor  # (S,) float32 feature cosine of the match
    candidates: torch.Tensor  # (S, K) int64 feature-space top-K of each query, most similar first
    candidate_scores: torch.Tensor  # (S, K) float32 c of every candidate
    num_queries: int  # query voxels before the threshold (|S_i| sets built)

    @property
    def num_matches(self) -> int:
        return len(self.src_rows)

    def take(self, keep: torch.Tensor, num_queries: int | None = None) -> DcrmMatches:
        """The matches at ``keep`` (indices or a bool mask over the matches), of ``num_queries`` queries (default:
        this pass's)."""
        return DcrmMatches(
            src_rows=self.src_rows[keep],
            tgt_rows=self.tgt_rows[keep],
            ranks=self.ranks[keep],
            scores=self.scores[keep],
            similarities=self.similarities[keep],
            candidates=self.candidates[keep],
            candidate_scores=self.candidate_scores[keep],
            num_queries=self.num_queries if num_queries is None else num_queries,
        )

    def of_queries(self, query_rows: torch.Tensor) -> DcrmMatches:
        """The matches of the queries ``query_rows`` (Q,) int64 only: what a pass that queried just them gives (each
        query's reselection depends on nothing else), for rows in the order of ``src_rows`` (ascending after a
        pass over every voxel, as sampled query rows are)."""
        return self.take(torch.isin(self.src_rows, query_rows), len(query_rows))

    def nearest(self, num_rows: int) -> torch.Tensor:
        """(num_rows,) int64: the first candidate (the feature nearest neighbour) of each query row kept in C_hat,
        -1 for the other rows of the query cloud."""
        nearest = torch.full((num_rows,), -1, dtype=torch.int64, device=self.src_rows.device)
        nearest[self.src_rows] = self.candidates[:, 0]
        return nearest

    @property
    def average_rank(self) -> float:
        """AR of this direction (eq. ar); NaN when C_hat is empty."""
        return float(self.ranks.double().mean()) if self.num_matches else float("nan")


@dataclass(frozen=True, eq=False)
class DcrmResult:
    forward: DcrmMatches  # P -> Q: src_rows index the source cloud
    backward: DcrmMatches  # Q -> P: src_rows index the target cloud
    average_rank: float  # AR over the pairs of both directions together; NaN when both are empty

    def of_queries(self, query_rows: tuple[torch.Tensor, torch.Tensor]) -> DcrmResult:
        """The matches of the queries (source rows, target rows) only (``DcrmMatches.of_queries``)."""
        forward, backward = self.forward.of_queries(query_rows[0]), self.backward.of_queries(query_rows[1])
        return DcrmResult(forward=forward, backward=backward, average_rank=average_rank([forward, backward]))

    def proposals(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """C_tilde as (source rows, target rows, c), both directions united, a pair found twice kept once."""
        src = torch.cat([self.forward.src_rows, self.backward.tgt_rows])
        tgt = torch.cat([self.forward.tgt_rows, self.backward.src_rows])
        score = torch.cat([self.forward.scores, self.backward.scores])
        key = src * (int(tgt.max()) + 1 if len(tgt) else 1) + tgt
        _, inverse = torch.unique(key, return_inverse=True)
        first = torch.full((int(inverse.max()) + 1 if len(inverse) else 0,), len(key), device=key.device)
        first = first.scatter_reduce(0, inverse, torch.arange(len(key), device=key.device), reduce="amin")
        return src[first], tgt[first], score[first]


def reselect(
    features_src: torch.Tensor,
    features_tgt: torch.Tensor,
    cues: PairCues,
    config: DcrmConfig,
    query_rows: torch.Tensor | None = None,
) -> DcrmMatches:
    """One direction of DCRM: top-K candidates by feature similarity, the best by c (by c exp(lambda s) with
    ``feature_weight`` lambda > 0), then the threshold.

    features_src (M, d), features_tgt (N, d), L2-normalised (cosine = dot product). ``query_rows`` (Q,) int64
    limits the queries to those source rows (default: all M); candidates are always searched among all N. Ties in
    c keep the candidate most similar in feature space, so with both cues off this is the feature nearest neighbour.
    """
    k = min(config.k_candidates, len(features_tgt))
    queries = features_src if query_rows is None else features_src[query_rows]
    similarities, candidates = feature_topk(queries, features_tgt, k, chunk=config.chunk)  # (Q, K)
    return _choose(similarities, candidates, cues, config, query_rows)


def _choose(
    similarities: torch.Tensor,
    candidates: torch.Tensor,
    cues: PairCues,
    config: DcrmConfig,
    query_rows: torch.Tensor | None,
) -> DcrmMatches:
    """``reselect`` given the top-K search: similarities, candidates (Q, K) of the queries ``query_rows`` (Q,)
    (None: every source row)."""
    num_queries = len(candidates)
    if query_rows is None:
        query_rows = torch.arange(num_queries, device=candidates.device)
        query_cues = cues.source
    else:
        query_cues = cues.source.rows(query_rows)
    scores = candidate_scores(query_cues, cues.target, candidates)  # c of all Q x K pairs
    criterion = scores
    if config.feature_weight > 0:  # log(c exp(lambda s)); c = 0 gives -inf, kept only when all of a row are 0
        criterion = scores.log() + config.feature_weight * similarities
    best = torch.argmax(criterion, dim=1)  # the first maximum: the most similar among equal criteria
    chosen_similarity = similarities.gather(1, best[:, None])[:, 0]
    keep = torch.nonzero(chosen_similarity >= config.similarity_threshold).flatten()
    return DcrmMatches(
        src_rows=query_rows[keep],
        tgt_rows=candidates[keep, best[keep]],
        ranks=best[keep] + 1,
        scores=scores[keep, best[keep]],
        similarities=chosen_similarity[keep],
        candidates=candidates[keep],
        candidate_scores=scores[keep],
        num_queries=num_queries,
    )


def candidate_sets(
    features_src: torch.Tensor,
    features_tgt: torch.Tensor,
    cues: PairCues,
    config: DcrmConfig,
    query_rows: tuple[torch.Tensor, torch.Tensor] | None = None,
    known: DcrmResult | None = None,
) -> DcrmResult:
    """DCRM in both directions on the given features (teacher or refined, L2-normalised), cues precomputed: each
    query's candidate set S_i (its top K in feature space), their c, and the candidate reselection keeps.

    ``query_rows`` (source rows, target rows) limits the queries of the two directions (SATR's sampled E-steps).
    With ``known``, the result on these features for ``query_rows``, the queries are every voxel: reselection
    treats each query on its own, so only the rows outside ``query_rows`` are searched and merged with it (SATR's
    last sampled E-step, reused by the final pass). The two directions' top-K searches are one
    ``feature_topk_both``: one pass over the similarities when the queries cover most of both clouds.
    """
    if known is not None:
        if query_rows is None:
            raise ValueError("known needs the query_rows it was computed for")
        others = (_other_rows(query_rows[0], len(features_src)), _other_rows(query_rows[1], len(features_tgt)))
        rest = candidate_sets(features_src, features_tgt, cues, config, others)
        return _result(_merge(known.forward, rest.forward), _merge(known.backward, rest.backward))
    rows_src, rows_tgt = query_rows if query_rows is not None else (None, None)
    k = config.k_candidates
    with torch.no_grad():
        if k > min(len(features_src), len(features_tgt)):  # a cloud of fewer than K voxels: K differs by direction
            forward = reselect(features_src, features_tgt, cues, config, rows_src)
            backward = reselect(features_tgt, features_src, cues.reversed(), config, rows_tgt)
        else:
            (sim_f, cand_f), (sim_b, cand_b) = feature_topk_both(
                features_src, features_tgt, k, rows_src, rows_tgt, config.chunk
            )
            forward = _choose(sim_f, cand_f, cues, config, rows_src)
            backward = _choose(sim_b, cand_b, cues.reversed(), config, rows_tgt)
    return _result(forward, backward)


def _result(forward: DcrmMatches, backward: DcrmMatches) -> DcrmResult:
    return DcrmResult(forward=forward, backward=backward, average_rank=average_rank([forward, backward]))


def _other_rows(rows: torch.Tensor, num_rows: int) -> torch.Tensor:
    """(num_rows - R,) int64 ascending: the rows of 0..num_rows-1 not in ``rows`` (R,)."""
    outside = torch.ones(num_rows, dtype=torch.bool, device=rows.device)
    outside[rows] = False
    return torch.nonzero(outside).flatten()


def _merge(first: DcrmMatches, second: DcrmMatches) -> DcrmMatches:
    """The matches of two disjoint sets of query rows as those of their union, by ascending query row."""
    order = torch.argsort(torch.cat([first.src_rows, second.src_rows]))

    def joined(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.cat([a, b])[order]

    return DcrmMatches(
        src_rows=joined(first.src_rows, second.src_rows),
        tgt_rows=joined(first.tgt_rows, second.tgt_rows),
        ranks=joined(first.ranks, second.ranks),
        scores=joined(first.scores, second.scores),
        similarities=joined(first.similarities, second.similarities),
        candidates=joined(first.candidates, second.candidates),
        candidate_scores=joined(first.candidate_scores, second.candidate_scores),
        num_queries=first.num_queries + second.num_queries,
    )


def dcrm(pair: PairInput, config: DcrmConfig, cues: PairCues | None = None) -> DcrmResult:
    """``candidate_sets`` on the teacher's features of ``pair``; pass ``cues`` to reuse saliency and semantics."""
    return candidate_sets(pair.source.features, pair.target.features, cues or pair_cues(pair, config), config)


def average_rank(matches: list[DcrmMatches]) -> float:
    """AR (eq. ar) over all selected pairs of the given directions / pairs together; NaN when none."""
    ranks = [m.ranks for m in matches if m.num_matches]
    return float(torch.cat(ranks).double().mean()) if ranks else float("nan")


# ---------------------------------------------------------------------------------------------------------------
# monitoring against ground truth (never used for labeling)


def ground_truth_hits(
    matches: DcrmMatches,
    positions_src: torch.Tensor,
    positions_tgt: torch.Tensor,
    T_tgt_src: np.ndarray | torch.Tensor,
    radius_m: float = 0.3,
) -> torch.Tensor:
    """(S, K) bool: candidate k of kept query i lies within ``radius_m`` of T_tgt_src applied to the query.

    positions_src (M, 3) of the direction's query cloud, positions_tgt (N, 3) of its candidate cloud, T_tgt_src
    (4, 4) the ground-truth pose from the query frame to the candidate frame (for ``DcrmResult.backward`` pass
    the inverse of T_target_source). Default radius 0.3 m: the supplement's rho_K statistic.
    """
    T = torch.as_tensor(T_tgt_src, dtype=torch.float64, device=positions_src.device)
    query = positions_src[matches.src_rows].double() @ T[:3, :3].T + T[:3, 3]  # (S, 3) in the target frame
    candidate_positions = positions_tgt[matches.candidates].double()  # (S, K, 3)
    return (candidate_positions - query[:, None, :]).norm(dim=2) <= radius_m


def inlier_ratio(
    matches: DcrmMatches,
    positions_src: torch.Tensor,
    positions_tgt: torch.Tensor,
    T_tgt_src: np.ndarray | torch.Tensor,
    radius_m: float = 0.3,
) -> float:
    """Share of C_hat whose reselected match lies within ``radius_m`` of the true position; NaN when empty."""
    if not matches.num_matches:
        return float("nan")
    hits = ground_truth_hits(matches, positions_src, positions_tgt, T_tgt_src, radius_m)
    chosen = hits.gather(1, (matches.ranks - 1)[:, None])[:, 0]
    return float(chosen.double().mean())


def average_rank_gt(
    matches: DcrmMatches,
    positions_src: torch.Tensor,
    positions_tgt: torch.Tensor,
    T_tgt_src: np.ndarray | torch.Tensor,
    radius_m: float = 0.3,
) -> float:
    """AR_gt: the mean rank (1..K) of the first ground-truth inlier in each candidate list, over the pairs of
    C_hat whose candidate set holds one (the paper's "AR restricted to correspondences whose ground-truth
    inliers appear within the candidate set"); NaN when none does. Monitoring only: it takes the GT pose."""
    if not matches.num_matches:
        return float("nan")
    hits = ground_truth_hits(matches, positions_src, positions_tgt, T_tgt_src, radius_m)
    has_hit = hits.any(dim=1)
    if not bool(has_hit.any()):
        return float("nan")
    first_hit = torch.argmax(hits[has_hit].to(torch.int8), dim=1) + 1  # first True along K
    return float(first_hit.double().mean())
