"""A per-pair label confidence in [0, 1] without ground truth, from what the labeler already has.

Components (each in [0, 1], ``schemas.labels.CONFIDENCE_COMPONENTS``):

- ``fit``: share of the labels whose residual under the pair's pose is below ``FIT_RADIUS_M`` (half the
  ground-truth inlier threshold): labels that agree with the pose they were selected under.
- ``consensus``: IC / proposals, the share of the proposals within SC2-PCR's inlier threshold under the chosen
  hypothesis.
- ``support``: 1 - exp(-IC / ``SUPPORT_SCALE``), the consensus size, saturating.
- ``margin``: 1 - IC of the best hypothesis distinct from the chosen one (> 5 deg or > 1 m away) / its IC
  (``pipeline.labeler.rls.hypothesis_margin``): 0 when another pose is as well supported.

A labeler without a pose (the feature NN) gets the pose, IC and margin from SC2-PCR on its own labels.
The confidence is a logistic model of the components, fitted on the synthetic archive by
``benchmarks/fit_confidence.py`` (its docstring describes the data) for the event "tIR >= 50 %": ``COEFFICIENTS``
and ``INTERCEPT`` below are its output. A pair whose confidence cannot be computed (too few labels, no finite
pose, degenerate geometry) gets 0 and a reason in its error column. There is no pose-prior component: no archive
here has a pose stream apart from the poses it is evaluated against (the README's section on the confidence).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch

from pipeline.labeler.rls import hypothesis_margin
from pipeline.labeler.sc2pcr import DegenerateCorrespondences, Sc2PcrConfig, generate_hypotheses, inlier_counts
from schemas.labels import CONFIDENCE_COMPONENTS, PairLabels

FIT_RADIUS_M = 0.3
SUPPORT_SCALE = 100.0
MIN_LABELS = 10
MAX_POSELESS_LABELS = 2000  # labels SC2-PCR sees for a labeler without a pose (the highest weights)
# logistic-regression weights for tIR >= 50 %, in CONFIDENCE_COMPONENTS order, as benchmarks/fit_confidence.py
# fitted them (non-negative) on 225 synthetic pairs (3 labelers x 3 random teachers x 25 pairs, I = 1 .. 30):
# only ``fit`` kept a positive weight (at equal fit, more consensus or support did not mean better labels there);
# the other components are stored for inspection. 2-fold cross-validated AUROC 0.92. Kept after 150 rows with a
# weak and a loop-trained teacher were added (AUROC 0.90 over all 375): the refit on all is fit-only too (15.45, -9.92),
# so it ranks pairs the same way.
COEFFICIENTS = (18.917, 0.0, 0.0, 0.0)
INTERCEPT = -12.031


def combine(components: dict[str, float]) -> float:
    """The logistic model of the components (all of CONFIDENCE_COMPONENTS), in [0, 1]."""
    z = INTERCEPT + sum(w * components[name] for w, name in zip(COEFFICIENTS, CONFIDENCE_COMPONENTS, strict=True))
    return 1.0 / (1.0 + math.exp(-z))


def with_confidence(labels: PairLabels, source_points: np.ndarray, target_points: np.ndarray) -> PairLabels:
    """``labels`` with its confidence and components; source/target_points (N, 3) the scans' raw points.

    Failed rows are returned as they are (confidence 0, their error says why).
    """
    if labels.status != "ok":
        return labels
    try:
        components = confidence_components(labels, source_points, target_points)
    except DegenerateCorrespondences as error:
        reason = f"confidence 0: {error}"
        return replace(labels, confidence=0.0, confidence_components=(), error=_join(labels.error, reason))
    value = combine(components)
    return replace(labels, confidence=value, confidence_components=tuple(components.items()))


def confidence_components(labels: PairLabels, source_points: np.ndarray, target_points: np.ndarray) -> dict[str, float]:
    """The components of an ok row; raises DegenerateCorrespondences naming why they cannot be computed."""
    m = labels.num_labels
    if m < MIN_LABELS:
        raise DegenerateCorrespondences(f"only {m} labels (at least {MIN_LABELS} needed)")
    src = np.asarray(source_points, np.float64)[labels.source_index]
    tgt = np.asarray(target_points, np.float64)[labels.target_index]
    if not (np.isfinite(src).all() and np.isfinite(tgt).all()):
        raise DegenerateCorrespondences("labeled points are NaN or infinite")
    T = np.asarray(labels.T_target_source, np.float64)
    n_consensus, n_proposals, margin = labels.n_consensus, labels.n_proposals, labels.pose_margin
    if not np.isfinite(T).all():  # no pose from the labeler: SC2-PCR on its own labels
        T, n_consensus, margin = _pose_of_labels(src, tgt, labels.weights)
        n_proposals = min(m, MAX_POSELESS_LABELS)
    residual = np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - tgt, axis=1)
    return {
        "fit": float(np.mean(residual < FIT_RADIUS_M)),
        "consensus": min(n_consensus / max(n_proposals, 1), 1.0),
        "support": 1.0 - math.exp(-n_consensus / SUPPORT_SCALE),
        "margin": float(margin) if math.isfinite(margin) else 0.0,
    }


def _pose_of_labels(src: np.ndarray, tgt: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, int, float]:
    """(T (4, 4), IC, margin) of SC2-PCR's best hypothesis on the (highest-weighted) labels, unrefined."""
    keep = np.argsort(-weights, kind="stable")[:MAX_POSELESS_LABELS]
    p, q = torch.from_numpy(src[keep]), torch.from_numpy(tgt[keep])
    config = Sc2PcrConfig()
    hypotheses = generate_hypotheses(p, q, config)
    counts, _ = inlier_counts(hypotheses, p, q, config.inlier_threshold_m)
    best = int(torch.argmax(counts))
    margin = hypothesis_margin(hypotheses.T_target_source, counts, best)
    return hypotheses.T_target_source[best].numpy(), int(counts[best]), margin


def _join(error: str, reason: str) -> str:
    return f"{error}; {reason}" if error else reason


def confidence_line(labels: PairLabels) -> str:
    """``confidence 0.87 (fit 0.91, consensus 0.42, support 0.98, margin 0.70)``, or why it is 0."""
    if not labels.confidence_components:
        return f"confidence {labels.confidence:.2f} ({labels.error or 'not computed'})"
    parts = ", ".join(f"{name} {value:.2f}" for name, value in labels.confidence_components)
    return f"confidence {labels.confidence:.2f} ({parts})"
