"""Supervised FCGF on ground-truth poses: the paper's FCGF row, and FCGF+C with the progressive interval schedule.

The reference the unsupervised student is compared against. Each step takes a batch of training pairs, augments
them (random rotation, scale, jitter), finds the positive voxel pairs under the ground-truth pose and applies the
hardest-contrastive loss. Every epoch ends with the validation feature-match recall, a CSV / TensorBoard log line
and a checkpoint; a run resumes from its last checkpoint.
"""

from __future__ import annotations

import csv
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from pipeline.archives.base import Archive
from pipeline.atomic import atomic_path
from pipeline.fcgf import (
    FCGFConfig,
    HardestContrastiveConfig,
    ResUNetBN2C,
    describe,
    hardest_contrastive_loss,
    load_checkpoint,
    positive_pairs,
    save_checkpoint,
)
from pipeline.geometry import rotation_about, transform_points
from pipeline.metrics import feature_match_recall
from pipeline.pairs import i_max_schedule, limit_per_bin, pairs_of_archive
from pipeline.sparse import SparseTensor, voxelize
from schemas.scan import ScanPair

LAST_CHECKPOINT = "last.pt"
METRICS_CSV = "metrics.csv"
VAL_POINTS = 2000  # overlapping source voxels per validation pair that rho_K is estimated on
METRICS_COLUMNS = ("epoch", "i_max", "pairs", "loss", "positive", "negative", "val_rho1", "val_rho5", "seconds")


class AugmentConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    max_yaw_deg: float = Field(180.0, ge=0, description="random rotation of the source about z")
    max_tilt_deg: float = Field(3.0, ge=0, description="random rotation of the source about a horizontal axis")
    scale: tuple[float, float] = Field((0.8, 1.2), description="random scale of both clouds (EYOC)")
    jitter_m: float = Field(0.01, ge=0, description="Gaussian point jitter (EYOC)")


# FCGF's KITTI loader calls sample_random_trans(xyz, randg, np.pi / 4) with an angle range in *degrees*, so its
# rotation augmentation is at most +-0.39 deg about a random axis: in effect none. The supervised baseline keeps
# that; the student keeps AugmentConfig's full yaw. On our CPU budgets the 180 deg yaw made supervised FCGF learn
# about 2.5x slower (README, "Supervised FCGF").
FCGF_KITTI_AUGMENT = AugmentConfig(max_yaw_deg=0.4, max_tilt_deg=0.4)


class SupervisedConfig(BaseModel):
    """`caesar train-supervised`: FCGF's KITTI recipe by default (SGD 0.1, momentum 0.8, exponential 0.99)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    fcgf: FCGFConfig = FCGFConfig()
    loss: HardestContrastiveConfig = HardestContrastiveConfig()
    augment: AugmentConfig = FCGF_KITTI_AUGMENT
    epochs: int = Field(10, ge=1)
    batch_size: int = Field(2, ge=1, description="pairs per optimiser step")
    lr: float = Field(0.1, gt=0)
    momentum: float = Field(0.8, ge=0, lt=1)
    weight_decay: float = Field(1e-4, ge=0)
    lr_decay: float = Field(0.99, gt=0, le=1, description="exponential LR decay per epoch")
    i_end: int = Field(11, ge=1, description="largest frame interval of training pairs")
    progressive: bool = Field(False, description="FCGF+C: I_max grows from 1 to i_end over the epochs")
    max_pairs_per_epoch: int | None = Field(None, ge=1, description="cap on the training pairs of an epoch")
    val_pairs_per_bin: int = Field(4, ge=1, description="validation pairs per distance bin")
    seed: int = 0


@dataclass(frozen=True)
class EpochLog:
    epoch: int
    i_max: int
    pairs: int
    loss: float
    positive: float
    negative: float
    val_rho1: float  # mean top-1 feature-match recall over the validation pairs
    val_rho5: float
    seconds: float


@dataclass(frozen=True)
class PairBatchItem:
    """One augmented training pair at voxel level, everything in the target frame."""

    coords_src: torch.Tensor  # (M, 4) int64 voxel coords of the augmented source (batch column set later)
    coords_tgt: torch.Tensor  # (N, 4) int64
    points_src_in_tgt: torch.Tensor  # (M, 3) float32 source voxels under the ground-truth pose
    points_tgt: torch.Tensor  # (N, 3) float32
    pairs: torch.Tensor  # (P, 2) int64 positive (source voxel, target voxel) rows


def augmented_item(
    points_src: np.ndarray,
    points_tgt: np.ndarray,
    T_target_source: np.ndarray,
    config: SupervisedConfig,
    rng: np.random.Generator,
) -> PairBatchItem:
    """Augment a pair, voxelise both clouds and find the positives under the (augmented) ground truth."""
    src, tgt, T, scale = augment_pair(points_src, points_tgt, T_target_source, config.augment, rng)
    vox_src, vox_tgt = voxelize(src, config.fcgf.voxel_size), voxelize(tgt, config.fcgf.voxel_size)
    rep_src = transform_points(T, src[vox_src.voxel_to_point.numpy()])
    rep_tgt = tgt[vox_tgt.voxel_to_point.numpy()]
    pairs = positive_pairs(rep_src, rep_tgt, config.loss.positive_radius_m * scale)
    return PairBatchItem(
        vox_src.coords,
        vox_tgt.coords,
        torch.from_numpy(rep_src.astype(np.float32)),
        torch.from_numpy(rep_tgt.astype(np.float32)),
        torch.from_numpy(pairs),
    )


def augment_pair(
    points_src: np.ndarray,
    points_tgt: np.ndarray,
    T_target_source: np.ndarray,
    aug: AugmentConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(source', target', T_target'_source', scale): a random rotation of the source, a common scale, jitter.

    Point order is kept, so raw-point indices into the inputs index the outputs too.
    """
    # rotate the source by T_aug: its points become T_aug p, so the pose becomes T_target_source @ inv(T_aug)
    R_aug = rotation_about(np.array([0.0, 0.0, 1.0]), np.radians(rng.uniform(-aug.max_yaw_deg, aug.max_yaw_deg)))
    tilt_axis = np.array([*rng.normal(size=2), 0.0])
    R_aug = rotation_about(tilt_axis, np.radians(rng.uniform(-aug.max_tilt_deg, aug.max_tilt_deg))) @ R_aug
    scale = rng.uniform(*aug.scale)
    src = (points_src.astype(np.float64) @ R_aug.T) * scale + rng.normal(scale=aug.jitter_m, size=points_src.shape)
    tgt = points_tgt.astype(np.float64) * scale + rng.normal(scale=aug.jitter_m, size=points_tgt.shape)
    T = T_target_source.copy()
    T[:3, :3] = T_target_source[:3, :3] @ R_aug.T
    T[:3, 3] *= scale
    return src, tgt, T, float(scale)


