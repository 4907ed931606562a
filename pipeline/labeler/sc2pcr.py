"""SC2-PCR (Chen et al., CVPR 2022) as batched torch: second-order spatial compatibility hypotheses.

The stages, each a function of tensors on any device (the device of the inputs):

1. ``compatibility``: C_ij = | ||p_i - p_j|| - ||q_i - q_j|| |, SC = clamp(1 - C^2 / d^2, 0), hard = C < d,
   hard_tight = C < d / 2 (dense N x N), and the source pairs within the NMS radius, all from one pass of
   distances (a fused numba kernel on the CPU, cache-sized torch row blocks elsewhere).
2. ``pick_seeds``: the leading eigenvector of SC by power iteration (over SC's positive entries alone on the CPU
   where most are zero, ``sc_leading_eigenvector``), then non-maximum suppression among those source pairs; the
   ``seed_ratio * N`` best are seeds.
3. ``second_order_compatibility``: SC2 = (hard_tight[seeds] @ hard_tight) * hard[seeds], the seeds' rows only,
   exact: popcounts of bit-packed rows on the CPU (an int8 product with int32 counts, ``common_neighbours``,
   where hard is dense and the CPU has int8 dot-product instructions), a float32 product elsewhere.
4. ``generate_hypotheses``: every seed grows to its k1 most SC2-compatible correspondences, re-ranked to k2 by
   the local SC2 inside that set; a weighted SVD (weights: leading eigenvector of the local SC) per seed. The
   sets' local hard / SC are read from the global matrices.
5. ``consensus`` / ``best_hypothesis``: the hypothesis with most inliers, refined by weighted SVD on its inliers
   under a looser threshold (``refine``), as the reference's ``post_refinement``.

Degenerate input (fewer than 3 correspondences, NaN / inf, identical or collinear points on either side)
raises ``DegenerateCorrespondences`` (a ``ValueError``) naming the cause, before any heavy tensor work; a
labeler turns it into a failed row. Numerics: compatibilities in float32 on centred coordinates with exact
(non-matmul) pairwise distances; every pose is float64.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import torch
from pydantic import BaseModel, ConfigDict, Field

from pipeline.kernels import thread_scratch
from pipeline.labeler.sc2pcr_cpu import (
    PositiveEntries,
    compatibility_cpu,
    consensus_counts_cpu,
    second_order_sparse_cpu,
)

_BLOCK_ELEMENTS = 1 << 21  # float32 entries per block of the N x N first-order work (8 MB)
_SPARSE_BELOW = 0.25  # hard entries share below which bit-packed SC2 beats the VNNI int8 product (1 thread)
_DENSITY_SAMPLE_ROWS = 128  # seed rows that estimate that share
_SPARSE_SC_BELOW = 0.15  # positive SC share below which the power iteration reads SC's positive entries alone


class DegenerateCorrespondences(ValueError):
    """The correspondences cannot define a rigid transform; the message says why."""


class Sc2PcrConfig(BaseModel):
    """SC2-PCR with KITTI settings of the reference implementation (ZhiChen902/SC2-PCR, config_KITTI.json).

    Sources: inlier_threshold 0.6, ratio 0.2, k1 30, k2 20 and max_points 8000 from config_KITTI.json; the
    1.2 m / 20-iteration refinement from ``post_refinement`` (its KITTI branch). d_thre and nms_radius: the
    reference's current config_KITTI.json has d_thre 0.1 and nms_radius 0.6 (METHOD.md's values); the 0.6 /
    0.1 used here are those of its older version of that file. On real pairs both settings give the same poses
    and the same times, so the defaults stay. Power iteration: METHOD.md's 20 (the reference config says 10;
    both stop early once the vector converges, so 20 only matters where 10 has not converged).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    inlier_threshold_m: float = Field(0.6, gt=0, description="residual below which a correspondence is an inlier")
    compatibility_m: float = Field(0.6, gt=0, description="d: length-difference scale of SC (d_thre)")
    power_iterations: int = Field(20, ge=1, description="power-iteration steps of the leading eigenvectors")
    nms_radius_m: float = Field(0.1, ge=0, description="seeds: non-maximum suppression radius among source points")
    seed_ratio: float = Field(0.2, gt=0, le=1, description="at most this share of the correspondences are seeds")
    k1: int = Field(30, ge=3, description="first-stage consensus set size per seed")
    k2: int = Field(20, ge=3, description="second-stage (re-ranked) consensus set size per seed")
    max_correspondences: int = Field(8000, ge=3, description="larger inputs are subsampled (see generate_hypotheses)")
    refine_threshold_m: float = Field(1.2, gt=0, description="inlier threshold of the final refinement")
    refine_iterations: int = Field(20, ge=0, description="refinement rounds at most (0: no refinement)")
    chunk_rows: int = Field(
        1024, ge=1, description="rows per block of the N x N work; 1024 x 8000 float32 blocks are 33 MB each"
    )


