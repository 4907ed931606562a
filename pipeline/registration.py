"""Registration for the evaluator: FPFH or FCGF features, and the estimators Open3D feature-matching RANSAC (the
protocol's) and ``sc2`` (feature matching + the labeler's SC2-PCR, ``pipeline.labeler.sc2pcr``).

Features and estimators sit behind two small protocols with registries, so that each plugs into the same
evaluator by name.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from pipeline.geometry import voxel_downsample_indices
from pipeline.labeler.knn import feature_topk, mutual_mask
from pipeline.labeler.sc2pcr import Sc2PcrConfig, sc2pcr
from pipeline.o3d import open3d


@dataclass(frozen=True)
class Features:
    """Keypoints of one scan with a descriptor each."""

    points: np.ndarray  # (M, 3) float64, sensor frame
    descriptors: np.ndarray  # (M, D) float32


@dataclass(frozen=True)
class RegistrationResult:
    T_target_source: np.ndarray  # (4, 4) float64 estimate
    n_inliers: int  # correspondences within the estimator's inlier threshold under the estimate
    seconds: float


class FeatureExtractor(Protocol):
    def __call__(self, points: np.ndarray) -> Features:
        """Describe a scan given its (N, 3) points."""
        ...


class Estimator(Protocol):
    def __call__(self, source: Features, target: Features, seed: int) -> RegistrationResult:
        """Estimate T_target_source from two described scans; deterministic given ``seed``."""
        ...


class FpfhConfig(BaseModel):
    """Open3D FPFH on a voxel-downsampled scan."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    voxel_m: float = Field(0.3, gt=0, description="voxel size of the downsampled keypoints")
    normal_radius_m: float = Field(0.9, gt=0, description="radius of the normal estimation (3 voxels)")
    feature_radius_m: float = Field(1.5, gt=0, description="radius of the FPFH histogram (5 voxels)")
    normal_max_nn: int = Field(30, ge=3)
    feature_max_nn: int = Field(100, ge=3)


class RansacConfig(BaseModel):
    """Open3D feature-matching RANSAC as EYOC's KITTI test script runs it.

    EYOC passes ``RANSACConvergenceCriteria(4000000, 10000)``; Open3D reads the second number as the confidence
    and clamps it to 1.0, at which the early stop never triggers: every one of the iterations runs. A confidence
    below 1 stops once ``log(1 - confidence) / log(1 - w^ransac_n)`` iterations have run for the best inlier
    ratio w so far, an option for quick runs that is not the protocol.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    n_points: int = Field(5000, ge=3, description="random keypoints kept per cloud before matching")
    distance_m: float = Field(0.3, gt=0, description="inlier distance threshold")
    ransac_n: int = Field(4, ge=3, description="correspondences per hypothesis")
    edge_length: float = Field(0.9, gt=0, le=1, description="edge-length checker similarity")
    max_iterations: int = Field(4_000_000, ge=1)
    confidence: float = Field(
        1.0, gt=0, le=1, description="early-stop confidence; 1.0 (the protocol's) runs every iteration"
    )
    mutual_filter: bool = False


class Fpfh:
    """FPFH descriptors (33-d) of a scan's voxel-downsampled points."""

    def __init__(self, config: FpfhConfig | None = None) -> None:
        self.config = config or FpfhConfig()

    def __call__(self, points: np.ndarray) -> Features:
        o3d = open3d()
        cfg = self.config
        keypoints = points[voxel_downsample_indices(points, cfg.voxel_m)].astype(np.float64)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(keypoints))
        cloud.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.normal_radius_m, max_nn=cfg.normal_max_nn)
        )
        fpfh = o3d.pipelines.registration.compute_fpfh_feature(
            cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.feature_radius_m, max_nn=cfg.feature_max_nn)
        )
        return Features(keypoints, np.asarray(fpfh.data, dtype=np.float32).T.copy())


class Ransac:
    """Open3D RANSAC over feature nearest-neighbour matches (no mutual filter by default)."""

    def __init__(self, config: RansacConfig | None = None) -> None:
        self.config = config or RansacConfig()

    def __call__(self, source: Features, target: Features, seed: int) -> RegistrationResult:
        o3d = open3d()
        reg = o3d.pipelines.registration
        cfg = self.config
        rng = np.random.default_rng(seed)
        start = time.perf_counter()
        src_cloud, src_feat = _subsample(source, cfg.n_points, rng)
        tgt_cloud, tgt_feat = _subsample(target, cfg.n_points, rng)
        o3d.utility.random.seed(int(rng.integers(2**31)))
        result = reg.registration_ransac_based_on_feature_matching(
            src_cloud,
            tgt_cloud,
            src_feat,
            tgt_feat,
            cfg.mutual_filter,
            cfg.distance_m,
            reg.TransformationEstimationPointToPoint(False),
            cfg.ransac_n,
            [
                reg.CorrespondenceCheckerBasedOnEdgeLength(cfg.edge_length),
                reg.CorrespondenceCheckerBasedOnDistance(cfg.distance_m),
            ],
            reg.RANSACConvergenceCriteria(cfg.max_iterations, cfg.confidence),
        )
        return RegistrationResult(
            np.asarray(result.transformation, dtype=np.float64).copy(),
            len(result.correspondence_set),
            time.perf_counter() - start,
        )


def _subsample(features: Features, n: int, rng: np.random.Generator) -> tuple[object, object]:
    """Open3D cloud + Feature of at most ``n`` random keypoints."""
    o3d = open3d()
    keep = rng.permutation(len(features.points))[:n] if len(features.points) > n else slice(None)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(features.points[keep]))
    feat = o3d.pipelines.registration.Feature()
    feat.data = features.descriptors[keep].T.astype(np.float64)
    return cloud, feat


