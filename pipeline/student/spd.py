"""Semantic Predictive Distillation (the paper's eq. mask_predict) and its L1-mimicry ablation.

The student's features of the SPD target points are masked out; the remaining features get r dropped channels
and Gaussian noise; a small sparse-conv decoder f_theta predicts each target point's F_sem embedding from its
geometric context. Loss: c_i-weighted SmoothL1 against F_sem, per cloud (the caller sums both clouds).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from pipeline.sparse import (
    CoordinateManager,
    SparseBatchNorm,
    SparseConv3d,
    SparseTensor,
    relu,
    sparse_conv,
    two_conv_maps,
)


class SpdConfig(BaseModel):
    """The paper gives neither r, sigma, lambda_SPD nor f_theta's size: these defaults are ours."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    enabled: bool = True
    variant: Literal["predictive", "l1"] = Field(
        "predictive", description="predictive = SPD; l1 = point-wise L1 mimicry of F_sem (the ablation)"
    )
    weight: float = Field(0.5, ge=0, description="lambda_SPD in L_total = L_reg + lambda_SPD * L_SPD")
    drop_channels: int = Field(8, ge=0, description="r: feature channels zeroed per point of the context")
    noise_sigma: float = Field(0.05, ge=0, description="sigma of the Gaussian noise added to the context")
    hidden_channels: int = Field(64, ge=1, description="width of f_theta's two k3 sparse convs")
    smooth_l1_beta: float = Field(0.1, gt=0, description="SmoothL1's transition point")


class SpdDecoder(nn.Module):
    """f_theta: two k3 sparse convs (BN, ReLU) and a linear head to d_sem; or one linear head for the L1 variant."""

    def __init__(self, feature_dim: int, semantic_dim: int, config: SpdConfig) -> None:
        super().__init__()
        self.config = config
        width = config.hidden_channels
        self.conv1 = SparseConv3d(feature_dim, width, kernel_size=3)
        self.norm1 = SparseBatchNorm(width)
        self.conv2 = SparseConv3d(width, width, kernel_size=3)
        self.norm2 = SparseBatchNorm(width)
        self.head = nn.Linear(width, semantic_dim)
        self.pointwise = nn.Linear(feature_dim, semantic_dim)

    def forward(self, context: SparseTensor) -> torch.Tensor:
        """(M, d_sem) predictions at every voxel of ``context`` (features (M, d_geo))."""
        if self.config.variant == "l1":
            return self.pointwise(context.features)
        hidden = relu(self.norm1(self.conv1(context)))
        hidden = relu(self.norm2(self.conv2(hidden)))
        return self.head(hidden.features)

    def forward_rows(
        self, context: Callable[[torch.Tensor], torch.Tensor], manager: CoordinateManager, rows: torch.Tensor
    ) -> torch.Tensor:
        """(R, d_sem) predictions at the stride-1 voxels ``rows`` (R,) only.

        ``context(input_rows)`` gives the decoder's input (S, d_geo) at the rows it is asked for; the two convs run
        only where ``rows`` need them. BatchNorm takes its statistics from the rows it sees, so in training mode
        this equals ``forward``'s rows when ``rows`` is every voxel, in eval mode for any rows.
        """
        if self.config.variant == "l1":
            return self.pointwise(context(rows))
        rows_in, first, second = two_conv_maps(manager.kernel_map(1, 1, self.conv1.kernel_size), rows)
        hidden = torch.relu(self.norm1.norm(sparse_conv(context(rows_in), self.conv1.weight, first)))
        hidden = torch.relu(self.norm2.norm(sparse_conv(hidden, self.conv2.weight, second)))
        return self.head(hidden)


def masked_context(
    features: torch.Tensor, target_rows: torch.Tensor, config: SpdConfig, generator: torch.Generator
) -> torch.Tensor:
    """The decoder's input: target rows zeroed, r random channels dropped per row, Gaussian noise added."""
    context = features.clone()
    context[target_rows] = 0.0
    if config.drop_channels:
        # per row, the r channels with the smallest random keys are dropped
        keys = torch.rand(features.shape, generator=generator).to(features.device)
        dropped = keys.argsort(dim=1)[:, : config.drop_channels]
        context = context.scatter(1, dropped, 0.0)
    if config.noise_sigma:
        noise = torch.randn(features.shape, generator=generator).to(features.device)
        context = context + config.noise_sigma * noise
    return context


def spd_loss(
    decoder: SpdDecoder,
    student: SparseTensor,
    target_rows: torch.Tensor,
    target_embeddings: torch.Tensor,
    weights: torch.Tensor,
    generator: torch.Generator,
) -> torch.Tensor:
    """L_SPD of one cloud: sum_i c_i SmoothL1(f_theta(context)_i, F_sem_i) / sum_i c_i.

    student: the student's output at voxel level (features (M, d_geo)); target_rows (S,) voxel rows of the SPD
    targets, target_embeddings (S, d_sem) their F_sem, weights (S,) their c_i. The weighted mean (rather than
    the paper's plain sum) keeps the scale independent of how many targets a pair has. The L1 variant compares
    the unmasked point-wise projection with a plain L1 loss.
    """
    config = decoder.config
    if len(target_rows) == 0:
        return 0.0 * student.features.sum()
    if config.variant == "l1":
        prediction = decoder.pointwise(student.features[target_rows])
        per_point = (prediction - target_embeddings).abs().mean(dim=1)
    else:

        def context(rows: torch.Tensor) -> torch.Tensor:  # the masked context at the decoder's input rows
            targets_there = torch.nonzero(torch.isin(rows, target_rows)).flatten()
            return masked_context(student.features[rows], targets_there, config, generator)

        # f_theta only where the targets' predictions need it: their two-conv neighbourhood
        prediction = decoder.forward_rows(context, student.manager, target_rows)
        per_point = F.smooth_l1_loss(prediction, target_embeddings, beta=config.smooth_l1_beta, reduction="none")
        per_point = per_point.mean(dim=1)
    return (weights * per_point).sum() / weights.sum().clamp_min(1e-8)
