"""What a labeler consumes for one cloud: teacher features and segmenter outputs at voxel level.

Every voxel is represented by one raw point (``voxel_to_point``), so labels chosen among voxels map back to
raw-point indices of the scan without loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pipeline.fcgf import ResUNetBN2C
from pipeline.segmentation.base import SegmenterOutput
from pipeline.sparse import SparseTensor, Voxelization, voxelize


@dataclass(frozen=True)
class CloudInput:
    """One scan as the labeler sees it; M voxels, all tensors on the labeler's device."""

    points: np.ndarray  # (N, 3) float32 raw points, sensor frame
    voxel_coords: torch.Tensor  # (M, 4) int64 (batch 0, x, y, z) at the teacher's voxel size
    voxel_to_point: np.ndarray  # (M,) int64 representative raw point of each voxel
    positions: torch.Tensor  # (M, 3) float32 the representative points, sensor frame
    features: torch.Tensor  # (M, d_geo) float32 teacher features F_geo, L2-normalised
    sem_embeddings: torch.Tensor | None  # (M, d_sem) float32 F_sem at the representative points
    sem_probabilities: torch.Tensor | None  # (M, C) float32 softmax of F_sem's logits
    saliency: torch.Tensor | None = None  # (M,) float32 rho over ``saliency_neighbours`` neighbours (scan cache)
    saliency_neighbours: int | None = None  # the k of ``saliency``; None when it was not precomputed

    @property
    def num_voxels(self) -> int:
        return len(self.voxel_to_point)

    @property
    def has_semantics(self) -> bool:
        return self.sem_embeddings is not None and self.sem_probabilities is not None


@dataclass(frozen=True)
class VoxelCues:
    """A scan's teacher-independent products at the labeler's voxels (what the scan cache stores).

    Rows follow ``voxelize(points, voxel_size)``: ``voxel_to_point`` must equal that voxelisation's map.
    """

    voxel_to_point: np.ndarray  # (M,) int64 representative raw point of each voxel
    sem_embeddings: np.ndarray  # (M, d_sem) float32 F_sem at the representative points
    sem_probabilities: np.ndarray  # (M, C) float32 softmax of F_sem's logits there
    saliency: np.ndarray  # (M,) float32 geometric saliency rho of the representative points
    saliency_neighbours: int  # the k of ``saliency``


MIN_VOXELS = 32  # a cloud with fewer occupied voxels cannot give meaningful labels


@dataclass(frozen=True)
class PairInput:
    """A source -> target pair; the labeler estimates T_target_source itself (no ground truth here)."""

    source: CloudInput
    target: CloudInput

    def too_small(self) -> str | None:
        """Why the pair cannot be labeled for lack of points, or None."""
        if min(self.source.num_voxels, self.target.num_voxels) < MIN_VOXELS:
            return (
                f"too few points: {self.source.num_voxels} source and {self.target.num_voxels} target voxels "
                f"(< {MIN_VOXELS})"
            )
        return None


def prepare_cloud(
    points: np.ndarray,
    teacher: ResUNetBN2C,
    semantics: SegmenterOutput | None,
    device: torch.device | str = "cpu",
    cues: VoxelCues | None = None,
    voxels: Voxelization | None = None,
) -> CloudInput:
    """Voxelise ``points`` (N, 3) at the teacher's voxel size (or take ``voxels``, that voxelisation on
    ``device``), run the teacher in eval mode, attach F_sem.

    F_sem comes from ``semantics`` (per raw point) or, precomputed at these voxels, from ``cues`` (which also
    carry the saliency); a ``cues`` whose voxels are not this voxelisation's raises ValueError.
    """
    if voxels is None:
        voxels = voxelize(points, teacher.config.voxel_size, device=device)
    ones = torch.ones(len(voxels.coords), teacher.config.in_channels, device=device)
    was_training = teacher.training
    teacher.eval()
    with torch.no_grad():
        features = teacher(SparseTensor.from_coords(voxels.coords, ones)).features.float()
    teacher.train(was_training)
    voxel_to_point = voxels.voxel_to_point.cpu().numpy()
    sem_embeddings = sem_probabilities = saliency = None
    if cues is not None:
        if not np.array_equal(cues.voxel_to_point, voxel_to_point):
            raise ValueError(
                f"precomputed cues hold {len(cues.voxel_to_point)} voxels that are not this scan's "
                f"{len(voxel_to_point)} voxels at {teacher.config.voxel_size} m"
            )
        sem_embeddings = torch.from_numpy(cues.sem_embeddings).float().to(device)
        sem_probabilities = torch.from_numpy(cues.sem_probabilities).float().to(device)
        saliency = torch.from_numpy(cues.saliency).float().to(device)
    elif semantics is not None:
        if semantics.num_points != len(points):
            raise ValueError(f"segmenter output has {semantics.num_points} points, the scan {len(points)}")
        sem_embeddings = torch.from_numpy(semantics.embeddings[voxel_to_point]).float().to(device)
        sem_probabilities = torch.from_numpy(semantics.probabilities()[voxel_to_point]).float().to(device)
    return CloudInput(
        points=points,
        voxel_coords=voxels.coords,
        voxel_to_point=voxel_to_point,
        positions=torch.from_numpy(points[voxel_to_point].astype(np.float32)).to(device),
        features=features,
        sem_embeddings=sem_embeddings,
        sem_probabilities=sem_probabilities,
        saliency=saliency,
        saliency_neighbours=None if cues is None else cues.saliency_neighbours,
    )


def raw_index(cloud: CloudInput, voxel_rows: torch.Tensor | np.ndarray) -> np.ndarray:
    """(K,) int32 raw-point indices of voxel rows of ``cloud``."""
    rows = voxel_rows.cpu().numpy() if isinstance(voxel_rows, torch.Tensor) else np.asarray(voxel_rows)
    return cloud.voxel_to_point[rows.astype(np.int64)].astype(np.int32)