class FcgfFeatures:
    """Learned FCGF descriptors of a checkpoint; keypoints are one raw point per occupied voxel."""

    def __init__(self, checkpoint: str | Path, device: str = "cpu") -> None:
        from pipeline.fcgf import load_checkpoint

        self.model, _ = load_checkpoint(checkpoint, device)
        self.device = device

    def __call__(self, points: np.ndarray) -> Features:
        from pipeline.fcgf import describe

        description = describe(self.model, points, self.device)
        return Features(description.points.astype(np.float64), description.features)


MATCH_CHUNK = 1024  # query rows per float64 similarity block of the sc2 estimator's matching: 1024 x 8000 is 66 MB


class Sc2PcrEstimatorConfig(BaseModel):
    """Feature NN matching (Euclidean, source -> target) + SC2-PCR, for the registration evaluator."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    n_points: int = Field(5000, ge=3, description="random keypoints kept per cloud before matching (protocol)")
    mutual_filter: bool = Field(False, description="keep only mutual feature nearest neighbours (protocol: off)")
    sc2: Sc2PcrConfig = Sc2PcrConfig()
    device: str = Field("cpu", description="torch device of matching and SC2-PCR")


class Sc2PcrEstimator:
    """The ``sc2`` estimator: same input and protocol as ``Ransac`` with SC2-PCR instead of RANSAC.

    ``config`` may be a RansacConfig, since the evaluator hands every estimator its ``ransac`` section: then
    only its matching settings (n_points, mutual_filter) are used and SC2-PCR runs with its KITTI defaults.
    ``n_inliers`` of the result counts correspondences within SC2-PCR's inlier threshold (0.6 m).
    Degenerate input (e.g. fewer than 3 keypoints) raises DegenerateCorrespondences.
    """

    def __init__(self, config: Sc2PcrEstimatorConfig | RansacConfig | None = None) -> None:
        if isinstance(config, RansacConfig):
            config = Sc2PcrEstimatorConfig(n_points=config.n_points, mutual_filter=config.mutual_filter)
        self.config = config or Sc2PcrEstimatorConfig()

    def __call__(self, source: Features, target: Features, seed: int) -> RegistrationResult:
        cfg = self.config
        rng = np.random.default_rng(seed)
        start = time.perf_counter()
        src_points, src_desc = _random_keypoints(source, cfg.n_points, rng)
        tgt_points, tgt_desc = _random_keypoints(target, cfg.n_points, rng)
        device = torch.device(cfg.device)
        src_rows, tgt_rows = match_features(
            torch.from_numpy(src_desc).to(device), torch.from_numpy(tgt_desc).to(device), cfg.mutual_filter
        )
        p = torch.from_numpy(src_points).to(device)[src_rows]
        q = torch.from_numpy(tgt_points).to(device)[tgt_rows]
        generator = torch.Generator().manual_seed(int(rng.integers(2**31)))
        result = sc2pcr(p, q, cfg.sc2, generator=generator)
        return RegistrationResult(
            result.T_target_source.cpu().numpy().copy(), result.n_inliers, time.perf_counter() - start
        )


def match_features(
    src_descriptors: torch.Tensor, tgt_descriptors: torch.Tensor, mutual: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Euclidean nearest target descriptor of every source descriptor (A, D), (B, D) -> rows (K,), (K,) int64.

    FPFH descriptors are not normalised, so the ranking is by ||a - b||^2 = |a|^2 - 2 a.b + |b|^2, computed
    as the dot product of [2a, -1] and [b, |b|^2] (float64) with the chunked ``feature_topk``.
    """
    a, b = src_descriptors.double(), tgt_descriptors.double()
    queries = torch.cat([2 * a, -torch.ones_like(a[:, :1])], dim=1)
    keys = torch.cat([b, b.square().sum(dim=1, keepdim=True)], dim=1)
    _, nn = feature_topk(queries, keys, 1, chunk=MATCH_CHUNK)
    src_rows = torch.arange(len(a), device=a.device)
    tgt_rows = nn[:, 0]
    if mutual:
        back_queries = torch.cat([2 * b, -torch.ones_like(b[:, :1])], dim=1)
        back_keys = torch.cat([a, a.square().sum(dim=1, keepdim=True)], dim=1)
        _, back = feature_topk(back_queries, back_keys, 1, chunk=MATCH_CHUNK)
        keep = mutual_mask(tgt_rows, back[:, 0])
        src_rows, tgt_rows = src_rows[keep], tgt_rows[keep]
    return src_rows, tgt_rows


def _random_keypoints(features: Features, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(points (M, 3) float64, descriptors (M, D) float32) of at most ``n`` random keypoints (as Ransac)."""
    if len(features.points) > n:
        keep = rng.permutation(len(features.points))[:n]
        return features.points[keep].astype(np.float64), features.descriptors[keep]
    return features.points.astype(np.float64), features.descriptors


ESTIMATORS: dict[str, Callable[..., Estimator]] = {"ransac": Ransac, "sc2": Sc2PcrEstimator}


def make_features(name: str, fpfh: FpfhConfig | None = None, device: str = "cpu") -> FeatureExtractor:
    """``"fpfh"`` (with its config) or the path of an FCGF checkpoint (loaded on ``device``)."""
    if name == "fpfh":
        return Fpfh(fpfh)
    if Path(name).is_file():
        return FcgfFeatures(name, device)
    raise ValueError(f"unknown features {name!r}; valid: fpfh, or the path of an FCGF checkpoint")


def make_estimator(name: str, **options: object) -> Estimator:
    if name not in ESTIMATORS:
        raise ValueError(f"unknown estimator {name!r}; valid: {', '.join(sorted(ESTIMATORS))}")
    return ESTIMATORS[name](**options)
