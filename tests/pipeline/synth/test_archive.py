"""The embedded default data set end to end: simulate, write both layouts, read them back."""

import numpy as np
import pytest
import yaml

from pipeline.archives import open_archive
from pipeline.geometry import transform_points
from pipeline.pairs import pairs_of_archive, with_ground_truth
from pipeline.synth.archive import SynthConfig, SynthSequence, parse_sequences, synthesize
from pipeline.synth.lidar import LabelledScene
from pipeline.synth.world import WorldConfig, build_world
from schemas.semantics import TRAIN_CLASSES


def test_both_layouts_read_back(synthetic_archive):
    kitti = open_archive("kitti", synthetic_archive / "kitti")
    nusc = open_archive("nuscenes", synthetic_archive / "nuscenes")
    assert kitti.sequences("test") == ["08"] and kitti.sequences("train") == []
    assert nusc.sequences("test") == ["scene-0008"]
    assert len(kitti.index("08").frames) == 70
    assert len(nusc.index("scene-0008").frames) == 15  # 6.9 s of driving at 2 Hz key frames
    scan = kitti.load("08", 0)
    assert 60_000 < scan.num_points < 140_000 and scan.labels is not None
    present = {TRAIN_CLASSES[i] for i in np.unique(scan.labels)}
    assert {"road", "sidewalk", "building", "car"} <= present
    assert 15_000 < nusc.load("scene-0008", 0).num_points < 45_000


def test_ground_truth_poses_are_rigid_and_consistent(synthetic_archive):
    kitti = open_archive("kitti", synthetic_archive / "kitti")
    index = kitti.index("08")
    for T in index.T_world_sensor:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    pair = with_ground_truth(index, 0, 20)
    R = pair.T_target_source[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert 10.0 < pair.distance_m < 40.0


@pytest.mark.parametrize("dataset, sequence", [("kitti", "08"), ("nuscenes", "scene-0008")])
def test_scans_lie_on_the_world_they_came_from(synthetic_archive, dataset, sequence):
    """Both layouts scan the same world: their static points, moved by their poses, lie on its mesh."""
    world = build_world(WorldConfig(), seed=7 * 1009)  # the test sequence's world seed
    scene = LabelledScene(world.static)
    archive = open_archive(dataset, synthetic_archive / dataset)
    scan = archive.load(sequence, 3)
    points = scan.points
    if scan.labels is not None:  # drop cars (moving ones are not in the static mesh); nuScenes has no labels
        points = points[scan.labels != TRAIN_CLASSES.index("car")]
    distance = scene.distance(transform_points(scan.T_world_sensor, points))
    assert np.median(distance) < 0.03 and np.quantile(distance, 0.9) < 0.1


def test_generation_is_deterministic_from_the_seed(tmp_path):
    config = SynthConfig(seed=3, sequences=(SynthSequence(name="00", split="train", frames=3),), layouts=("kitti",))
    synthesize(tmp_path / "a", config)
    synthesize(tmp_path / "b", config)
    synthesize(tmp_path / "c", config.model_copy(update={"seed": 4}))
    hashes = {k: open_archive("kitti", tmp_path / k / "kitti").load("00", 2).content_hash for k in "abc"}
    assert hashes["a"] == hashes["b"] != hashes["c"]
    saved = yaml.safe_load((tmp_path / "a" / "synth.yaml").read_text())
    assert SynthConfig.model_validate(saved) == config


def test_sequence_specs():
    assert parse_sequences("00:train:300, 08:test:50") == (
        SynthSequence(name="00", split="train", frames=300),
        SynthSequence(name="08", split="test", frames=50),
    )
    with pytest.raises(ValueError, match="NAME:SPLIT:FRAMES"):
        parse_sequences("08:test")
    with pytest.raises(ValueError, match="split"):
        parse_sequences("08:holdout:10")


def test_training_pairs_follow_each_archive_protocol(synthetic_archive):
    kitti = open_archive("kitti", synthetic_archive / "kitti")
    nusc = open_archive("nuscenes", synthetic_archive / "nuscenes")
    kitti_pairs = pairs_of_archive(kitti, ["08"], "train", seed=0, i_max=3)
    nusc_pairs = pairs_of_archive(nusc, ["scene-0008"], "train", seed=0, i_max=5)
    assert [p.source for p in kitti_pairs] == list(range(0, 70, 11))[: len(kitti_pairs)]
    assert [p.source for p in nusc_pairs] == [0, 8] and all(p.distance_m <= 100.0 for p in nusc_pairs)
