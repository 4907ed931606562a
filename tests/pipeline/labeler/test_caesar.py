"""The assembled labelers on real (synthetic) scan pairs: CAESAR above the EYOC-style baseline with a
random-init teacher, well-formed outputs, failures as rows, every ablation a valid config."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.archives import open_archive
from pipeline.geometry import transform_points
from pipeline.labeler.base import LabelerOptionsError, labeler_config, make_labeler
from pipeline.labeler.caesar import ABLATIONS, _mutual_rows
from pipeline.labeler.dcrm import DcrmConfig, candidate_sets, pair_cues
from pipeline.labeler.inputs import PairInput, prepare_cloud, raw_index
from pipeline.labeler.knn import feature_topk
from pipeline.labeler.runner import PairLabelingRunner, build_teacher
from pipeline.pairs import pairs_of_archive
from pipeline.segmentation.base import make_segmenter
from pipeline.segmentation.oracle import OracleSegmenter
from schemas.labels import PairLabels

FAST_SATR = {"satr": {"steps_per_iteration": 3, "max_iterations": 2}}


@pytest.fixture(scope="module")
def archive(tmp_path_factory: pytest.TempPathFactory):
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    out = tmp_path_factory.mktemp("labeler")
    synthesize(out, SynthConfig(seed=9, layouts=("kitti",), kitti_lidar="hdl32e",
                                sequences=(SynthSequence(name="00", split="train", frames=36),)))  # fmt: skip
    return open_archive("kitti", out / "kitti")


@pytest.fixture(scope="module")
def pairs(archive):
    return pairs_of_archive(archive, ["00"], "train", seed=0, i_max=2)[:3]


def label_inlier_ratio(archive, pair, labels: PairLabels, radius_m: float = 0.6) -> float:
    src = archive.load(pair.sequence, pair.source).points
    tgt = archive.load(pair.sequence, pair.target).points
    moved = transform_points(pair.T_target_source, src[labels.source_index].astype(np.float64))
    return float((np.linalg.norm(moved - tgt[labels.target_index], axis=1) < radius_m).mean())


def run(archive, pairs, name: str, options: dict | None = None):
    teacher = build_teacher(None, random_seed=0, small=True)
    runner = PairLabelingRunner(teacher, make_labeler(name, options), make_segmenter("oracle"))
    return runner.label(archive, pairs)


def test_caesar_labels_are_cleaner_than_the_eyoc_baseline_with_a_random_teacher(archive, pairs) -> None:
    caesar = run(archive, pairs, "caesar", FAST_SATR)
    eyoc = run(archive, pairs, "eyoc")
    nn = run(archive, pairs, "nn")
    assert all(r.labels.status == "ok" for r in caesar + eyoc + nn)
    tir = {name: np.mean([label_inlier_ratio(archive, r.pair, r.labels) for r in rows])
           for name, rows in (("caesar", caesar), ("eyoc", eyoc), ("nn", nn))}  # fmt: skip
    assert tir["caesar"] > tir["eyoc"] > tir["nn"], tir
    assert tir["caesar"] > 0.8, tir


def test_caesar_output_is_well_formed(archive, pairs) -> None:
    [row] = run(archive, pairs[:1], "caesar", FAST_SATR | {"rls": {"num_labels": 300}})
    labels = row.labels
    n_src = archive.load(row.pair.sequence, row.pair.source).num_points
    n_tgt = archive.load(row.pair.sequence, row.pair.target).num_points
    assert labels.num_labels == 300
    assert labels.source_index.max() < n_src and labels.target_index.max() < n_tgt
    assert np.all((labels.weights >= 0) & (labels.weights <= 1))
    assert np.isfinite(labels.T_target_source).all() and np.isfinite(labels.pose_score)
    assert 1 <= labels.ar_before <= 5 and 1 <= labels.ar_after <= 5 and 1 <= labels.satr_iterations <= 2
    pairs_set = set(zip(labels.source_index.tolist(), labels.target_index.tolist(), strict=True))
    assert set(zip(labels.spd_source_index.tolist(), labels.spd_target_index.tolist(), strict=True)) <= pairs_set
    stages = [name for name, _ in labels.timings]
    assert stages == ["segment", "describe", "dcrm", "satr", "rls"]
    assert row.source_hash and row.target_hash


def test_no_dcrm_scores_labels_the_feature_nn_proposals_with_uniform_weights(archive, pairs) -> None:
    teacher = build_teacher(None, random_seed=0, small=True)
    pair = pairs[0]
    scans = [archive.load(pair.sequence, frame) for frame in (pair.source, pair.target)]
    source, target = (prepare_cloud(scan.points, teacher, OracleSegmenter()(scan)) for scan in scans)
    # without SATR the proposals are the teacher's feature NN of both directions, united (the first of each
    # top-K list: random-init features hold exact ties, which a top-1 search may break otherwise)
    _, forward = feature_topk(source.features, target.features, 5)
    _, backward = feature_topk(target.features, source.features, 5)
    nn_pairs = set(enumerate(forward[:, 0].tolist())) | {(s, t) for t, s in enumerate(backward[:, 0].tolist())}
    options = ABLATIONS["no DCRM scores"] | {"satr": {"enabled": False}}
    [plain] = make_labeler("caesar", options).label_batch([PairInput(source, target)])
    assert plain.status == "ok" and plain.n_proposals == len(nn_pairs)
    assert np.all(plain.weights == 1) and plain.ar_before == plain.ar_after == 1
    # with SATR: AR is 1 on every E-step, so the loop stops after one M-step; the weights stay uniform
    [row] = run(archive, [pair], "caesar", ABLATIONS["no DCRM scores"] | FAST_SATR)
    labels = row.labels
    assert labels.status == "ok" and np.all(labels.weights == 1)
    assert labels.ar_before == labels.ar_after == 1 and labels.satr_iterations == 1


def test_the_spd_mutual_check_reads_the_final_pass_and_equals_a_search(archive, pairs) -> None:
    """The labels' mutual-NN check takes each voxel's nearest neighbour from the DCRM pass over every voxel (the
    first of its candidates) and searches only the voxels that pass dropped: the same mask as searching all."""
    teacher = build_teacher(None, random_seed=0, small=True)
    pair = pairs[0]
    scans = [archive.load(pair.sequence, frame) for frame in (pair.source, pair.target)]
    source, target = (prepare_cloud(scan.points, teacher, OracleSegmenter()(scan)) for scan in scans)
    cues = pair_cues(PairInput(source, target), DcrmConfig())
    plain = candidate_sets(source.features, target.features, cues, DcrmConfig())
    # a threshold at the median similarity of the forward picks drops query voxels of both directions
    config = DcrmConfig(similarity_threshold=float(plain.forward.similarities.median()))
    result = candidate_sets(source.features, target.features, cues, config)
    assert result.forward.num_matches < source.num_voxels and result.backward.num_matches < target.num_voxels
    # labels: every source voxel with its nearest target voxel (mutual or not), and as many random pairs
    _, nearest = feature_topk(source.features, target.features, 1)
    generator = torch.Generator().manual_seed(0)
    sizes = (source.num_voxels, target.num_voxels)
    random_src, random_tgt = (torch.randint(n, (500,), generator=generator) for n in sizes)
    src_rows = torch.cat([torch.arange(source.num_voxels), random_src])
    tgt_rows = torch.cat([nearest[:, 0], random_tgt])
    known = (result.forward.nearest(source.num_voxels), result.backward.nearest(target.num_voxels))
    assert bool((known[0] < 0).any()) and bool((known[1] < 0).any())
    searched = _mutual_rows(source.features, target.features, src_rows, tgt_rows)
    assert 0 < int(searched.sum()) < len(searched)
    assert torch.equal(_mutual_rows(source.features, target.features, src_rows, tgt_rows, *known), searched)


def test_the_mutual_feature_nn_labels_are_the_mutual_nearest_neighbours(archive, pairs) -> None:
    """The feature-NN labeler with ``mutual``: both directions' neighbours from one pass over the similarities give
    the mutual pairs of a dense argmax (first of tied maxima) both ways."""
    teacher = build_teacher(None, random_seed=0, small=True)
    pair = pairs[0]
    scans = [archive.load(pair.sequence, frame) for frame in (pair.source, pair.target)]
    source, target = (prepare_cloud(scan.points, teacher, None) for scan in scans)
    [labels] = make_labeler("nn", {"mutual": True, "max_labels": 10**6}).label_batch([PairInput(source, target)])
    similarity = source.features @ target.features.T
    forward, backward = similarity.argmax(dim=1), similarity.argmax(dim=0)
    rows = torch.nonzero(backward[forward] == torch.arange(source.num_voxels)).flatten()
    expected = set(zip(raw_index(source, rows).tolist(), raw_index(target, forward[rows]).tolist(), strict=True))
    assert 0 < len(expected) < source.num_voxels
    assert set(zip(labels.source_index.tolist(), labels.target_index.tolist(), strict=True)) == expected


def test_a_pair_too_small_to_label_is_a_failed_row(archive, pairs, tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / "kitti"
    shutil.copytree(archive.root, copy)
    pair = pairs[0]
    scan = copy / "sequences" / "00" / "velodyne" / f"{pair.source:06d}.bin"
    np.zeros((10, 4), np.float32).tofile(scan)  # ten points at the origin
    labels_dir = copy / "sequences" / "00" / "labels" / f"{pair.source:06d}.label"
    np.zeros(10, np.uint32).tofile(labels_dir)
    [row] = run(open_archive("kitti", copy), [pair], "caesar", FAST_SATR)
    assert row.labels.status == "failed" and "too few points" in row.labels.error


def test_every_ablation_row_is_a_valid_config_and_typos_are_refused() -> None:
    for name, overrides in ABLATIONS.items():
        assert labeler_config("caesar", overrides) is not None, name
    with pytest.raises(LabelerOptionsError, match="satr"):
        labeler_config("caesar", {"satr": {"enabeld": False}})
    with pytest.raises(LabelerOptionsError, match="unknown labeler"):
        labeler_config("sc2", {})
