"""IoU with SemanticKITTI conventions, against a confusion case worked out by hand."""

import json

import numpy as np
import pytest

from pipeline.segmentation.metrics import (
    confusion_matrix,
    evaluate_segmenter,
    format_iou_table,
    segmentation_scores,
)
from pipeline.segmentation.oracle import OracleSegmenter
from tests.pipeline.segmentation.helpers import make_scan

# index:       0  1  2  3  4  5  6   7   8
GT = np.array([1, 1, 1, 9, 9, 0, 0, 13, 1])
PRED = np.array([1, 1, 9, 9, 0, 1, 9, 13, 15])


def test_iou_of_a_hand_computed_case():
    scores = segmentation_scores(GT, PRED)
    # gt 0 (5, 6) is ignored. car: TP 0,1; FN 2 (-> road), 8 (-> vegetation): 2 / 4.
    # road: TP 3; FP 2; FN 4 (predicted 0 is a miss): 1 / 3. building: 1 / 1. vegetation: absent in gt.
    assert scores.iou[1 - 1] == pytest.approx(0.5)
    assert scores.iou[9 - 1] == pytest.approx(1 / 3)
    assert scores.iou[13 - 1] == pytest.approx(1.0)
    assert np.isnan(scores.iou[15 - 1])
    assert scores.miou == pytest.approx((0.5 + 1 / 3 + 1.0) / 3)
    assert scores.accuracy == pytest.approx(4 / 7)
    assert scores.num_labelled_points == 7


def test_confusion_rows_are_ground_truth_and_scores_add_up():
    confusion = confusion_matrix(GT, PRED)
    assert confusion.shape == (20, 20) and confusion.sum() == len(GT)
    assert confusion[1, 9] == 1 and confusion[9, 1] == 0 and confusion[0, 1] == 1
    halves = segmentation_scores(GT[:4], PRED[:4]) + segmentation_scores(GT[4:], PRED[4:])
    np.testing.assert_array_equal(halves.confusion, confusion)


def test_report_names_present_classes_only():
    scores = segmentation_scores(GT, PRED)
    report = json.loads(scores.to_json())
    assert set(report["classes"]) == {"car", "road", "building"}
    assert report["classes"]["car"] == {"iou": 0.5, "points": 4}
    table = format_iou_table(scores, "title")
    assert "building" in table and "vegetation" not in table and "mIoU" in table


@pytest.mark.parametrize(
    "gt, pred, message",
    [(np.array([1, 2]), np.array([1]), "one length"), (np.array([1, 20]), np.array([1, 1]), "0..19")],
)
def test_bad_ids_are_refused(gt, pred, message):
    with pytest.raises(ValueError, match=message):
        confusion_matrix(gt, pred)


def test_evaluate_segmenter_sums_scans_and_needs_labels():
    scans = [make_scan(np.array([1, 9, 9, 13])), make_scan(np.array([0, 17, 17]), frame=4)]
    total, per_scan = evaluate_segmenter(OracleSegmenter(), scans)
    assert total.miou == 1.0 and [s.scan_id for s in per_scan] == ["08/000003", "08/000004"]
    assert total.num_labelled_points == 6
    with pytest.raises(ValueError, match="no ground-truth labels"):
        evaluate_segmenter(OracleSegmenter(), [make_scan(None)])
