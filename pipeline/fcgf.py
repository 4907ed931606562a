"""FCGF (Choy et al. 2019): the ResUNetBN2C backbone on ``pipeline.sparse``, its hardest-contrastive loss,
checkpoints and a one-call inference helper."""

from __future__ import annotations

import pickle
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from scipy.spatial import cKDTree
from torch import nn

from pipeline.rows import take_rows
from pipeline.sparse import (
    CoordinateManager,
    RowMaps,
    SparseBatchNorm,
    SparseConv3d,
    SparseConvTranspose3d,
    SparseTensor,
    cat,
    relu,
    sparse_conv,
    two_conv_maps,
    voxelize,
)

CHECKPOINT_VERSION = 1
_CHECKPOINT_KEYS = ("schema_version", "config", "state_dict")


class FCGFConfig(BaseModel):
    """ResUNetBN2C hyper-parameters; the defaults are FCGF's outdoor (KITTI) model, about 8.76 M parameters."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    in_channels: int = Field(1, ge=1, description="input feature width (FCGF feeds the constant 1 per voxel)")
    out_channels: int = Field(32, ge=1, description="descriptor width")
    encoder_channels: tuple[int, int, int, int] = Field(
        (32, 64, 128, 256), description="output widths of conv1..conv4 (tensor strides 1, 2, 4, 8)"
    )
    decoder_channels: tuple[int, int, int, int] = Field(
        (64, 64, 64, 128),
        description="output widths of conv1_tr..conv4_tr, same level order as encoder_channels (FCGF's "
        "TR_CHANNELS[1:]): conv4_tr, the deepest, has 128; conv1_tr is the 1x1 conv to 64",
    )
    conv1_kernel_size: int = Field(5, ge=1, description="kernel of the first conv: 5 outdoors, 7 indoors; odd")
    bn_momentum: float = Field(0.05, gt=0, le=1, description="BatchNorm running-statistics momentum")
    voxel_size: float = Field(0.3, gt=0, description="voxel edge in metres (0.3 for KITTI and nuScenes)")
    normalize_feature: bool = Field(True, description="L2-normalise the output descriptors")

    @field_validator("conv1_kernel_size")
    @classmethod
    def _odd_kernel(cls, value: int) -> int:
        if value % 2 == 0:
            raise ValueError(f"conv1_kernel_size must be odd (a submanifold conv), got {value}")
        return value


SMALL_FCGF = FCGFConfig(encoder_channels=(16, 32, 64, 96), decoder_channels=(32, 32, 32, 64))
"""A narrow variant (about 1.7 M parameters) for CPU runs, the demo and tests."""


class BasicBlockBN(nn.Module):
    """Two k3 submanifold convs with BatchNorm and an identity residual: relu(bn(conv(relu(bn(conv(x))))) + x)."""

    def __init__(self, channels: int, bn_momentum: float) -> None:
        super().__init__()
        self.conv1 = SparseConv3d(channels, channels, kernel_size=3)
        self.norm1 = SparseBatchNorm(channels, momentum=bn_momentum)
        self.conv2 = SparseConv3d(channels, channels, kernel_size=3)
        self.norm2 = SparseBatchNorm(channels, momentum=bn_momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.norm2(self.conv2(relu(self.norm1(self.conv1(x)))))
        return relu(out.replace_features(out.features + x.features))

    def forward_rows(
        self,
        features: Callable[[torch.Tensor], torch.Tensor],
        manager: CoordinateManager,
        rows: torch.Tensor,
        maps: RowMaps | None = None,
    ) -> torch.Tensor:
        """The block's output at stride-1 voxels ``rows`` (R,) only: (R, C).

        ``features(input_rows)`` gives the input features (S, C) of the rows it is asked for, so callers compute
        them only there. conv2 runs on its outputs ``rows`` and conv1 on their neighbours (kernel maps restricted
        to those output rows), so the cost follows R, not the cloud. BatchNorm takes its statistics from the rows
        it sees, so in training mode the result equals ``forward``'s rows when ``rows`` is every voxel; in eval
        mode it equals them for any rows. ``maps``: ``self.row_maps(manager, rows)``, for callers that run the block
        on the same rows again (an M-step's SGD steps).
        """
        rows_in, first, second = maps or self.row_maps(manager, rows)
        x = features(rows_in)
        hidden = torch.relu(self.norm1.norm(sparse_conv(x, self.conv1.weight, first)))
        out = self.norm2.norm(sparse_conv(hidden, self.conv2.weight, second))
        return torch.relu(out + x[torch.searchsorted(rows_in, rows)])

    def row_maps(self, manager: CoordinateManager, rows: torch.Tensor) -> RowMaps:
        """The restricted kernel maps of ``forward_rows`` at ``rows``."""
        return two_conv_maps(manager.kernel_map(1, 1, self.conv1.kernel_size), rows)


class ResUNetBN2C(nn.Module):
    """FCGF's sparse residual UNet; module names follow the original so that state dicts read the same.

    Encoder: conv1 (k ``conv1_kernel_size``, stride 1), conv2..conv4 (k3, stride 2), each + BN + BasicBlock (which
    ends in a ReLU). Decoder: conv4_tr..conv2_tr (transposed k3, stride 2) + BN + BasicBlock, each concatenated
    [upsampled, skip] with the encoder output of its level; conv1_tr (1x1) + ReLU; final 1x1 conv with bias.
    No bias elsewhere. Forward: SparseTensor at stride 1, features (M, in_channels) -> features (M, out_channels).
    """

    def __init__(self, config: FCGFConfig) -> None:
        super().__init__()
        self.config = config
        enc, dec, momentum = config.encoder_channels, config.decoder_channels, config.bn_momentum
        self.conv1 = SparseConv3d(config.in_channels, enc[0], kernel_size=config.conv1_kernel_size)
        self.norm1 = SparseBatchNorm(enc[0], momentum=momentum)
        self.block1 = BasicBlockBN(enc[0], momentum)
        self.conv2 = SparseConv3d(enc[0], enc[1], kernel_size=3, stride=2)
        self.norm2 = SparseBatchNorm(enc[1], momentum=momentum)
        self.block2 = BasicBlockBN(enc[1], momentum)
        self.conv3 = SparseConv3d(enc[1], enc[2], kernel_size=3, stride=2)
        self.norm3 = SparseBatchNorm(enc[2], momentum=momentum)
        self.block3 = BasicBlockBN(enc[2], momentum)
        self.conv4 = SparseConv3d(enc[2], enc[3], kernel_size=3, stride=2)
        self.norm4 = SparseBatchNorm(enc[3], momentum=momentum)
        self.block4 = BasicBlockBN(enc[3], momentum)
        self.conv4_tr = SparseConvTranspose3d(enc[3], dec[3], kernel_size=3, stride=2)
        self.norm4_tr = SparseBatchNorm(dec[3], momentum=momentum)
        self.block4_tr = BasicBlockBN(dec[3], momentum)
        self.conv3_tr = SparseConvTranspose3d(enc[2] + dec[3], dec[2], kernel_size=3, stride=2)
        self.norm3_tr = SparseBatchNorm(dec[2], momentum=momentum)
        self.block3_tr = BasicBlockBN(dec[2], momentum)
        self.conv2_tr = SparseConvTranspose3d(enc[1] + dec[2], dec[1], kernel_size=3, stride=2)
        self.norm2_tr = SparseBatchNorm(dec[1], momentum=momentum)
        self.block2_tr = BasicBlockBN(dec[1], momentum)
        self.conv1_tr = SparseConv3d(enc[0] + dec[1], dec[0], kernel_size=1)
        self.final = SparseConv3d(dec[0], config.out_channels, kernel_size=1, bias=True)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.stride != 1 or x.features.shape[1] != self.config.in_channels:
            raise ValueError(
                f"expected a stride-1 tensor with {self.config.in_channels} feature channels, "
                f"got stride {x.stride} with {x.features.shape[1]}"
            )
        # encoder; a block ends in a ReLU, so its output is both the next input and the skip (FCGF's extra
        # relu(block(...)) is the identity there and is left out)
        out_s1 = self.block1(self.norm1(self.conv1(x)))
        out_s2 = self.block2(self.norm2(self.conv2(out_s1)))
        out_s4 = self.block3(self.norm3(self.conv3(out_s2)))
        out_s8 = self.block4(self.norm4(self.conv4(out_s4)))
        # decoder: upsample, then concatenate [upsampled, skip]
        out = self.block4_tr(self.norm4_tr(self.conv4_tr(out_s8)))
        out = self.block3_tr(self.norm3_tr(self.conv3_tr(cat(out, out_s4))))
        out = self.block2_tr(self.norm2_tr(self.conv2_tr(cat(out, out_s2))))
        out = self.final(relu(self.conv1_tr(cat(out, out_s1))))
        if self.config.normalize_feature:
            return out.replace_features(F.normalize(out.features, dim=1))
        return out


class HardestContrastiveConfig(BaseModel):
    """FCGF's hardest-contrastive loss with its KITTI settings."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    num_positive_pairs: int = Field(1024, ge=1, description="positive pairs sampled per pair of clouds")
    pool_size: int = Field(256, ge=1, description="voxels sampled per cloud as the hardest-negative pool")
    positive_margin: float = Field(0.1, ge=0, description="squared feature distance below which positives cost 0")
    negative_margin: float = Field(1.4, gt=0, description="feature distance beyond which negatives cost 0")
    positive_radius_m: float = Field(
        0.45, gt=0, description="target voxels this close to a transformed source voxel are positives (1.5 voxels)"
    )


@dataclass(frozen=True)
class ContrastiveLoss:
    """Scalar terms; ``total = positive + negative``."""

    total: torch.Tensor
    positive: torch.Tensor
    negative: torch.Tensor


def positive_pairs(points_src_in_tgt: np.ndarray, points_tgt: np.ndarray, radius: float) -> np.ndarray:
    """(P, 2) int64 (source row, target row) of every pair within ``radius``, sorted by source then target.

    points_src_in_tgt: (M, 3) source voxels mapped into the target frame; points_tgt: (N, 3).
    """
    neighbours = cKDTree(points_tgt).query_ball_point(points_src_in_tgt, r=radius, return_sorted=True)
    counts = np.fromiter((len(row) for row in neighbours), dtype=np.int64, count=len(neighbours))
    if counts.sum() == 0:
        return np.zeros((0, 2), dtype=np.int64)
    rows_src = np.repeat(np.arange(len(neighbours), dtype=np.int64), counts)
    rows_tgt = np.concatenate([np.asarray(row, dtype=np.int64) for row in neighbours])
    return np.stack([rows_src, rows_tgt], axis=1)


def hardest_contrastive_loss(
    features_src: torch.Tensor,
    features_tgt: torch.Tensor,
    points_src_in_tgt: torch.Tensor,
    points_tgt: torch.Tensor,
    pairs: torch.Tensor,
    config: HardestContrastiveConfig,
    generator: torch.Generator,
) -> ContrastiveLoss:
    """FCGF's hardest-contrastive loss between two clouds at voxel level.

    features_src (M, C), features_tgt (N, C); points_src_in_tgt (M, 3) and points_tgt (N, 3) in the target frame;
    pairs (P, 2) int64 positives (``positive_pairs``). Samples up to ``num_positive_pairs`` pairs and a pool of
    ``pool_size`` voxels per cloud with the CPU ``generator``. positive = mean relu(||f_s - f_t||^2 - m_pos);
    each anchor's hardest negative is its nearest pool feature in the other cloud among pool voxels farther than
    ``positive_radius_m`` from it (so never one of its positives); negative = the mean over both directions of
    mean relu(m_neg - d_min)^2. Anchors whose whole pool lies within the radius are left out. With no pairs the
    loss is a zero that still backpropagates.
    """
    zero = 0.0 * (features_src.sum() + features_tgt.sum())
    if len(pairs) == 0:
        return ContrastiveLoss(zero, zero, zero)
    device = features_src.device
    pairs = pairs[_sample(len(pairs), config.num_positive_pairs, generator).to(device)]
    pool_src = _sample(len(features_src), config.pool_size, generator).to(device)
    pool_tgt = _sample(len(features_tgt), config.pool_size, generator).to(device)
    anchor_src, anchor_tgt = pairs[:, 0], pairs[:, 1]
    f_src, f_tgt = take_rows(features_src, anchor_src), take_rows(features_tgt, anchor_tgt)
    positive = F.relu((f_src - f_tgt).square().sum(dim=1) - config.positive_margin).mean()
    negative_src = _hardest_negative_term(
        f_src, features_tgt[pool_tgt], points_src_in_tgt[anchor_src], points_tgt[pool_tgt], config, zero
    )
    negative_tgt = _hardest_negative_term(
        f_tgt, features_src[pool_src], points_tgt[anchor_tgt], points_src_in_tgt[pool_src], config, zero
    )
    negative = (negative_src + negative_tgt) / 2
    return ContrastiveLoss(positive + negative, positive, negative)


def _sample(num_rows: int, max_count: int, generator: torch.Generator) -> torch.Tensor:
    """Up to ``max_count`` distinct row indices (CPU int64), uniformly at random."""
    return torch.randperm(num_rows, generator=generator)[:max_count]


def _hardest_negative_term(
    anchor_features: torch.Tensor,
    pool_features: torch.Tensor,
    anchor_points: torch.Tensor,
    pool_points: torch.Tensor,
    config: HardestContrastiveConfig,
    zero: torch.Tensor,
) -> torch.Tensor:
    """mean relu(m_neg - d_min)^2 over anchors (S, C) against a pool (Q, C), pool voxels near the anchor masked."""
    distances = _feature_distances(anchor_features, pool_features)  # (S, Q)
    with torch.no_grad():
        is_positive = torch.cdist(anchor_points.double(), pool_points.double()) <= config.positive_radius_m
    hardest = distances.masked_fill(is_positive, float("inf")).min(dim=1).values  # (S,)
    has_negative = torch.isfinite(hardest)
    if not bool(has_negative.any()):
        return zero
    return F.relu(config.negative_margin - hardest[has_negative]).square().mean()


def _feature_distances(features_a: torch.Tensor, features_b: torch.Tensor) -> torch.Tensor:
    """(A, B) Euclidean distances, sqrt(d^2 + 1e-7) as FCGF's pdist so the gradient is finite at 0."""
    squared = features_a.square().sum(1)[:, None] + features_b.square().sum(1)[None, :] - 2 * features_a @ features_b.T
    return torch.sqrt(squared.clamp_min(0) + 1e-7)


def save_checkpoint(path: str | Path, model: ResUNetBN2C, extra: Mapping[str, Any] | None = None) -> None:
    """Write ``{schema_version, config, state_dict, **extra}``; extra holds plain values (numbers, strings, tensors)."""
    extra = dict(extra or {})
    clashing = sorted(set(extra) & set(_CHECKPOINT_KEYS))
    if clashing:
        raise ValueError(f"extra must not use the reserved checkpoint keys {clashing}")
    payload = {
        "schema_version": CHECKPOINT_VERSION,
        "config": model.config.model_dump(mode="json"),
        "state_dict": model.state_dict(),
        **extra,
    }
    torch.save(payload, Path(path))


def load_checkpoint(path: str | Path, device: torch.device | str = "cpu") -> tuple[ResUNetBN2C, dict[str, Any]]:
    """The model saved by ``save_checkpoint`` (on ``device``, in eval mode) and the extra entries."""
    path = Path(path)
    expected = f"a dict with keys {list(_CHECKPOINT_KEYS)} and schema_version {CHECKPOINT_VERSION}"
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as error:
        raise ValueError(f"{path} is not a readable torch checkpoint (expected {expected}): {error}") from error
    if not isinstance(payload, dict):
        raise ValueError(f"{path} holds a {type(payload).__name__}, expected {expected}")
    missing = [key for key in _CHECKPOINT_KEYS if key not in payload]
    if missing:
        raise ValueError(f"{path} lacks the checkpoint keys {missing}; expected {expected}")
    if payload["schema_version"] != CHECKPOINT_VERSION:
        raise ValueError(f"{path} has schema_version {payload['schema_version']!r}; expected {CHECKPOINT_VERSION}")
    try:
        model = ResUNetBN2C(FCGFConfig.model_validate(payload["config"]))
        model.load_state_dict(payload["state_dict"])
    except (ValidationError, RuntimeError) as error:
        raise ValueError(f"{path} has a config or state_dict that does not fit ResUNetBN2C: {error}") from error
    extra = {key: value for key, value in payload.items() if key not in _CHECKPOINT_KEYS}
    return model.to(device).eval(), extra


class FCGFDescription(NamedTuple):
    """Voxel-level FCGF descriptors of one cloud."""

    points: np.ndarray  # (M, 3) one representative raw point per voxel, the input dtype
    features: np.ndarray  # (M, out_channels) float32
    point_to_voxel: np.ndarray  # (N,) int64, the voxel row of every raw point


def describe(model: ResUNetBN2C, points: np.ndarray, device: torch.device | str = "cpu") -> FCGFDescription:
    """Voxelise points (N, 3) at the model's voxel size and run it in eval mode (the model must be on ``device``)."""
    voxels = voxelize(points, model.config.voxel_size, device=device)
    ones = torch.ones(len(voxels.coords), model.config.in_channels, device=device)
    was_training = model.training
    model.eval()
    with torch.no_grad():
        features = model(SparseTensor.from_coords(voxels.coords, ones)).features
    model.train(was_training)
    return FCGFDescription(
        points=points[voxels.voxel_to_point.cpu().numpy()],
        features=features.float().cpu().numpy(),
        point_to_voxel=voxels.point_to_voxel.cpu().numpy(),
    )
