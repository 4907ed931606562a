"""The per-pair label confidence: its components on planted labels, bad input, the margin, and the trainer's cut."""

import numpy as np
import pytest
import torch

from pipeline.archives import open_archive
from pipeline.geometry import random_rigid, transform_points
from pipeline.labeler.confidence import MIN_LABELS, combine, confidence_line, with_confidence
from pipeline.labeler.rls import hypothesis_margin
from pipeline.labeler.runner import LabeledPair
from pipeline.student.dataset import LabelStoreDataset
from schemas.label_store import rows_to_table
from schemas.labels import CONFIDENCE_COMPONENTS, PairLabels
from schemas.scan import ScanPair


def _scene(rng, n=4000):
    """Source points of a street-like scene and their true pose into the target frame."""
    ground = np.c_[rng.uniform(-40, 40, (n, 2)), rng.normal(0, 0.05, n)]
    walls = np.c_[rng.uniform(-40, 40, n // 2), rng.choice([-8.0, 8.0], n // 2), rng.uniform(0, 4, n // 2)]
    points = np.vstack([ground, walls])
    return points, random_rigid(rng, 30.0, 5.0)


def _labels(src_points, tgt_points, rows, T, inlier_share, rng, **fields):
    """Labels (rows -> rows) of which ``inlier_share`` are true matches, the rest random target points."""
    m = len(rows)
    target_rows = rows.copy()
    wrong = rng.random(m) >= inlier_share
    target_rows[wrong] = rng.integers(0, len(tgt_points), int(wrong.sum()))
    return PairLabels(
        status="ok",
        source_index=rows.astype(np.int32),
        target_index=target_rows.astype(np.int32),
        weights=np.ones(m, np.float32),
        T_target_source=T,
        n_proposals=fields.pop("n_proposals", m),
        **fields,
    )


def test_good_labels_score_above_bad_ones_with_and_without_a_pose():
    rng = np.random.default_rng(0)
    src, T = _scene(rng)
    tgt = transform_points(T, src) + rng.normal(0, 0.02, src.shape)
    rows = rng.choice(len(src), 1500, replace=False)
    good = _labels(src, tgt, rows, T, 0.9, rng, n_consensus=1300, pose_margin=0.8)
    bad = _labels(src, tgt, rows, random_rigid(rng, 90.0, 10.0), 0.05, rng, n_consensus=40, pose_margin=0.05)
    scored_good, scored_bad = with_confidence(good, src, tgt), with_confidence(bad, src, tgt)
    assert [name for name, _ in scored_good.confidence_components] == list(CONFIDENCE_COMPONENTS)
    assert scored_good.component("fit") > 0.85 and scored_bad.component("fit") < 0.1
    assert scored_good.confidence > 0.8 > 0.2 > scored_bad.confidence
    assert scored_good.error == "" and confidence_line(scored_good).startswith(
        f"confidence {scored_good.confidence:.2f} (fit"
    )
    # a labeler without a pose (the feature NN): SC2-PCR on its own labels gives pose, consensus and margin
    no_pose = np.full((4, 4), np.nan)
    nn_good = with_confidence(_labels(src, tgt, rows, no_pose, 0.5, rng), src, tgt)
    nn_bad = with_confidence(_labels(src, tgt, rows, no_pose, 0.0, rng), src, tgt)
    assert nn_good.component("fit") == pytest.approx(0.5, abs=0.08)
    assert nn_good.component("consensus") > 0.4 and nn_bad.component("consensus") < 0.1
    assert nn_good.confidence > nn_bad.confidence


def test_a_pair_whose_confidence_cannot_be_computed_gets_0_and_says_why():
    rng = np.random.default_rng(1)
    src, T = _scene(rng, 200)
    tgt = transform_points(T, src)
    few = with_confidence(_labels(src, tgt, np.arange(MIN_LABELS - 1), T, 1.0, rng), src, tgt)
    assert few.status == "ok" and few.confidence == 0.0 and few.confidence_components == ()
    assert few.error == f"confidence 0: only {MIN_LABELS - 1} labels (at least {MIN_LABELS} needed)"
    assert confidence_line(few) == f"confidence 0.00 ({few.error})"
    # degenerate geometry for the labeler-less path: all labels on one line
    line = np.c_[np.linspace(0, 50, 300), np.zeros(300), np.zeros(300)]
    collinear = _labels(line, line, np.arange(300), np.full((4, 4), np.nan), 1.0, rng)
    scored = with_confidence(collinear, line, line)
    assert scored.confidence == 0.0 and "collinear" in scored.error
    # failed rows stay as they are; NaN never passes
    failed = PairLabels.failed("unreadable scan: truncated")
    assert with_confidence(failed, src, tgt) is failed
    with pytest.raises(ValueError, match=r"confidence must be in \[0, 1\], got nan"):
        PairLabels(status="ok", confidence=float("nan"))
    assert 0.0 < combine(dict.fromkeys(CONFIDENCE_COMPONENTS, 0.5)) < 1.0


def test_the_margin_compares_the_best_with_the_best_distinct_hypothesis():
    rng = np.random.default_rng(2)
    T = torch.from_numpy(random_rigid(rng, 20.0, 5.0))
    near = T.clone()
    near[:3, 3] += 0.3  # a near-copy from a neighbouring seed: not a rival
    far = T.clone()
    far[:3, 3] += 4.0
    poses = torch.stack([T, near, far])
    assert hypothesis_margin(poses, torch.tensor([100.0, 99.0, 25.0]), 0) == pytest.approx(0.75)
    assert hypothesis_margin(poses, torch.tensor([100.0, 99.0, 100.0]), 0) == 0.0
    assert hypothesis_margin(poses[:2], torch.tensor([100.0, 99.0]), 0) == 1.0
    assert hypothesis_margin(poses, torch.zeros(3), 0) == 0.0


def test_the_trainer_dataset_skips_pairs_below_the_minimum_confidence(synthetic_archive):
    archive = open_archive("kitti", synthetic_archive / "kitti")
    rows = []
    for k, confidence in enumerate((0.9, 0.2, 0.6, 0.05)):
        labels = PairLabels(
            status="ok",
            source_index=np.arange(20, dtype=np.int32),
            target_index=np.arange(20, dtype=np.int32),
            weights=np.ones(20, np.float32),
            T_target_source=np.eye(4),
            confidence=confidence,
            confidence_components=tuple((name, confidence) for name in CONFIDENCE_COMPONENTS),
        )
        hashes = [archive.load("08", frame).content_hash for frame in (k, k + 1)]
        rows.append(LabeledPair(ScanPair("08", k, k + 1), *hashes, labels))
    table = rows_to_table(rows, "t0", 0)
    dataset = LabelStoreDataset([("f", 0)], lambda unit: table, archive, epoch=0, min_confidence=0.5)
    seen = {p.pair_id: (p.source is not None, p.below_confidence) for p in dataset}
    assert seen == {
        "08/000000-000001": (True, False),
        "08/000001-000002": (False, True),
        "08/000002-000003": (True, False),
        "08/000003-000004": (False, True),
    }
    every = LabelStoreDataset([("f", 0)], lambda unit: table, archive, epoch=0)  # off by default
    assert all(p.source is not None for p in every)
    # a version-1 table (no confidence columns) counts as confidence 0
    old = table.drop_columns([c for c in table.column_names if c.startswith("confidence")])
    dataset = LabelStoreDataset([("f", 0)], lambda unit: old, archive, epoch=0, min_confidence=0.5)
    assert sum(p.below_confidence for p in dataset) == 4
