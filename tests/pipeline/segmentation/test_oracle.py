"""The oracle: ground truth as confident one-hot logits and fixed class embeddings."""

import numpy as np
import pytest

from pipeline.segmentation import SegmenterError, make_segmenter
from pipeline.segmentation.oracle import OracleSegmenter, class_embeddings
from schemas.semantics import TRAIN_CLASSES
from tests.pipeline.segmentation.helpers import make_scan


def test_predicted_ids_are_the_labels(labelled_scan):
    output = OracleSegmenter()(labelled_scan)
    np.testing.assert_array_equal(output.semantickitti_ids(), labelled_scan.labels)
    assert output.class_names == TRAIN_CLASSES and output.num_classes == 20


def test_probabilities_are_confident_and_sum_to_one(labelled_scan):
    probabilities = OracleSegmenter(logit_scale=10.0)(labelled_scan).probabilities()
    np.testing.assert_allclose(probabilities.sum(axis=1), 1.0, rtol=1e-6)
    assert probabilities.max(axis=1).min() > 0.999


def test_embeddings_are_one_fixed_unit_vector_per_class(labelled_scan):
    output = OracleSegmenter(embedding_dim=24, seed=3)(labelled_scan)
    labels = labelled_scan.labels
    for class_id in np.unique(labels):
        rows = output.embeddings[labels == class_id]
        np.testing.assert_array_equal(rows, np.broadcast_to(rows[0], rows.shape))
    gram = output.embeddings @ output.embeddings.T
    np.testing.assert_allclose(gram, (labels[:, None] == labels[None, :]).astype(np.float32), atol=1e-5)
    again = OracleSegmenter(embedding_dim=24, seed=3)(labelled_scan)
    np.testing.assert_array_equal(again.embeddings, output.embeddings)


def test_class_embeddings_need_room_for_every_class():
    with pytest.raises(SegmenterError, match="embedding_dim must be >= the 20 classes"):
        class_embeddings(20, 8, seed=0)


def test_a_scan_without_labels_is_a_clear_error():
    with pytest.raises(SegmenterError, match="needs ground-truth labels"):
        OracleSegmenter()(make_scan(None))


def test_the_factory_refuses_a_checkpoint():
    assert make_segmenter("oracle").name == "oracle"
    with pytest.raises(SegmenterError, match="takes no checkpoint"):
        make_segmenter("oracle", checkpoint="weights.pt")
