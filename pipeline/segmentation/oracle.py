"""The oracle segmenter: ground-truth labels as confident one-hot logits with a fixed embedding per class.

It is the upper bound of the ablations (F_sem replaced by the truth), never the default. Its label space is the
20 SemanticKITTI training ids 0..19, "unlabeled" (0) included, so that its predicted ids equal the labels.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.segmentation.base import SegmenterError, SegmenterOutput, register_segmenter
from schemas.scan import Scan
from schemas.semantics import TRAIN_CLASSES

DEFAULT_EMBEDDING_DIM = 32
DEFAULT_LOGIT_SCALE = 10.0  # softmax(10 * one-hot) puts 0.9991 on the labelled class out of 20
ONE_HOT_CLASS_IDS = np.arange(len(TRAIN_CLASSES), dtype=np.int64)  # model class k = SemanticKITTI id k


def class_embeddings(num_classes: int, embedding_dim: int, seed: int) -> np.ndarray:
    """(num_classes, embedding_dim) float32 orthonormal rows, a fixed random draw per ``seed``."""
    if embedding_dim < num_classes:
        raise SegmenterError(
            f"embedding_dim must be >= the {num_classes} classes for orthonormal class embeddings, got {embedding_dim}"
        )
    gaussian = np.random.default_rng(seed).standard_normal((embedding_dim, num_classes))
    orthonormal_columns, _ = np.linalg.qr(gaussian)  # (d, C), columns orthonormal
    return np.ascontiguousarray(orthonormal_columns.T, dtype=np.float32)


def one_hot_output(train_ids: np.ndarray, embedding_table: np.ndarray, logit_scale: float) -> SegmenterOutput:
    """Per-point SemanticKITTI training ids (N,) -> logits ``logit_scale * one_hot`` (N, 20) and their class rows.

    embedding_table: (20, d) one embedding per training id (``class_embeddings``).
    """
    ids = np.asarray(train_ids).astype(np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= len(TRAIN_CLASSES)):
        bad = sorted(set(ids[(ids < 0) | (ids >= len(TRAIN_CLASSES))].tolist()))[:10]
        raise SegmenterError(f"training ids must be in 0..{len(TRAIN_CLASSES) - 1}, got {bad}")
    logits = np.zeros((len(ids), len(TRAIN_CLASSES)), dtype=np.float32)
    logits[np.arange(len(ids)), ids] = logit_scale
    return SegmenterOutput(
        embeddings=embedding_table[ids],
        logits=logits,
        class_names=TRAIN_CLASSES,
        to_semantickitti=ONE_HOT_CLASS_IDS,
    )


class OracleSegmenter:
    """Ground truth as a segmenter: ``scan.labels`` -> one-hot logits and fixed orthonormal class embeddings."""

    name = "oracle"
    num_classes = len(TRAIN_CLASSES)

    def __init__(
        self, embedding_dim: int = DEFAULT_EMBEDDING_DIM, logit_scale: float = DEFAULT_LOGIT_SCALE, seed: int = 0
    ) -> None:
        if logit_scale <= 0:
            raise SegmenterError(f"logit_scale must be > 0, got {logit_scale}")
        self.embedding_dim = embedding_dim
        self.logit_scale = logit_scale
        self.embedding_table = class_embeddings(self.num_classes, embedding_dim, seed)  # (20, d)

    def __call__(self, scan: Scan) -> SegmenterOutput:
        if scan.labels is None:
            raise SegmenterError(
                f"{scan.scan_id}: the oracle segmenter needs ground-truth labels (scan.labels), and this scan has "
                f"none (read from {scan.path or 'memory'}); use a labelled archive or another segmenter"
            )
        return one_hot_output(scan.labels, self.embedding_table, self.logit_scale)


@register_segmenter("oracle")
def make_oracle_segmenter(
    checkpoint: str | Path | None = None,
    device: str = "cpu",
    *,
    embedding_dim: int = DEFAULT_EMBEDDING_DIM,
    logit_scale: float = DEFAULT_LOGIT_SCALE,
    seed: int = 0,
) -> OracleSegmenter:
    """The oracle; it has no weights (``checkpoint`` must be None) and runs in numpy (``device`` is unused)."""
    if checkpoint is not None:
        raise SegmenterError(f"the oracle segmenter takes no checkpoint, got {checkpoint}")
    return OracleSegmenter(embedding_dim=embedding_dim, logit_scale=logit_scale, seed=seed)
