"""SATR's settings: the paper's tau, gamma, lr, iteration limit and AR tolerance, and the choices it leaves open."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from pipeline.fcgf import HardestContrastiveConfig


class SatrConfig(BaseModel):
    """SATR settings: tau, gamma, lr, the iteration limit and the AR tolerance from the paper's supplement; eps,
    the widths, the steps per M-step and the optimiser details are ours."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    enabled: bool = Field(True, description="off: DCRM on the teacher's features, 0 iterations ('w/o SATR')")
    use_residual_extractor: bool = Field(
        True, description="Phi_g and L_rec; off: h_g = 0, the refiner sees F_geo only ('SATR w/o Phi_g')"
    )
    use_volume_regulariser: bool = Field(True, description="R_P + R_Q in the loss; off: 'SATR w/o R'")
    loss: Literal["rerank", "reg"] = Field(
        "rerank",
        description="'rerank': L_rerank on the candidate sets; 'reg': FCGF's hardest-contrastive loss on the pairs "
        "of C_hat instead ('L_rerank replaced by L_reg')",
    )
    tau: float = Field(0.7, gt=0, description="temperature of L_rerank")
    gamma: float = Field(0.001, ge=0, description="weight of the volume regulariser R")
    eps: float = Field(
        0.1,
        gt=0,
        description="epsilon of R = -gamma/2 logdet(I + Gamma / eps^2) (ours; the paper gives none). 0.1 is the "
        "eps^2 = 0.01 of MCR^2's public code; on unit features Gamma's eigenvalues are ~1/d, so Gamma / eps^2 ~ 3",
    )
    lr: float = Field(0.1, gt=0, description="peak SGD learning rate of the OneCycle schedule")
    momentum: float = Field(0.9, ge=0, lt=1, description="SGD momentum (ours; FCGF's 0.9), cycled by OneCycle")
    steps_per_iteration: int = Field(10, ge=1, description="SGD steps per M-step (ours)")
    max_iterations: int = Field(5, ge=1, description="most M-steps (EM iterations) per batch")
    ar_tolerance: float = Field(0.005, ge=0, description="stop when the batch AR changes by less than this")
    query_sample: int = Field(
        4096,
        ge=0,
        description="query voxels per direction and pair of the E-steps inside the loop: drawn once per batch, so "
        "successive ARs compare the same voxels (AR before SATR is theirs); large enough that the AR change of "
        "the stop rule is not sampling noise. The final pass, which gives C_tilde, queries every voxel. 0: every "
        "voxel in every E-step (ours)",
    )
    training_queries: int = Field(
        1024,
        ge=0,
        description="pairs of C_hat per direction and pair that an M-step trains on, redrawn every M-step from "
        "the E-step's C_hat; the refiner runs on them and their candidate sets only. 0: all of C_hat (ours)",
    )
    reconstruction_sample: int = Field(
        512,
        ge=0,
        description="voxels per cloud on which L_rec is taken, redrawn every M-step; Phi_g's block runs only "
        "where they need it. 0: every voxel (ours)",
    )
    residual_channels: int = Field(24, ge=1, description="width of Phi_g's shared latent space and ResBlock (ours)")
    refiner_hidden: int = Field(128, ge=1, description="hidden width of f_omega's two-layer MLP (ours)")
    bn_momentum: float = Field(0.05, gt=0, le=1, description="BatchNorm momentum of the ResBlock (FCGF's)")
    contrastive: HardestContrastiveConfig = Field(
        default_factory=HardestContrastiveConfig, description="settings of the 'reg' loss"
    )