@dataclass(frozen=True)
class Compatibility:
    """First-order spatial compatibility of N correspondences."""

    sc: torch.Tensor  # (N, N) float32 clamp(1 - C^2 / d^2, 0)
    hard: torch.Tensor  # (N, N) bool C < d
    hard_tight: torch.Tensor  # (N, N) bool C < d / 2
    source_near: torch.Tensor  # (E, 2) int64 rows (i, j), i != j, with ||p_i - p_j|| < near_radius_m
    sc_positive: torch.Tensor | None = None  # (N,) int64 positive SC entries per row (the fused CPU pass counts them)


@dataclass(frozen=True)
class Hypotheses:
    """One rigid transform per seed."""

    T_target_source: torch.Tensor  # (H, 4, 4) float64
    seed_rows: torch.Tensor  # (H,) int64 input rows of the seeds
    used_rows: torch.Tensor  # (N',) int64 input rows that entered (all of them unless subsampled)

    def __len__(self) -> int:
        return len(self.seed_rows)


@dataclass(frozen=True)
class Sc2PcrResult:
    T_target_source: torch.Tensor  # (4, 4) float64, the refined best hypothesis
    inlier_mask: torch.Tensor  # (N,) bool over the input rows: residual < inlier_threshold_m under the result
    n_inliers: int
    best_hypothesis: int  # row of ``hypotheses`` that won the inlier count (before refinement)
    hypotheses: Hypotheses


def check_correspondences(src: torch.Tensor, tgt: torch.Tensor) -> None:
    """Raise DegenerateCorrespondences unless src, tgt are finite (N, 3), N >= 3, neither side collinear."""
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != tgt.shape:
        raise DegenerateCorrespondences(
            f"need two (N, 3) tensors of one shape, got {tuple(src.shape)}, {tuple(tgt.shape)}"
        )
    if len(src) < 3:
        raise DegenerateCorrespondences(f"need at least 3 correspondences, got {len(src)}")
    for name, points in (("source", src), ("target", tgt)):
        bad = int((~torch.isfinite(points).all(dim=1)).sum())
        if bad:
            raise DegenerateCorrespondences(f"{bad} of {len(points)} {name} points are NaN or infinite")
        centred = points.double() - points.double().mean(dim=0)
        sv = torch.linalg.svdvals(centred)  # spread along the principal axes, descending
        scale = float(sv[0])
        if scale < 1e-9:
            raise DegenerateCorrespondences(f"all {len(points)} {name} points are identical")
        if float(sv[1]) < 1e-6 * scale:
            raise DegenerateCorrespondences(f"the {len(points)} {name} points are collinear")


def _distances(a: torch.Tensor, b_t: torch.Tensor, out: torch.Tensor, scratch: torch.Tensor) -> torch.Tensor:
    """out[i, j] = ||a_i - b_j|| for a (R, 3) and b_t (3, N), coordinate by coordinate (exact, no matmul)."""
    torch.sub(a[:, 0:1], b_t[0], out=out).square_()
    for axis in (1, 2):
        torch.sub(a[:, axis : axis + 1], b_t[axis], out=scratch)
        out.addcmul_(scratch, scratch)
    return out.sqrt_()


