"""Helpers the labeler tests share: a cropped synthetic scan pair, clouds without a teacher, and features whose
true match sits at a known place of the feature-space top K."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from pipeline.archives import open_archive
from pipeline.geometry import relative_pose, transform_points
from pipeline.labeler.dcrm import geometric_saliency
from pipeline.labeler.inputs import CloudInput, PairInput
from pipeline.segmentation.base import SegmenterOutput
from pipeline.segmentation.oracle import OracleSegmenter
from pipeline.sparse import voxelize
from schemas.scan import Scan

VOXEL_M = 0.5  # coarse voxels keep the test clouds at about 2-3k voxels
CROP_M = 18.0  # and so does a crop around the sensor
GROUP = 5  # target voxels per feature-space cluster: the true match is somewhere in a top-5 list
MATCH_FIELDS = ("src_rows", "tgt_rows", "ranks", "scores", "similarities", "candidates", "candidate_scores")


def load_pair(archive_root: Path, source: int = 0, target: int = 2) -> tuple[Scan, Scan, np.ndarray]:
    """Two cropped scans of the sequence and the ground truth T_target_source."""
    archive = open_archive("kitti", archive_root)
    scans = []
    for frame in (source, target):
        scan = archive.load("08", frame)
        keep = np.linalg.norm(scan.points[:, :2], axis=1) < CROP_M
        assert scan.labels is not None
        scans.append(
            Scan(
                scan_id=scan.scan_id,
                sequence=scan.sequence,
                frame=scan.frame,
                points=scan.points[keep],
                intensity=scan.intensity[keep],
                T_world_sensor=scan.T_world_sensor,
                content_hash=scan.content_hash,
                labels=scan.labels[keep],
            )
        )
    assert scans[0].T_world_sensor is not None and scans[1].T_world_sensor is not None
    return scans[0], scans[1], relative_pose(scans[1].T_world_sensor, scans[0].T_world_sensor)


def make_cloud(scan: Scan, features_for: np.ndarray | None, semantics: SegmenterOutput | None) -> CloudInput:
    """A CloudInput at VOXEL_M without a teacher; features (M, d) are set later by ``with_features``."""
    voxels = voxelize(scan.points, VOXEL_M)
    voxel_to_point = voxels.voxel_to_point.numpy()
    num_voxels = len(voxel_to_point)
    features = torch.zeros(num_voxels, 32) if features_for is None else torch.from_numpy(features_for).float()
    return CloudInput(
        points=scan.points,
        voxel_coords=voxels.coords,
        voxel_to_point=voxel_to_point,
        positions=torch.from_numpy(scan.points[voxel_to_point].astype(np.float32)),
        features=features,
        sem_embeddings=None if semantics is None else torch.from_numpy(semantics.embeddings[voxel_to_point]),
        sem_probabilities=None if semantics is None else torch.from_numpy(semantics.probabilities()[voxel_to_point]),
    )


def with_features(cloud: CloudInput, features: np.ndarray) -> CloudInput:
    return CloudInput(**{**cloud.__dict__, "features": F.normalize(torch.from_numpy(features).float(), dim=1)})


def true_matches(pair: PairInput, T_target_source: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M,) nearest target voxel of every transformed source voxel and (M,) whether it is within one voxel."""
    moved = transform_points(T_target_source, pair.source.positions.numpy().astype(np.float64))
    distance, match = cKDTree(pair.target.positions.numpy()).query(moved)
    return match, distance <= VOXEL_M


def clustered_features(
    pair: PairInput,
    T_target_source: np.ndarray,
    target_order: np.ndarray,
    seed: int,
    dim: int = 32,
    noise: float = 0.05,
) -> PairInput:
    """Teacher-like features whose true match is inside the top-5 but at a random place in it.

    Target voxels are cut into clusters of GROUP consecutive rows of ``target_order``; each cluster shares a
    random code plus noise. A source voxel with a true match gets the code of its match's cluster plus noise
    (so the NN is right about 1 time in 5), one without gets a random feature.
    """
    rng = np.random.default_rng(seed)
    num_target = pair.target.num_voxels
    cluster = np.empty(num_target, dtype=np.int64)
    cluster[target_order] = np.arange(num_target) // GROUP
    codes = rng.standard_normal((cluster.max() + 1, dim))
    codes /= np.linalg.norm(codes, axis=1, keepdims=True)
    features_tgt = codes[cluster] + noise * rng.standard_normal((num_target, dim))
    match, has_match = true_matches(pair, T_target_source)
    features_src = np.where(
        has_match[:, None],
        codes[cluster[match]] + noise * rng.standard_normal((len(match), dim)),
        rng.standard_normal((len(match), dim)),
    )
    return PairInput(with_features(pair.source, features_src), with_features(pair.target, features_tgt))


def build_pair(source: Scan, target: Scan, segmenter: OracleSegmenter | None) -> PairInput:
    sem_src = None if segmenter is None else segmenter(source)
    sem_tgt = None if segmenter is None else segmenter(target)
    return PairInput(make_cloud(source, None, sem_src), make_cloud(target, None, sem_tgt))


def saliency_sorted(pair: PairInput, seed: int) -> np.ndarray:
    """Target rows by saliency (random among equal values): clusters of similar geometry, mixed classes."""
    rho = geometric_saliency(pair.target.positions, 48).numpy()
    rng = np.random.default_rng(seed)
    return np.lexsort((rng.random(len(rho)), rho))