def _batched(coords: Sequence[torch.Tensor]) -> torch.Tensor:
    """Stack per-item voxel coords into one batch, column 0 = item index."""
    stacked = []
    for b, c in enumerate(coords):
        c = c.clone()
        c[:, 0] = b
        stacked.append(c)
    return torch.cat(stacked)


def _forward(model: ResUNetBN2C, coords: Sequence[torch.Tensor], device: torch.device) -> list[torch.Tensor]:
    """Features of every item of a batch, one (M_b, C) tensor per item."""
    batched = _batched(coords).to(device)
    ones = torch.ones(len(batched), model.config.in_channels, device=device)
    features = model(SparseTensor.from_coords(batched, ones)).features
    return list(torch.split(features, [len(c) for c in coords]))


class SupervisedTrainer:
    """Owns the model, optimiser and schedule of one run folder; ``run()`` trains the remaining epochs."""

    def __init__(self, archive: Archive, out_dir: str | Path, config: SupervisedConfig, device: str = "cpu") -> None:
        self.archive, self.out_dir, self.config = archive, Path(out_dir), config
        self.device = torch.device(device)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(config.seed)
        self.model = ResUNetBN2C(config.fcgf).to(self.device)
        self.optimizer = torch.optim.SGD(
            self.model.parameters(), lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay
        )
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizer, gamma=config.lr_decay)
        self.start_epoch = self._resume()
        self.train_sequences = archive.sequences("train")
        # checkpoint selection, not the protocol: the dense sampler's pairs, many even on a short validation split
        val = pairs_of_archive(archive, archive.sequences("val"), "eval", seed=config.seed, sampler="dense")
        self.val_pairs = limit_per_bin(val, config.val_pairs_per_bin)
        if not self.train_sequences:
            raise ValueError(f"{archive.root} has no train sequences to learn from")

    def _resume(self) -> int:
        """Load the last checkpoint of the run folder, if any; returns the next epoch to train."""
        path = self.out_dir / LAST_CHECKPOINT
        if not path.exists():
            return 0
        model, extra = load_checkpoint(path, self.device)
        if model.config != self.config.fcgf:
            raise ValueError(f"{path} was trained with another FCGF config; use a new --out folder")
        self.model.load_state_dict(model.state_dict())
        self.optimizer.load_state_dict(extra["optimizer"])
        self.scheduler.load_state_dict(extra["scheduler"])
        return int(extra["epoch"]) + 1

    def run(self) -> list[EpochLog]:
        from tensorboardX import SummaryWriter

        logs = []
        with SummaryWriter(str(self.out_dir / "tensorboard")) as writer:
            for epoch in range(self.start_epoch, self.config.epochs):
                log = self.train_epoch(epoch)
                self._record(log, writer)
                logs.append(log)
        return logs

    def i_max(self, epoch: int) -> int:
        cfg = self.config
        return i_max_schedule(epoch, cfg.epochs, cfg.i_end) if cfg.progressive else cfg.i_end

    def train_epoch(self, epoch: int) -> EpochLog:
        cfg, start = self.config, time.perf_counter()
        rng = np.random.default_rng([cfg.seed, epoch])
        generator = torch.Generator().manual_seed(cfg.seed * 100_003 + epoch)
        i_max = self.i_max(epoch)
        pairs = pairs_of_archive(self.archive, self.train_sequences, "train", seed=cfg.seed + epoch, i_max=i_max)
        pairs = [pairs[k] for k in rng.permutation(len(pairs))][: cfg.max_pairs_per_epoch]
        self.model.train()
        totals = np.zeros(3)
        for first in range(0, len(pairs), cfg.batch_size):
            items = [self._item(p, rng) for p in pairs[first : first + cfg.batch_size]]
            totals += self._step(items, generator)
        self.scheduler.step()
        rho1, rho5 = self.validate()
        n_steps = max(1, -(-len(pairs) // cfg.batch_size))
        loss, positive, negative = (totals / n_steps).tolist()
        return EpochLog(epoch, i_max, len(pairs), loss, positive, negative, rho1, rho5, time.perf_counter() - start)

    def _item(self, pair: ScanPair, rng: np.random.Generator) -> PairBatchItem:
        if pair.T_target_source is None:
            raise ValueError(f"pair {pair.pair_id} has no ground-truth pose; supervised training needs poses")
        src = self.archive.load(pair.sequence, pair.source).points
        tgt = self.archive.load(pair.sequence, pair.target).points
        return augmented_item(src, tgt, pair.T_target_source, self.config, rng)

    def _step(self, items: list[PairBatchItem], generator: torch.Generator) -> np.ndarray:
        """One optimiser step on a batch; returns (loss, positive, negative)."""
        features_src = _forward(self.model, [i.coords_src for i in items], self.device)
        features_tgt = _forward(self.model, [i.coords_tgt for i in items], self.device)
        terms = [
            hardest_contrastive_loss(
                f_src,
                f_tgt,
                item.points_src_in_tgt.to(self.device),
                item.points_tgt.to(self.device),
                item.pairs.to(self.device),
                self.config.loss,
                generator,
            )
            for item, f_src, f_tgt in zip(items, features_src, features_tgt, strict=True)
        ]
        loss = torch.stack([t.total for t in terms]).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return np.array(
            [loss.item(), np.mean([t.positive.item() for t in terms]), np.mean([t.negative.item() for t in terms])]
        )

    def validate(self) -> tuple[float, float]:
        """Mean top-1 / top-5 feature-match recall over the validation pairs (no pose is estimated)."""
        return validation_recall(self.model, self.archive, self.val_pairs, self.device)

    def _record(self, log: EpochLog, writer: Any) -> None:
        """Append the CSV row, write the TensorBoard scalars, checkpoint the epoch and refresh ``last.pt``."""
        path = self.out_dir / METRICS_CSV
        new = not path.exists()
        with path.open("a", newline="") as f:
            row = csv.writer(f)
            if new:
                row.writerow(METRICS_COLUMNS)
            row.writerow([_csv_value(getattr(log, c)) for c in METRICS_COLUMNS])
        for name in METRICS_COLUMNS[3:]:
            writer.add_scalar(f"supervised/{name}", getattr(log, name), log.epoch)
        extra = {
            "epoch": log.epoch,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "train_config": self.config.model_dump(mode="json"),
        }
        epoch_path = self.out_dir / f"epoch_{log.epoch:03d}.pt"
        save_checkpoint(epoch_path, self.model, extra)
        with atomic_path(self.out_dir / LAST_CHECKPOINT) as tmp:  # the same bytes, not a second serialisation
            shutil.copyfile(epoch_path, tmp)


def _csv_value(value: int | float) -> str:
    return str(value) if isinstance(value, int) else f"{value:.6g}"


def validation_recall(
    model: ResUNetBN2C, archive: Archive, pairs: Sequence[ScanPair], device: torch.device | str
) -> tuple[float, float]:
    """Mean top-1 / top-5 feature-match recall of ``model`` over validation ``pairs`` (NaN when there are none).

    Their ground-truth poses are the only ones used: checkpoint selection never sees training or test poses.
    """
    if not pairs:
        return float("nan"), float("nan")
    rho1, rho5 = [], []
    for pair in pairs:
        src = describe(model, archive.load(pair.sequence, pair.source).points, device)
        tgt = describe(model, archive.load(pair.sequence, pair.target).points, device)
        assert pair.T_target_source is not None  # evaluation pairs carry their ground truth
        rho = feature_match_recall(
            src.points, tgt.points, src.features, tgt.features, pair.T_target_source, max_points=VAL_POINTS
        )
        rho1.append(rho[1])
        rho5.append(rho[5])
    return float(np.mean(rho1)), float(np.mean(rho5))