def compatibility(
    src: torch.Tensor,
    tgt: torch.Tensor,
    d: float,
    near_radius_m: float = 0.0,
    block_rows: int | None = None,
    fused: bool | None = None,
    reuse: bool = False,
) -> Compatibility:
    """SC, hard and hard_tight of correspondences src[i] <-> tgt[i], (N, 3) each, and the source pairs closer
    than ``near_radius_m`` (the seeds' NMS neighbourhoods, taken from the same source distances).

    Float32 on centred coordinates. ``fused`` (default: on the CPU) is one numba pass over the pairs
    (``sc2pcr_cpu``); otherwise torch in blocks of ``block_rows`` rows (default: about 2 M entries per
    block), each block's distances and length differences computed once for all four outputs. ``reuse``: the
    fused pass writes the (N, N) outputs into this thread's reusable memory (``pipeline.kernels.ScratchMemory``),
    valid until the next such call.
    """
    src32 = (src - src.mean(dim=0)).float()  # centring keeps float32 distances exact to ~1e-5 m
    tgt32 = (tgt - tgt.mean(dim=0)).float()
    n, device = len(src32), src.device
    if fused is None:
        fused = device.type == "cpu"
    if fused:
        return Compatibility(*compatibility_cpu(src32, tgt32, d, near_radius_m, thread_scratch() if reuse else None))
    src_t, tgt_t = src32.T.contiguous(), tgt32.T.contiguous()
    sc = torch.empty((n, n), dtype=torch.float32, device=device)
    hard = torch.empty((n, n), dtype=torch.bool, device=device)
    tight = torch.empty((n, n), dtype=torch.bool, device=device)
    rows = block_rows or max(8, _BLOCK_ELEMENTS // max(n, 1))
    cross, target, scratch = (torch.empty((rows, n), dtype=torch.float32, device=device) for _ in range(3))
    near, one = [], torch.ones((), dtype=torch.float32, device=device)
    for first in range(0, n, rows):
        block = slice(first, min(first + rows, n))
        k = block.stop - block.start
        c, t, tmp = cross[:k], target[:k], scratch[:k]
        _distances(src32[block], src_t, c, tmp)
        if near_radius_m > 0:
            near.append(torch.nonzero(c < near_radius_m) + torch.tensor([first, 0], device=device))
        c.sub_(_distances(tgt32[block], tgt_t, t, tmp)).abs_()
        torch.lt(c, d, out=hard[block])
        torch.lt(c, d / 2, out=tight[block])
        torch.addcmul(one, c, c, value=-1.0 / d**2, out=sc[block]).clamp_(min=0.0)
    source_near = torch.cat(near) if near else torch.zeros((0, 2), dtype=torch.int64, device=device)
    source_near = source_near[source_near[:, 0] != source_near[:, 1]]  # a row is no neighbour of itself
    return Compatibility(sc, hard, tight, source_near)


def leading_eigenvector(M: torch.Tensor, iterations: int) -> torch.Tensor:
    """Power iteration from the ones vector: (B, n, n) or (n, n) non-negative -> (B, n) or (n,), unit norm.

    Stops early once the vector no longer changes (torch.allclose), as the reference does.
    """
    batched = M.ndim == 3
    mat = M if batched else M[None]
    vec = _power_iteration(
        lambda v: torch.bmm(mat, v[..., None])[..., 0], (mat.shape[0], mat.shape[1]), mat, iterations
    )
    return vec if batched else vec[0]


def sc_leading_eigenvector(compat: Compatibility, iterations: int, reuse: bool = False) -> torch.Tensor:
    """(N,) ``leading_eigenvector`` of compat.sc, from its positive entries alone where the fused CPU pass counted
    them and fewer than ``_SPARSE_SC_BELOW`` of the entries are positive (most correspondences outliers).

    The sparse product sums in float64, the dense one is MKL's float32: the two agree to float32 rounding.
    ``reuse``: the positive entries go into this thread's reusable memory (``pipeline.kernels.ScratchMemory``).
    """
    n, counts = len(compat.sc), compat.sc_positive
    if counts is None or int(counts.sum()) >= _SPARSE_SC_BELOW * n * n:
        return leading_eigenvector(compat.sc, iterations)
    positive = PositiveEntries(compat.sc, counts, thread_scratch() if reuse else None)
    return _power_iteration(lambda v: (positive @ v[0])[None], (1, n), compat.sc, iterations)[0]


def _power_iteration(
    product: Callable[[torch.Tensor], torch.Tensor], shape: tuple[int, int], like: torch.Tensor, iterations: int
) -> torch.Tensor:
    """(B, n) unit vectors v <- M v / |M v| from ones, ``product`` (B, n) -> (B, n) being M v; stops early
    once v no longer changes (torch.allclose)."""
    vec = torch.ones(shape, dtype=like.dtype, device=like.device)
    for _ in range(iterations):
        nxt = product(vec)
        nxt = nxt / (torch.linalg.vector_norm(nxt, dim=1, keepdim=True) + 1e-6)
        converged = torch.allclose(nxt, vec)
        vec = nxt
        if converged:
            break
    return vec


def pick_seeds(scores: torch.Tensor, source_near: torch.Tensor, max_seeds: int) -> torch.Tensor:
    """(S,) int64 seed rows: local maxima of ``scores`` (N,) among their ``source_near`` (E, 2) neighbours.

    As the reference: rows are ranked by score * is_local_max, so when fewer than ``max_seeds`` rows are local
    maxima the rest are filled with the remaining rows (score 0 ties keep input order).
    """
    row, neighbour = source_near[:, 0], source_near[:, 1]
    is_max = torch.ones_like(scores, dtype=torch.bool)
    is_max[row[scores[neighbour] > scores[row]]] = False  # a neighbour scores higher
    ranked = torch.argsort(scores * is_max, descending=True, stable=True)
    return ranked[:max_seeds]


@functools.cache
def fast_int8_products() -> bool:
    """Whether this CPU has the int8 dot-product instructions (AVX-512 VNNI, AMX) torch's int8 product runs on.

    Without them ``torch._int_mm`` falls back to a scalar loop: on an AVX2-only AMD EPYC, 85 s for 800 seed rows
    x 8000 x 8000, where the bit-packed counts take 0.10-0.15 s at any density (2 threads).
    """
    return any(getattr(torch.cpu, name, lambda: False)() for name in ("_is_vnni_supported", "_is_amx_tile_supported"))


def common_neighbours(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(R, N) int32 a @ b of boolean a (R, K) and b (K, N): exact counts, as an int8 product on the CPU.

    Int8 products accumulate in int32 (exact); elsewhere float32 (exact below 2^24 = 16.7 M rows).
    """
    if a.device.type == "cpu":
        return torch._int_mm(a.view(torch.int8), b.view(torch.int8))
    return (a.float() @ b.float()).int()


def second_order_compatibility(
    hard: torch.Tensor,
    hard_tight: torch.Tensor,
    rows: torch.Tensor,
    chunk: int = 1024,
    sparse: bool | None = None,
    reuse: bool = False,
) -> torch.Tensor:
    """SC2[rows] = (hard_tight[rows] @ hard_tight) * hard[rows]: (S, N) float32 common tight neighbours.

    hard, hard_tight (N, N) bool; only the S requested rows are computed. ``sparse`` (default: on the CPU, unless
    it has fast int8 products and at least a quarter of hard[rows] is set, as with mostly-inlier correspondences)
    counts bit-packed rows only where hard is set; otherwise the dense exact product, ``chunk`` rows at a time.
    Both give the same counts. ``reuse``: the bit-packed counts go into this thread's reusable memory
    (``pipeline.kernels.ScratchMemory``), valid until its next use.
    """
    if sparse is None:
        sparse = hard.device.type == "cpu"
        if sparse and fast_int8_products():
            sample = hard[rows[:_DENSITY_SAMPLE_ROWS]]
            sparse = int(torch.count_nonzero(sample)) < _SPARSE_BELOW * sample.numel()
    if sparse:
        return second_order_sparse_cpu(hard, hard_tight, rows, thread_scratch() if reuse else None)
    out = torch.empty((len(rows), hard.shape[1]), dtype=torch.float32, device=hard.device)
    tight = hard_tight.contiguous()
    for first in range(0, len(rows), chunk):
        r = rows[first : first + chunk]
        torch.mul(common_neighbours(tight[r], tight), hard[r], out=out[first : first + chunk])
    return out


def weighted_svd(src: torch.Tensor, tgt: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Weighted Kabsch: the (B, 4, 4) float64 T minimising sum_k w_k ||R src_k + t - tgt_k||^2 per batch.

    src, tgt (B, K, 3) or (K, 3) (then the result is (4, 4)); weights (B, K) or (K,), >= 0, need not sum to 1
    (all zero gives some rotation, never NaN). A reflection (det < 0) is turned into the nearest rotation.
    """
    squeeze = src.ndim == 2
    a = (src[None] if squeeze else src).double()
    b = (tgt[None] if squeeze else tgt).double()
    w = torch.ones(a.shape[:2], dtype=torch.float64, device=a.device) if weights is None else weights.double()
    w = w[None] if squeeze and w.ndim == 1 else w
    w = w / w.sum(dim=1, keepdim=True).clamp(min=1e-12)
    mu_a = (w[..., None] * a).sum(dim=1, keepdim=True)  # (B, 1, 3) weighted centroids
    mu_b = (w[..., None] * b).sum(dim=1, keepdim=True)
    cov = (a - mu_a).transpose(1, 2) @ (w[..., None] * (b - mu_b))  # (B, 3, 3)
    U, _, Vh = torch.linalg.svd(cov)
    V = Vh.transpose(1, 2)
    # flip the axis of the smallest singular value where V U^T would be a reflection
    sign = torch.where(torch.linalg.det(V @ U.transpose(1, 2)) < 0, -1.0, 1.0).to(a.dtype)
    D = torch.diag_embed(torch.stack([torch.ones_like(sign), torch.ones_like(sign), sign], dim=1))
    R = V @ D @ U.transpose(1, 2)
    T = torch.eye(4, dtype=torch.float64, device=a.device).repeat(len(a), 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3] = mu_b[:, 0] - (R @ mu_a[:, 0, :, None])[..., 0]
    return T[0] if squeeze else T


def _within_sets(matrix: torch.Tensor, sets: torch.Tensor) -> torch.Tensor:
    """(S, k, k) blocks of matrix (N, N) on each set of rows sets (S, k): [s, a, b] = matrix[sets[s, a], sets[s, b]]."""
    return matrix[sets[:, :, None], sets[:, None, :]]


def generate_hypotheses(
    src: torch.Tensor,
    tgt: torch.Tensor,
    config: Sc2PcrConfig,
    weights: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> Hypotheses:
    """One hypothesis per seed of the correspondences src[i] <-> tgt[i] (N, 3).

    Inputs with more than ``max_correspondences`` rows are subsampled first: the highest ``weights`` (N,) when
    given (confidences, e.g. DCRM scores), else a random subset drawn with ``generator`` (seed 0 when None).
    The local compatibilities of the seeds' sets are read from the global ones, not recomputed.
    Raises DegenerateCorrespondences on degenerate input.
    """
    check_correspondences(src, tgt)
    used = _subsample(len(src), config.max_correspondences, weights, generator, src.device)
    p, q = src[used].float(), tgt[used].float()
    n, d = len(p), config.compatibility_m
    compat = compatibility(p, q, d, config.nms_radius_m, reuse=True)  # used within this call only
    # seeds: confident (leading eigenvector of SC) and spread out (NMS in the source)
    confidence = sc_leading_eigenvector(compat, config.power_iterations, reuse=True)
    seeds = pick_seeds(confidence, compat.source_near, max(1, int(n * config.seed_ratio)))
    sc2 = second_order_compatibility(compat.hard, compat.hard_tight, seeds, config.chunk_rows, reuse=True)
    # first stage: the k1 most SC2-compatible rows of each seed, the seed itself first
    k1 = min(config.k1, n)
    sc2[torch.arange(len(seeds), device=sc2.device), seeds] = float("inf")
    knn = torch.topk(sc2, k1, dim=1).indices  # (S, k1) rows into p / q
    del sc2
    # second stage: re-rank the set by its local SC2 with the seed (common hard neighbours inside the set)
    local_hard = _within_sets(compat.hard, knn).float()  # (S, k1, k1)
    local_sc2 = (local_hard[:, :1, :] @ local_hard)[:, 0]  # (S, k1)
    k2 = min(config.k2, k1)
    fine = torch.topk(local_sc2, k2, dim=1).indices  # (S, k2) positions inside the k1 set
    rows_k2 = torch.gather(knn, 1, fine)  # (S, k2) rows into p / q
    # weights: leading eigenvector of the local first-order SC (zero diagonal), as the reference
    local_sc = _within_sets(compat.sc, rows_k2)
    local_sc.diagonal(dim1=1, dim2=2).zero_()
    set_weights = leading_eigenvector(local_sc, config.power_iterations)  # (S, k2)
    T = weighted_svd(src[used][rows_k2], tgt[used][rows_k2], set_weights)  # raw coordinates, float64
    return Hypotheses(T_target_source=T, seed_rows=used[seeds], used_rows=used)


def _subsample(
    n: int, limit: int, weights: torch.Tensor | None, generator: torch.Generator | None, device: torch.device
) -> torch.Tensor:
    if n <= limit:
        return torch.arange(n, device=device)
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    if weights is not None:
        return torch.sort(top_rows(weights, limit, gen)).values
    pick = torch.randperm(n, generator=gen, device=gen.device)[:limit]
    return torch.sort(pick).values.to(device)


def top_rows(weights: torch.Tensor, limit: int, generator: torch.Generator) -> torch.Tensor:
    """Rows (min(limit, N),) int64 of the ``limit`` highest ``weights`` (N,), highest first.

    Rows tied at the cut are drawn at random with ``generator`` (no draw when no tie crosses the cut), so equal
    weights give a uniform random subset, not one end of the input order (voxel rows follow the grid's x).
    """
    order = torch.argsort(weights, descending=True, stable=True)
    if limit >= len(weights):
        return order
    tied = weights == weights[order[limit - 1]]
    tied_inside = int(tied[order[:limit]].sum())
    if tied_inside == int(tied.sum()):
        return order[:limit]
    candidates = torch.nonzero(tied).flatten()
    draw = torch.randperm(len(candidates), generator=generator, device=generator.device)[:tied_inside]
    return torch.cat([order[: limit - tied_inside], candidates[draw.to(candidates.device)]])


def consensus(
    hypotheses: Hypotheses | torch.Tensor, src: torch.Tensor, tgt: torch.Tensor, threshold_m: float, chunk: int = 4096
) -> torch.Tensor:
    """(H, N) bool: ||R_k src_i + t_k - tgt_i|| < threshold_m for every hypothesis k and correspondence i.

    The squared residual expands into a dot product of a 16-vector per hypothesis and one per correspondence,
    |p|^2 + |q|^2 + |t|^2 + 2 (R^T t).p - 2 t.q - 2 <R, q p^T>, so all pairs are one float64 matmul.
    """
    T = hypotheses.T_target_source if isinstance(hypotheses, Hypotheses) else hypotheses
    T = (T[None] if T.ndim == 2 else T).double()
    p, q = src.double(), tgt.double()
    origin = p.mean(dim=0)  # centre both sides so that the expanded terms stay small
    p, q = p - origin, q - origin
    R = T[:, :3, :3]
    t = T[:, :3, 3] + (R @ origin) - origin  # the same transform for the centred points
    per_hyp = torch.cat(
        [(t * t).sum(dim=1, keepdim=True), 2 * (R.transpose(1, 2) @ t[..., None])[..., 0], -2 * t, -2 * R.flatten(1)],
        dim=1,
    )  # (H, 16)
    per_corr = torch.cat([torch.ones_like(p[:, :1]), p, q, (q[:, :, None] * p[:, None, :]).flatten(1)], dim=1)
    base = (p * p).sum(dim=1) + (q * q).sum(dim=1)  # (N,)
    out = torch.empty((len(T), len(p)), dtype=torch.bool, device=src.device)
    for first in range(0, len(T), chunk):
        squared = per_hyp[first : first + chunk] @ per_corr.T + base
        torch.lt(squared, threshold_m**2, out=out[first : first + chunk])
    return out


def refine(
    T_target_source: torch.Tensor,
    src: torch.Tensor,
    tgt: torch.Tensor,
    threshold_m: float,
    iterations: int,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """The reference's post-refinement: weighted SVD on the inliers under ``threshold_m``, repeated.

    Weights 1 / (1 + (r / threshold)^2) of the residuals r (times ``weights`` (N,) when given); stops when the
    inlier count no longer changes or fewer than 3 inliers remain. (4, 4) float64 in and out.
    """
    T = T_target_source.double()
    a, b = src.double(), tgt.double()
    previous = -1
    for _ in range(iterations):
        residual = torch.linalg.vector_norm(a @ T[:3, :3].T + T[:3, 3] - b, dim=1)
        inlier = residual < threshold_m
        count = int(inlier.sum())
        if count == previous or count < 3:
            break
        previous = count
        w = 1.0 / (1.0 + (residual[inlier] / threshold_m) ** 2)
        if weights is not None:
            w = w * weights[inlier].double()
        T = weighted_svd(a[inlier], b[inlier], w)
    return T


def sc2pcr(
    src: torch.Tensor,
    tgt: torch.Tensor,
    config: Sc2PcrConfig | None = None,
    weights: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> Sc2PcrResult:
    """SC2-PCR on correspondences src[i] <-> tgt[i] (N, 3): best hypothesis by inlier count, then refined.

    ``weights`` (N,) >= 0 are optional correspondence confidences: they pick the subset when N exceeds
    ``max_correspondences`` and multiply the refinement's weights. Inliers are counted over all N rows.
    Raises DegenerateCorrespondences (a ValueError) on degenerate input.
    """
    cfg = config or Sc2PcrConfig()
    return best_hypothesis(generate_hypotheses(src, tgt, cfg, weights, generator), src, tgt, cfg, weights)


def inlier_counts(
    hypotheses: Hypotheses | torch.Tensor,
    src: torch.Tensor,
    tgt: torch.Tensor,
    threshold_m: float,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(H,) int64 inliers per hypothesis (as ``consensus(...).sum(1)``) and (H,) float64 sums of the inliers'
    ``weights`` (N,) (ones when None), without the (H, N) mask on the CPU (``sc2pcr_cpu``)."""
    T = hypotheses.T_target_source if isinstance(hypotheses, Hypotheses) else hypotheses
    T = T[None] if T.ndim == 2 else T
    w = torch.ones(len(src), dtype=torch.float64, device=src.device) if weights is None else weights.double()
    if src.device.type == "cpu":
        return consensus_counts_cpu(T, src, tgt, threshold_m, w)
    mask = consensus(T, src, tgt, threshold_m)
    return mask.sum(dim=1), mask.double() @ w


def best_hypothesis(
    hypotheses: Hypotheses, src: torch.Tensor, tgt: torch.Tensor, config: Sc2PcrConfig, weights: torch.Tensor | None
) -> Sc2PcrResult:
    """SC2-PCR's last step: the hypothesis with most inliers among src[i] <-> tgt[i] (N, 3), refined."""
    counts, _ = inlier_counts(hypotheses, src, tgt, config.inlier_threshold_m)
    best = int(torch.argmax(counts))  # first of the tied maxima
    T = refine(hypotheses.T_target_source[best], src, tgt, config.refine_threshold_m, config.refine_iterations, weights)
    mask = consensus(T, src, tgt, config.inlier_threshold_m)[0]
    return Sc2PcrResult(T, mask, int(mask.sum()), best, hypotheses)
