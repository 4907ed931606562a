"""The built-in sparse-conv UNet: shapes on a real scan, a short training that learns, checkpoints, resuming."""

import csv

import numpy as np
import pytest
import torch

from pipeline.archives import open_archive
from pipeline.segmentation import SegmenterError, make_segmenter
from pipeline.segmentation.metrics import evaluate_segmenter
from pipeline.segmentation.unet import (
    SYNTH_CLASS_IDS,
    SegUNet,
    TrainConfig,
    UNetConfig,
    UNetSegmenter,
    load_unet_checkpoint,
    load_unet_segmenter,
    save_unet_checkpoint,
    scan_keys,
    train_unet,
    voxel_majority_labels,
)
from pipeline.sparse import voxelize

TINY = UNetConfig(voxel_size=0.4, encoder_channels=(8, 16, 24, 32), decoder_channels=(16, 16, 24))
TINY_TRAIN = TrainConfig(epochs=8, batch_size=2, learning_rate=0.02, lr_decay=1.0, weight_scans=4)
BIG_CLASSES = (9, 11, 13)  # road, sidewalk, building


def test_forward_shapes_on_the_real_scan(real_scan):
    torch.manual_seed(0)
    output = UNetSegmenter(SegUNet(TINY))(real_scan)
    n = real_scan.num_points
    assert output.embeddings.shape == (n, 16) and output.logits.shape == (n, len(SYNTH_CLASS_IDS))
    np.testing.assert_allclose(np.linalg.norm(output.embeddings, axis=1), 1.0, rtol=1e-5)
    assert output.to_semantickitti.tolist() == list(SYNTH_CLASS_IDS) == [1, 9, 11, 13, 14, 15, 16, 17, 18, 19]
    # the points of a voxel share its outputs
    point_to_voxel = voxelize(real_scan.points, TINY.voxel_size).point_to_voxel.numpy()
    same_voxel = np.flatnonzero(point_to_voxel == np.bincount(point_to_voxel).argmax())
    assert len(same_voxel) > 1
    rows = output.logits[same_voxel]
    np.testing.assert_array_equal(rows, np.broadcast_to(rows[0], rows.shape))


def test_voxel_labels_are_the_majority_of_labelled_points():
    labels = torch.tensor([0, 0, 0, 9, 13, 13, 0, 1])
    point_to_voxel = torch.tensor([0, 0, 0, 0, 1, 1, 2, 1])
    assert voxel_majority_labels(labels, point_to_voxel, 3).tolist() == [9, 13, 0]


@pytest.fixture(scope="module")
def trained(synthetic_archive, tmp_path_factory):
    """TINY trained on 4 synthetic scans for 8 epochs: (archive, keys, checkpoint path, epoch logs)."""
    archive = open_archive("kitti", synthetic_archive / "kitti")
    keys = scan_keys(archive, ["08"], max_scans=4)
    out = tmp_path_factory.mktemp("unet") / "tiny.pt"
    logs = train_unet(archive, keys, TINY, TINY_TRAIN, out)
    return archive, keys, out, logs


def test_short_training_lowers_the_loss_and_beats_chance(trained):
    archive, keys, out, logs = trained
    assert [log.epoch for log in logs] == list(range(1, 9))
    assert logs[-1].loss < 0.7 * logs[0].loss
    scores, _ = evaluate_segmenter(load_unet_segmenter(out), [archive.load(*key) for key in keys])
    big_miou = np.nanmean(scores.iou[[c - 1 for c in BIG_CLASSES]])
    # measured 0.51 (road 0.76, building 0.70, sidewalk 0.09); predicting "road" everywhere gives about 0.16
    assert big_miou > 0.35, scores.to_dict()


def test_checkpoint_round_trip_gives_identical_outputs(trained, tmp_path):
    archive, keys, out, _ = trained
    scan = archive.load(*keys[0])
    model, state = load_unet_checkpoint(out)
    assert state is not None and state.epochs_done == 8 and state.config == TINY_TRAIN
    save_unet_checkpoint(tmp_path / "copy.pt", model)
    first = make_segmenter("unet", checkpoint=out)(scan)
    second = load_unet_segmenter(tmp_path / "copy.pt")(scan)
    np.testing.assert_array_equal(first.logits, second.logits)
    np.testing.assert_array_equal(first.embeddings, second.embeddings)
    assert load_unet_checkpoint(tmp_path / "copy.pt")[1] is None


def test_training_resumes_from_its_checkpoint(trained, tmp_path):
    archive, keys, out, _ = trained
    resumed = tmp_path / "resumed.pt"
    resumed.write_bytes(out.read_bytes())
    logs = train_unet(archive, keys, TINY, TINY_TRAIN.model_copy(update={"epochs": 9}), resumed)
    assert [log.epoch for log in logs] == [9]
    rows = list(csv.DictReader(resumed.with_suffix(".csv").open()))
    assert [row["epoch"] for row in rows] == ["9"] and float(rows[0]["loss"]) > 0
    assert len(list(csv.DictReader(out.with_suffix(".csv").open()))) == 8
    with pytest.raises(ValueError, match=r"other settings: voxel_size=0\.4 \(given 0\.5\)"):
        train_unet(archive, keys, TINY.model_copy(update={"voxel_size": 0.5}), TINY_TRAIN, resumed)


@pytest.mark.parametrize(
    "content, message",
    [(b"not a checkpoint", "not a readable torch checkpoint"), (None, "no such checkpoint file")],
)
def test_bad_checkpoints_are_refused(tmp_path, content, message):
    path = tmp_path / "ckpt.pt"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(SegmenterError, match=message):
        load_unet_segmenter(path)


def test_a_foreign_checkpoint_is_refused(tmp_path):
    torch.save({"schema_version": 1, "config": {}, "state_dict": {}}, tmp_path / "fcgf.pt")
    with pytest.raises(SegmenterError, match=r"holds None, expected a caesar\.segmentation\.unet checkpoint"):
        load_unet_segmenter(tmp_path / "fcgf.pt")
    with pytest.raises(SegmenterError, match="needs a checkpoint"):
        make_segmenter("unet")
