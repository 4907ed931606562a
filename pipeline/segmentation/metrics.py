"""Semantic-segmentation scores with SemanticKITTI conventions: per-class IoU and mIoU over the training ids.

Points whose ground truth is 0 ("unlabeled") are ignored. A labelled point predicted as 0 counts as a miss of
its class (a false negative), as in semantic-kitti-api, which zeroes only the ignored ground-truth column. The
mIoU here averages over the classes present in the ground truth (not over all 19, which the benchmark does over
its whole test set).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.segmentation.base import Segmenter
from schemas.scan import Scan
from schemas.semantics import IGNORE_ID, TRAIN_CLASSES

NUM_IDS = len(TRAIN_CLASSES)  # 20: the ignored id 0 and the 19 classes


def confusion_matrix(gt_ids: np.ndarray, pred_ids: np.ndarray) -> np.ndarray:
    """(20, 20) int64 counts, rows = ground-truth training id, columns = predicted id; gt_ids, pred_ids (N,)."""
    gt = np.asarray(gt_ids).astype(np.int64)
    pred = np.asarray(pred_ids).astype(np.int64)
    if gt.shape != pred.shape or gt.ndim != 1:
        raise ValueError(f"gt_ids and pred_ids must be (N,) arrays of one length, got {gt.shape} and {pred.shape}")
    for name, ids in (("gt_ids", gt), ("pred_ids", pred)):
        if ids.size and (ids.min() < 0 or ids.max() >= NUM_IDS):
            raise ValueError(f"{name} must be training ids 0..{NUM_IDS - 1}, got values {ids.min()}..{ids.max()}")
    return np.bincount(gt * NUM_IDS + pred, minlength=NUM_IDS * NUM_IDS).reshape(NUM_IDS, NUM_IDS)


@dataclass(frozen=True)
class SegmentationScores:
    """IoU per training class from a confusion matrix (20, 20), rows = ground truth, columns = prediction."""

    confusion: np.ndarray

    @property
    def _labelled(self) -> np.ndarray:
        """The confusion without the ignored ground-truth row."""
        labelled = self.confusion.astype(np.float64)
        labelled[IGNORE_ID] = 0
        return labelled

    @property
    def present(self) -> np.ndarray:
        """(19,) bool, whether each class 1..19 occurs in the ground truth."""
        return self.confusion[1:].sum(axis=1) > 0

    @property
    def iou(self) -> np.ndarray:
        """(19,) float64 IoU = TP / (TP + FP + FN) of classes 1..19; NaN where the class is absent in the truth."""
        labelled = self._labelled
        tp = np.diag(labelled)[1:]
        fp = labelled.sum(axis=0)[1:] - tp
        fn = labelled.sum(axis=1)[1:] - tp
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = tp / (tp + fp + fn)
        return np.where(self.present, iou, np.nan)

    @property
    def miou(self) -> float:
        """Mean IoU over the classes present in the ground truth (NaN when no point is labelled)."""
        return float(np.nanmean(self.iou)) if self.present.any() else float("nan")

    @property
    def accuracy(self) -> float:
        """Fraction of labelled points whose predicted id is right."""
        labelled = self._labelled
        total = labelled.sum()
        return float(np.trace(labelled) / total) if total else float("nan")

    @property
    def num_labelled_points(self) -> int:
        return int(self.confusion[1:].sum())

    def __add__(self, other: SegmentationScores) -> SegmentationScores:
        return SegmentationScores(self.confusion + other.confusion)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: mIoU, accuracy, and IoU and point count of every present class, by name."""
        counts = self.confusion[1:].sum(axis=1)
        per_class = {
            TRAIN_CLASSES[k + 1]: {"iou": float(self.iou[k]), "points": int(counts[k])}
            for k in np.flatnonzero(self.present)
        }
        return {
            "miou": self.miou,
            "accuracy": self.accuracy,
            "labelled_points": self.num_labelled_points,
            "classes": per_class,
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


def segmentation_scores(gt_ids: np.ndarray, pred_ids: np.ndarray) -> SegmentationScores:
    """Scores of predicted training ids against ground-truth ids, both (N,)."""
    return SegmentationScores(confusion_matrix(gt_ids, pred_ids))


def format_iou_table(scores: SegmentationScores, title: str) -> str:
    """A text table: one row per present class (IoU %, points), then mIoU and accuracy."""
    counts = scores.confusion[1:].sum(axis=1)
    lines = [title, f"{'class':<14} {'IoU %':>7} {'points':>10}"]
    for k in np.flatnonzero(scores.present):
        lines.append(f"{TRAIN_CLASSES[k + 1]:<14} {100 * scores.iou[k]:>7.1f} {counts[k]:>10d}")
    lines.append(f"{'mIoU':<14} {100 * scores.miou:>7.1f} {scores.num_labelled_points:>10d}")
    lines.append(f"{'accuracy':<14} {100 * scores.accuracy:>7.1f}")
    return "\n".join(lines)


@dataclass(frozen=True)
class ScanScore:
    scan_id: str
    miou: float
    accuracy: float


def evaluate_segmenter(segmenter: Segmenter, scans: Iterable[Scan]) -> tuple[SegmentationScores, list[ScanScore]]:
    """Scores over all the labelled scans (one confusion summed over them) and each scan's own mIoU and accuracy."""
    total = SegmentationScores(np.zeros((NUM_IDS, NUM_IDS), dtype=np.int64))
    per_scan = []
    for scan in scans:
        if scan.labels is None:
            raise ValueError(f"{scan.path}: scan {scan.scan_id} has no ground-truth labels to evaluate against")
        scores = segmentation_scores(scan.labels, segmenter(scan).semantickitti_ids())
        total = total + scores
        per_scan.append(ScanScore(scan.scan_id, scores.miou, scores.accuracy))
    return total, per_scan
