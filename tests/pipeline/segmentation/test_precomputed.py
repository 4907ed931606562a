"""Predictions of an external model read from disk: .label and .npz round trips and every error case."""

import numpy as np
import pytest

from pipeline.segmentation import SegmenterError, make_segmenter
from pipeline.segmentation.oracle import OracleSegmenter
from pipeline.segmentation.precomputed import PrecomputedSegmenter
from schemas.semantics import RAW_ID, TRAIN_CLASSES, raw_to_train
from tests.pipeline.segmentation.helpers import make_scan

RAW = np.array([RAW_ID["road"], RAW_ID["moving-car"], 52, RAW_ID["pole"], 0, RAW_ID["sidewalk"]] * 3, np.uint32)


def write_label(path, raw_ids, instance=7):
    path.parent.mkdir(parents=True, exist_ok=True)
    (raw_ids | np.uint32(instance << 16)).astype("<u4").tofile(path)


def write_npz(path, n, c=5, d=7, **extra):
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(n + c)
    arrays = dict(logits=rng.normal(size=(n, c)), embeddings=rng.normal(size=(n, d)).astype(np.float32), **extra)
    np.savez(path, **arrays)
    return arrays


def test_label_predictions_round_trip(tmp_path):
    scan = make_scan(raw_to_train(RAW))
    write_label(tmp_path / "sequences/08/predictions/000003.label", RAW)
    segmenter = make_segmenter("precomputed", checkpoint=tmp_path)
    output = segmenter(scan)
    np.testing.assert_array_equal(output.semantickitti_ids(), raw_to_train(RAW))
    oracle = OracleSegmenter()(scan)
    np.testing.assert_array_equal(output.embeddings, oracle.embeddings)
    np.testing.assert_array_equal(output.logits, oracle.logits)
    assert segmenter.num_classes == 20 and output.class_names == TRAIN_CLASSES


def test_npz_predictions_round_trip_with_a_user_layout(tmp_path):
    scan = make_scan(np.zeros(12))
    names, mapping = np.array(["road", "car", "pole", "clutter", "side"]), np.array([9, 1, 18, 0, 11])
    arrays = write_npz(tmp_path / "08" / "000003.npz", 12, class_names=names, to_semantickitti=mapping)
    segmenter = PrecomputedSegmenter(tmp_path, layout="{sequence}/{stem}.npz")
    output = segmenter(scan)
    np.testing.assert_array_equal(output.logits, arrays["logits"].astype(np.float32))
    np.testing.assert_array_equal(output.embeddings, arrays["embeddings"])
    assert output.class_names == tuple(names) and output.to_semantickitti.tolist() == mapping.tolist()
    assert (segmenter.num_classes, segmenter.embedding_dim) == (5, 7)
    np.testing.assert_array_equal(output.semantickitti_ids(), mapping[arrays["logits"].argmax(axis=1)])


def test_npz_with_the_19_semantickitti_classes_needs_no_mapping(tmp_path):
    write_npz(tmp_path / "000003.npz", 4, c=19)
    output = PrecomputedSegmenter(tmp_path, layout="{frame:06d}.npz")(make_scan(np.zeros(4)))
    assert output.to_semantickitti.tolist() == list(range(1, 20)) and output.class_names == TRAIN_CLASSES[1:]


def test_missing_file_names_the_path_and_the_layout(tmp_path):
    write_label(tmp_path / "sequences/08/predictions/000001.label", RAW)
    with pytest.raises(SegmenterError, match=r"000003.label: no prediction for scan 08/000003 \(expected layout"):
        PrecomputedSegmenter(tmp_path)(make_scan(raw_to_train(RAW)))


def test_wrong_number_of_rows(tmp_path):
    write_label(tmp_path / "sequences/08/predictions/000003.label", RAW[:-1])
    with pytest.raises(SegmenterError, match=r"17 labels, expected one per point of scan 08/000003 \(18\)"):
        PrecomputedSegmenter(tmp_path)(make_scan(raw_to_train(RAW)))
    write_npz(tmp_path / "000003.npz", 11, c=19)
    with pytest.raises(SegmenterError, match=r"logits has shape \(11, 19\), expected \(12, ...\)"):
        PrecomputedSegmenter(tmp_path, layout="{frame:06d}.npz")(make_scan(np.zeros(12)))


def test_mismatched_class_counts_between_files(tmp_path):
    mapping = np.arange(1, 6)
    write_npz(tmp_path / "000003.npz", 4, c=5, to_semantickitti=mapping)
    write_npz(tmp_path / "000004.npz", 4, c=6, to_semantickitti=np.arange(1, 7))
    segmenter = PrecomputedSegmenter(tmp_path, layout="{frame:06d}.npz")
    segmenter(make_scan(np.zeros(4)))
    with pytest.raises(SegmenterError, match=r"6 classes .* expected 5 classes"):
        segmenter(make_scan(np.zeros(4), frame=4))


@pytest.mark.parametrize(
    "extra, message",
    [
        ({}, "7 classes without a to_semantickitti array"),
        ({"to_semantickitti": np.arange(6)}, r"to_semantickitti has 6 entries, expected one per class \(7\)"),
        ({"to_semantickitti": np.arange(7), "class_names": np.array(["a"])}, "class_names has 1 entries"),
    ],
)
def test_npz_class_metadata_errors(tmp_path, extra, message):
    write_npz(tmp_path / "000003.npz", 4, c=7, **extra)
    with pytest.raises(SegmenterError, match=message):
        PrecomputedSegmenter(tmp_path, layout="{frame:06d}.npz")


def test_npz_without_logits(tmp_path):
    np.savez(tmp_path / "000003.npz", embeddings=np.zeros((4, 2)))
    with pytest.raises(SegmenterError, match=r"lacks the arrays \['logits'\]; it holds \['embeddings'\]"):
        PrecomputedSegmenter(tmp_path, layout="{frame:06d}.npz")


@pytest.mark.parametrize(
    "layout, options, message",
    [
        ("{drive}/{frame}.label", {}, r"unknown fields \['drive'\]; valid: sequence, frame, scan_id, stem"),
        ("{frame}.txt", {}, "must end in .label or .npz"),
        ("{frame}.npz", {"embedding_dim": 16}, r"\['embedding_dim'\] apply to .label predictions"),
    ],
)
def test_bad_layouts_and_options(tmp_path, layout, options, message):
    write_npz(tmp_path / "000003.npz", 4, c=19)
    with pytest.raises(SegmenterError, match=message):
        PrecomputedSegmenter(tmp_path, layout=layout, **options)


def test_the_factory_needs_an_existing_folder(tmp_path):
    with pytest.raises(SegmenterError, match="needs the predictions folder"):
        make_segmenter("precomputed")
    with pytest.raises(SegmenterError, match="no such predictions folder"):
        make_segmenter("precomputed", checkpoint=tmp_path / "missing")
