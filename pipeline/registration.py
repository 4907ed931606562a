"""Training-free registration: FPFH features and Open3D feature-matching RANSAC (the protocol's estimator).

Features and estimators sit behind two small protocols with registries, so that later components (learned
FCGF features, the project's SC2-PCR) plug into the same evaluator by name.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pipeline.geometry import voxel_downsample_indices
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


def _sc2(**options: Any) -> Estimator:
    """SC2-PCR (pipeline.labeler.sc2pcr), imported on use: that module imports this one."""
    from pipeline.labeler.sc2pcr import Sc2PcrEstimator

    return Sc2PcrEstimator(**options)


ESTIMATORS: dict[str, Callable[..., Estimator]] = {"ransac": Ransac, "sc2": _sc2}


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
