"""Supervised FCGF: positives under the augmented ground truth, epoch logs, checkpoints, resume."""

import csv

import numpy as np
import pytest
import torch

from pipeline.archives import open_archive
from pipeline.fcgf import FCGFConfig, load_checkpoint
from pipeline.registration import make_features
from pipeline.supervised import LAST_CHECKPOINT, METRICS_CSV, SupervisedConfig, SupervisedTrainer, augmented_item
from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

TINY = FCGFConfig(encoder_channels=(8, 16, 16, 16), decoder_channels=(16, 16, 16, 16), conv1_kernel_size=3)


@pytest.fixture(scope="module")
def train_archive(tmp_path_factory):
    out = tmp_path_factory.mktemp("sup")
    sequences = (SynthSequence(name="00", split="train", frames=24), SynthSequence(name="06", split="val", frames=60))
    synthesize(out, SynthConfig(seed=11, sequences=sequences, layouts=("kitti",)))
    return open_archive("kitti", out / "kitti")


def test_augmented_positives_are_true_correspondences(train_archive):
    index = train_archive.index("00")
    src, tgt = train_archive.load("00", 0).points, train_archive.load("00", 4).points
    T = np.linalg.inv(index.pose_of(4)) @ index.pose_of(0)
    item = augmented_item(src, tgt, T, SupervisedConfig(fcgf=TINY), np.random.default_rng(0))
    assert len(item.pairs) > 1000
    residual = item.points_src_in_tgt[item.pairs[:, 0]] - item.points_tgt[item.pairs[:, 1]]
    assert torch.linalg.norm(residual, dim=1).max() <= 0.45 * 1.2 + 1e-6  # radius scales with the augmentation


def test_epochs_log_checkpoint_and_resume(train_archive, tmp_path):
    config = SupervisedConfig(fcgf=TINY, epochs=2, max_pairs_per_epoch=2, i_end=3, val_pairs_per_bin=1)
    logs = SupervisedTrainer(train_archive, tmp_path, config).run()
    assert [log.epoch for log in logs] == [0, 1] and all(0 <= log.val_rho5 <= 1 for log in logs)
    rows = list(csv.DictReader((tmp_path / METRICS_CSV).open()))
    assert [int(r["epoch"]) for r in rows] == [0, 1]
    assert (tmp_path / "tensorboard").is_dir() and any((tmp_path / "tensorboard").iterdir())
    # a longer run in the same folder resumes after the last finished epoch
    longer = SupervisedTrainer(train_archive, tmp_path, config.model_copy(update={"epochs": 3}))
    assert longer.start_epoch == 2
    assert [log.epoch for log in longer.run()] == [2]
    model, extra = load_checkpoint(tmp_path / LAST_CHECKPOINT)
    assert extra["epoch"] == 2 and model.config == TINY
    # the checkpoint's features plug into the evaluator by path
    features = make_features(str(tmp_path / LAST_CHECKPOINT))
    assert features(train_archive.load("06", 0).points).descriptors.shape[1] == TINY.out_channels


def test_resuming_with_another_network_is_refused(train_archive, tmp_path):
    config = SupervisedConfig(fcgf=TINY, epochs=1, max_pairs_per_epoch=1, val_pairs_per_bin=1)
    SupervisedTrainer(train_archive, tmp_path, config).run()
    wider = config.model_copy(update={"fcgf": TINY.model_copy(update={"out_channels": 16})})
    with pytest.raises(ValueError, match="another FCGF config"):
        SupervisedTrainer(train_archive, tmp_path, wider)


@pytest.mark.usefixtures("one_torch_thread")  # two threads sum in another order each run: 40 steps at lr 0.1 diverge
def test_training_raises_feature_match_recall_over_the_random_init(train_archive):
    """The reduced "it learns" check: 40 SGD steps on two adjacent-frame pairs (clouds cropped to 20 m) raise
    top-5 feature-match recall on those pairs well above the random init's."""
    from pipeline.fcgf import ResUNetBN2C, describe, hardest_contrastive_loss
    from pipeline.metrics import feature_match_recall
    from pipeline.supervised import _forward

    index = train_archive.index("00")
    config = SupervisedConfig(fcgf=TINY)  # the shipped recipe: FCGF's KITTI augmentation
    clouds = []
    for source, target in ((2, 3), (10, 11)):
        src, tgt = (train_archive.load("00", f).points for f in (source, target))
        src, tgt = src[np.linalg.norm(src, axis=1) < 20], tgt[np.linalg.norm(tgt, axis=1) < 20]
        clouds.append((src, tgt, np.linalg.inv(index.pose_of(target)) @ index.pose_of(source)))

    def rho5(model):
        values = []
        for src, tgt, T in clouds:
            a, b = describe(model, src), describe(model, tgt)
            values.append(feature_match_recall(a.points, b.points, a.features, b.features, T, max_points=1000)[5])
        return float(np.mean(values))

    torch.manual_seed(0)
    model = ResUNetBN2C(TINY)
    before = rho5(model)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)
    rng, generator = np.random.default_rng(0), torch.Generator().manual_seed(0)
    model.train()
    for step in range(40):
        src, tgt, T = clouds[step % 2]
        item = augmented_item(src, tgt, T, config, rng)
        f_src = _forward(model, [item.coords_src], torch.device("cpu"))[0]
        f_tgt = _forward(model, [item.coords_tgt], torch.device("cpu"))[0]
        loss = hardest_contrastive_loss(
            f_src, f_tgt, item.points_src_in_tgt, item.points_tgt, item.pairs, config.loss, generator
        ).total
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = rho5(model)
    assert after > 1.5 * before and after > before + 0.05, (before, after)


def test_cli_trains_resumes_and_names_a_bad_option(train_archive, tmp_path):
    import yaml
    from typer.testing import CliRunner

    from service.cli import app

    def train(*options: str):
        base = ["train-supervised", "--root", str(train_archive.root), "--out", str(tmp_path), "--small"]
        return CliRunner().invoke(app, [*base, "--max-pairs-per-epoch", "1", "--val-pairs-per-bin", "1", *options])

    result = train("--epochs", "1", "--max-yaw-deg", "5")
    assert result.exit_code == 0, result.output
    assert "val rho1" in result.output and (tmp_path / LAST_CHECKPOINT).exists()
    augment = yaml.safe_load((tmp_path / "config.yaml").read_text())["augment"]
    assert augment["max_yaw_deg"] == 5 and augment["max_tilt_deg"] == 0.4  # the rest stays FCGF's KITTI recipe
    again = train("--epochs", "2")
    assert again.exit_code == 0 and "resuming" in again.output and "epoch   1" in again.output, again.output
    bad = train("--max-yaw-deg", "-1")
    assert bad.exit_code == 2 and "--max-yaw-deg" in bad.output, bad.output
