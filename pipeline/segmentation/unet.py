"""The built-in segmenter: a small MinkUNet-style sparse-conv UNet, its training on labelled scans, checkpoints.

Our stand-in for the paper's sim-to-real F_sem: trained on the synthetic world's labelled scans (``caesar seg
train``), then frozen. Voxel-level outputs reach every raw point through the voxelisation's inverse index.
Embedding = the last decoder features (after ReLU, before the classifier), L2-normalised per point.

A checkpoint is one ``torch.save`` dict: ``schema_version``, ``kind``, ``model_config`` (so loading needs only the
path), ``state_dict`` and ``train`` (the training config, the epochs done, the optimizer state and the class
weights, for resuming).
"""

from __future__ import annotations

import csv
import pickle
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from torch import nn

from pipeline.archives.base import Archive
from pipeline.atomic import atomic_path
from pipeline.fcgf import BasicBlockBN
from pipeline.segmentation.base import SegmenterError, SegmenterOutput, register_segmenter
from pipeline.sparse import (
    SparseBatchNorm,
    SparseConv3d,
    SparseConvTranspose3d,
    SparseTensor,
    cat,
    relu,
    voxelize,
    voxelize_batch,
)
from schemas.scan import Scan
from schemas.semantics import NUM_TRAIN_CLASSES, RAW_ID, TRAIN_CLASSES, raw_to_train

SCHEMA_VERSION = 1
CHECKPOINT_KIND = "caesar.segmentation.unet"
IGNORE_INDEX = -100  # target of voxels whose class the model does not predict (unlabeled, or not in class_ids)
# The SemanticKITTI training ids the synthetic world emits: the default label space of the built-in model.
SYNTH_CLASS_IDS: tuple[int, ...] = tuple(sorted(set(raw_to_train(np.array(list(RAW_ID.values()))).tolist())))
InputFeature = Literal["intensity", "height"]


class UNetConfig(BaseModel):
    """Architecture and input of the built-in UNet (1.25 M parameters with the defaults)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    voxel_size: float = Field(0.2, gt=0, description="voxel edge in metres")
    input_features: tuple[InputFeature, ...] = Field(
        ("intensity", "height"), description="per-voxel inputs, means over its points: intensity, z (sensor frame, m)"
    )
    encoder_channels: tuple[int, int, int, int] = Field(
        (16, 32, 64, 96), description="widths at tensor strides 1, 2, 4, 8"
    )
    decoder_channels: tuple[int, int, int] = Field(
        (32, 32, 64), description="widths at tensor strides 1, 2, 4; the stride-1 width is the embedding width"
    )
    class_ids: tuple[int, ...] = Field(
        SYNTH_CLASS_IDS, description="SemanticKITTI training ids of the model's classes, in logit order"
    )
    bn_momentum: float = Field(0.1, gt=0, le=1, description="BatchNorm running-statistics momentum")

    @field_validator("input_features")
    @classmethod
    def _distinct_features(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        if not value or len(set(value)) != len(value):
            raise ValueError(f"input_features must be distinct and non-empty, got {value}")
        return value

    @field_validator("class_ids")
    @classmethod
    def _training_ids(cls, value: tuple[int, ...]) -> tuple[int, ...]:
        if not value or len(set(value)) != len(value) or not all(1 <= i <= NUM_TRAIN_CLASSES for i in value):
            raise ValueError(
                f"class_ids must be distinct SemanticKITTI training ids 1..{NUM_TRAIN_CLASSES}, got {value}"
            )
        return value

    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(TRAIN_CLASSES[i] for i in self.class_ids)

    @property
    def embedding_dim(self) -> int:
        return self.decoder_channels[0]


class _ConvNormReLU(nn.Module):
    def __init__(self, conv: nn.Module, channels: int, bn_momentum: float) -> None:
        super().__init__()
        self.conv = conv
        self.norm = SparseBatchNorm(channels, momentum=bn_momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return relu(self.norm(self.conv(x)))


class _Down(nn.Module):
    """Stride-2 k2 conv + BN + ReLU, then a residual block."""

    def __init__(self, channels_in: int, channels_out: int, bn_momentum: float) -> None:
        super().__init__()
        conv = SparseConv3d(channels_in, channels_out, kernel_size=2, stride=2)
        self.down = _ConvNormReLU(conv, channels_out, bn_momentum)
        self.block = BasicBlockBN(channels_out, bn_momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.block(self.down(x))


class _Up(nn.Module):
    """Transposed stride-2 k2 conv + BN + ReLU, concatenation with the skip, k3 conv + BN + ReLU."""

    def __init__(self, channels_in: int, channels_skip: int, channels_out: int, bn_momentum: float) -> None:
        super().__init__()
        conv = SparseConvTranspose3d(channels_in, channels_out, kernel_size=2, stride=2)
        self.up = _ConvNormReLU(conv, channels_out, bn_momentum)
        fuse = SparseConv3d(channels_out + channels_skip, channels_out, kernel_size=3)
        self.fuse = _ConvNormReLU(fuse, channels_out, bn_momentum)

    def forward(self, x: SparseTensor, skip: SparseTensor) -> SparseTensor:
        return self.fuse(cat(self.up(x), skip))


class SegUNet(nn.Module):
    """Encoder (strides 1, 2, 4, 8) - decoder (8 -> 1) sparse UNet with a linear classifier on the last features.

    Forward: a stride-1 SparseTensor with features (M, len(input_features)) -> (features (M, embedding_dim),
    logits (M, len(class_ids))), both on the input voxels.
    """

    def __init__(self, config: UNetConfig) -> None:
        super().__init__()
        self.config = config
        enc, dec, momentum = config.encoder_channels, config.decoder_channels, config.bn_momentum
        stem = SparseConv3d(len(config.input_features), enc[0], kernel_size=3)
        self.stem = nn.Sequential(_ConvNormReLU(stem, enc[0], momentum), BasicBlockBN(enc[0], momentum))
        self.down = nn.ModuleList(_Down(enc[k], enc[k + 1], momentum) for k in range(3))
        # up[k] goes from stride 2^(k+1) to 2^k
        widths_in = (dec[1], dec[2], enc[3])
        self.up = nn.ModuleList(_Up(widths_in[k], enc[k], dec[k], momentum) for k in range(3))
        self.classifier = SparseConv3d(dec[0], len(config.class_ids), kernel_size=1, bias=True)

    def forward(self, x: SparseTensor) -> tuple[torch.Tensor, torch.Tensor]:
        if x.stride != 1 or x.features.shape[1] != len(self.config.input_features):
            raise ValueError(
                f"expected a stride-1 tensor with {len(self.config.input_features)} feature channels "
                f"{self.config.input_features}, got stride {x.stride} with {x.features.shape[1]}"
            )
        skips = [self.stem(x)]
        for down in self.down:
            skips.append(down(skips[-1]))
        out = skips[3]
        for k in (2, 1, 0):
            out = self.up[k](out, skips[k])
        return out.features, self.classifier(out).features


def point_features(scan: Scan, names: Sequence[str], points: np.ndarray | None = None) -> np.ndarray:
    """(N, len(names)) float32 per-point inputs; ``points`` (N, 3) replaces the scan's (augmented copies)."""
    xyz = scan.points if points is None else points
    columns = {"intensity": scan.intensity, "height": xyz[:, 2]}
    return np.stack([columns[name] for name in names], axis=1).astype(np.float32)


def voxel_means(values: torch.Tensor, point_to_voxel: torch.Tensor, num_voxels: int) -> torch.Tensor:
    """(M, F) mean of the per-point values (N, F) over each voxel's points."""
    sums = torch.zeros(num_voxels, values.shape[1], dtype=values.dtype, device=values.device)
    sums.index_add_(0, point_to_voxel, values)
    counts = torch.bincount(point_to_voxel, minlength=num_voxels).clamp_min(1)
    return sums / counts[:, None].to(values.dtype)


def voxel_majority_labels(labels: torch.Tensor, point_to_voxel: torch.Tensor, num_voxels: int) -> torch.Tensor:
    """(M,) int64 most frequent labelled training id among each voxel's points; 0 where none is labelled."""
    num_ids = NUM_TRAIN_CLASSES + 1
    counts = torch.bincount(point_to_voxel * num_ids + labels.long(), minlength=num_voxels * num_ids)
    counts = counts.reshape(num_voxels, num_ids)
    counts[:, 0] = 0  # unlabeled points do not vote; an all-zero row gives argmax 0
    return counts.argmax(dim=1)


def class_index_lut(class_ids: Sequence[int]) -> torch.Tensor:
    """(20,) int64 training id -> model class index, IGNORE_INDEX for ids the model does not predict."""
    lut = torch.full((NUM_TRAIN_CLASSES + 1,), IGNORE_INDEX, dtype=torch.int64)
    lut[torch.as_tensor(class_ids)] = torch.arange(len(class_ids))
    return lut


class UNetSegmenter:
    """The trained UNet as a Segmenter: one scan -> per-point embeddings and logits, on ``device``."""

    name = "unet"

    def __init__(self, model: SegUNet, device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.config = model.config
        self.num_classes = len(self.config.class_ids)
        self.embedding_dim = self.config.embedding_dim
        self.to_semantickitti = np.asarray(self.config.class_ids, dtype=np.int64)

    def __call__(self, scan: Scan) -> SegmenterOutput:
        voxels = voxelize(scan.points, self.config.voxel_size, device=self.device)
        values = torch.from_numpy(point_features(scan, self.config.input_features)).to(self.device)
        features = voxel_means(values, voxels.point_to_voxel, len(voxels.coords))
        with torch.inference_mode():
            embeddings, logits = self.model(SparseTensor.from_coords(voxels.coords, features))
            embeddings = F.normalize(embeddings, dim=1)
        point_to_voxel = voxels.point_to_voxel
        return SegmenterOutput(
            embeddings=embeddings[point_to_voxel].float().cpu().numpy(),
            logits=logits[point_to_voxel].float().cpu().numpy(),
            class_names=self.config.class_names,
            to_semantickitti=self.to_semantickitti,
        )


# --- training ---------------------------------------------------------------------------------------------------


class TrainConfig(BaseModel):
    """How ``train_unet`` fits the model (Adam, exponential learning-rate decay per epoch)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    epochs: int = Field(5, ge=1, description="total epochs; a resumed run continues up to this many")
    batch_size: int = Field(2, ge=1, description="scans per optimiser step")
    learning_rate: float = Field(0.01, gt=0, description="Adam learning rate of epoch 1")
    lr_decay: float = Field(0.7, gt=0, le=1, description="learning rate factor per epoch")
    weight_decay: float = Field(1e-4, ge=0, description="Adam (L2) weight decay")
    class_weighting: Literal["none", "inverse_sqrt"] = Field(
        "inverse_sqrt", description="cross-entropy class weights: none, or 1 / sqrt(voxel frequency), mean 1"
    )
    weight_scans: int = Field(32, ge=1, description="scans (evenly spaced) counted for the class weights")
    augment: bool = Field(True, description="random yaw, mirror across the x axis and scale 0.95..1.05 per scan")
    seed: int = Field(0, description="initialisation, shuffling and augmentation")


@dataclass(frozen=True)
class EpochLog:
    """One line of the training log."""

    epoch: int
    loss: float  # mean cross-entropy over the epoch's steps
    voxel_accuracy: float  # fraction of target voxels predicted right, over the epoch
    learning_rate: float
    seconds: float
    num_scans: int


ScanKey = tuple[str, int]  # (sequence, frame)


def scan_keys(archive: Archive, sequences: Sequence[str], max_scans: int | None = None) -> list[ScanKey]:
    """(sequence, frame) of every scan of the sequences, or ``max_scans`` of them evenly spaced."""
    keys = [(s, int(f)) for s in sequences for f in archive.index(s).frames]
    if not keys:
        raise ValueError(f"no scans in sequences {list(sequences)} of {archive.root}")
    if max_scans is not None and max_scans < len(keys):
        keys = [keys[i] for i in np.linspace(0, len(keys) - 1, max_scans).round().astype(int)]
    return keys


def load_labelled(archive: Archive, key: ScanKey) -> Scan:
    """A scan that must carry labels (training and evaluation)."""
    scan = archive.load(*key)
    _labels_of(scan)
    return scan


def _labels_of(scan: Scan) -> np.ndarray:
    if scan.labels is None:
        raise ValueError(f"{scan.path}: scan {scan.scan_id} has no labels; training needs a labelled archive")
    return scan.labels


def class_weights(archive: Archive, keys: Sequence[ScanKey], config: UNetConfig, train: TrainConfig) -> torch.Tensor:
    """(C,) float32 cross-entropy weights from voxel label counts of ``train.weight_scans`` evenly spaced scans."""
    num_classes = len(config.class_ids)
    if train.class_weighting == "none":
        return torch.ones(num_classes)
    counts = torch.zeros(num_classes)
    for i in np.linspace(0, len(keys) - 1, min(train.weight_scans, len(keys))).round().astype(int):
        _, targets = make_batch([load_labelled(archive, keys[i])], config, None, torch.device("cpu"))
        counts += torch.bincount(targets[targets >= 0], minlength=num_classes).float()
    present = counts > 0
    weights = torch.zeros(num_classes)
    weights[present] = (counts[present] / counts.sum()).rsqrt()
    return weights / weights[present].mean()  # classes absent from the data get weight 0


def augment_points(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) float32 points under a random yaw, a random mirror across the x axis and a scale in 0.95..1.05."""
    yaw = rng.uniform(0, 2 * np.pi)
    c, s = np.cos(yaw), np.sin(yaw)
    linear = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) * rng.uniform(0.95, 1.05)
    if rng.random() < 0.5:
        linear = linear @ np.diag([1.0, -1.0, 1.0])  # mirror y -> -y, a left-right flip
    return (points.astype(np.float64) @ linear.T).astype(np.float32)


def make_batch(
    scans: Sequence[Scan], config: UNetConfig, rng: np.random.Generator | None, device: torch.device
) -> tuple[SparseTensor, torch.Tensor]:
    """Scans -> a batched stride-1 input tensor and (M,) voxel targets; ``rng`` None means no augmentation."""
    clouds = [scan.points if rng is None else augment_points(scan.points, rng) for scan in scans]
    voxels = voxelize_batch(clouds, config.voxel_size, device=device)
    per_point = np.concatenate(
        [point_features(scan, config.input_features, cloud) for scan, cloud in zip(scans, clouds, strict=True)]
    )
    labels = torch.from_numpy(np.concatenate([_labels_of(scan) for scan in scans]))
    num_voxels = len(voxels.coords)
    features = voxel_means(torch.from_numpy(per_point).to(device), voxels.point_to_voxel, num_voxels)
    majority = voxel_majority_labels(labels.to(device), voxels.point_to_voxel, num_voxels)
    targets = class_index_lut(config.class_ids).to(device)[majority]
    return SparseTensor.from_coords(voxels.coords, features), targets


@dataclass
class TrainState:
    """What a checkpoint keeps for resuming."""

    config: TrainConfig
    epochs_done: int
    optimizer_state: dict[str, Any]
    class_weights: torch.Tensor  # (C,)


def train_unet(
    archive: Archive,
    keys: Sequence[ScanKey],
    config: UNetConfig,
    train: TrainConfig,
    out: str | Path,
    log_csv: str | Path | None = None,
    device: torch.device | str = "cpu",
    on_epoch: Callable[[EpochLog], None] | None = None,
) -> list[EpochLog]:
    """Train on the labelled scans ``keys``, saving the checkpoint ``out`` after every epoch; returns the new epochs.

    An existing ``out`` is resumed (its model config must equal ``config``) up to ``train.epochs``. One CSV row
    per epoch is appended to ``log_csv`` (default: ``out`` with the suffix ``.csv``).
    """
    out, device = Path(out), torch.device(device)
    log_csv = out.with_suffix(".csv") if log_csv is None else Path(log_csv)
    model, state = _start(archive, keys, config, train, out, device)
    optimizer = torch.optim.Adam(model.parameters(), lr=train.learning_rate, weight_decay=train.weight_decay)
    if state.optimizer_state:
        optimizer.load_state_dict(state.optimizer_state)
    logs = []
    for epoch in range(state.epochs_done + 1, train.epochs + 1):
        learning_rate = train.learning_rate * train.lr_decay ** (epoch - 1)
        for group in optimizer.param_groups:
            group["lr"] = learning_rate
        log = _train_epoch(model, optimizer, archive, keys, state.class_weights, train, epoch, device)
        state = TrainState(train, epoch, optimizer.state_dict(), state.class_weights)
        save_unet_checkpoint(out, model, state)
        _append_csv(log_csv, log)
        logs.append(log)
        if on_epoch is not None:
            on_epoch(log)
    return logs


def _start(
    archive: Archive, keys: Sequence[ScanKey], config: UNetConfig, train: TrainConfig, out: Path, device: torch.device
) -> tuple[SegUNet, TrainState]:
    """The model and state to continue from: the checkpoint ``out`` if it exists, else a fresh model."""
    if out.exists():
        model, state = load_unet_checkpoint(out, device)
        if model.config != config:
            saved, given = model.config.model_dump(), config.model_dump()
            differing = ", ".join(f"{k}={saved[k]!r} (given {given[k]!r})" for k in given if saved[k] != given[k])
            raise ValueError(
                f"{out} holds a model with other settings: {differing}; pass the same or write a new checkpoint"
            )
        if state is None:
            raise ValueError(f"{out} has no training state to resume from; write a new checkpoint")
        return model.train(), state
    torch.manual_seed(train.seed)
    model = SegUNet(config).to(device).train()
    return model, TrainState(train, 0, {}, class_weights(archive, keys, config, train))


def _train_epoch(
    model: SegUNet,
    optimizer: torch.optim.Optimizer,
    archive: Archive,
    keys: Sequence[ScanKey],
    weights: torch.Tensor,
    train: TrainConfig,
    epoch: int,
    device: torch.device,
) -> EpochLog:
    """One pass over the scans in a seeded random order (the same order when a run is resumed)."""
    start = time.perf_counter()
    rng = np.random.default_rng([train.seed, epoch])
    order = rng.permutation(len(keys))
    weights = weights.to(device)
    total_loss, num_steps, num_correct, num_targets = 0.0, 0, 0, 0
    model.train()
    for first in range(0, len(order), train.batch_size):
        scans = [load_labelled(archive, keys[i]) for i in order[first : first + train.batch_size]]
        inputs, targets = make_batch(scans, model.config, rng if train.augment else None, device)
        _, logits = model(inputs)
        loss = F.cross_entropy(logits, targets, weight=weights, ignore_index=IGNORE_INDEX)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        valid = targets != IGNORE_INDEX
        total_loss, num_steps = total_loss + loss.item(), num_steps + 1
        num_correct += int((logits.argmax(dim=1)[valid] == targets[valid]).sum())
        num_targets += int(valid.sum())
    return EpochLog(
        epoch=epoch,
        loss=total_loss / num_steps,
        voxel_accuracy=num_correct / max(num_targets, 1),
        learning_rate=optimizer.param_groups[0]["lr"],
        seconds=time.perf_counter() - start,
        num_scans=len(keys),
    )


def _append_csv(path: Path, log: EpochLog) -> None:
    row = asdict(log)
    new_file = not path.exists()
    with path.open("a", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(row))
        if new_file:
            writer.writeheader()
        writer.writerow(row)


# --- checkpoints ------------------------------------------------------------------------------------------------


def save_unet_checkpoint(path: str | Path, model: SegUNet, state: TrainState | None = None) -> None:
    """Write the model (config + weights) and, when given, the training state; atomically (temp file + rename)."""
    path = Path(path)
    payload: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "kind": CHECKPOINT_KIND,
        "model_config": model.config.model_dump(mode="json"),
        "state_dict": model.state_dict(),
    }
    if state is not None:
        payload["train"] = {
            "config": state.config.model_dump(mode="json"),
            "epochs_done": state.epochs_done,
            "optimizer": state.optimizer_state,
            "class_weights": state.class_weights.cpu(),
        }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load_unet_checkpoint(path: str | Path, device: torch.device | str = "cpu") -> tuple[SegUNet, TrainState | None]:
    """The model of a checkpoint (on ``device``, eval mode) and its training state (None if it has none)."""
    path = Path(path)
    expected = f"a {CHECKPOINT_KIND} checkpoint with schema_version {SCHEMA_VERSION} (written by caesar seg train)"
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise SegmenterError(f"{path}: no such checkpoint file; expected {expected}") from None
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as error:
        raise SegmenterError(f"{path} is not a readable torch checkpoint (expected {expected}): {error}") from error
    if not isinstance(payload, dict) or payload.get("kind") != CHECKPOINT_KIND:
        kind = payload.get("kind") if isinstance(payload, dict) else type(payload).__name__
        raise SegmenterError(f"{path} holds {kind!r}, expected {expected}")
    if payload.get("schema_version") != SCHEMA_VERSION:
        raise SegmenterError(f"{path} has schema_version {payload.get('schema_version')!r}, expected {expected}")
    try:
        model = SegUNet(UNetConfig.model_validate(payload["model_config"]))
        model.load_state_dict(payload["state_dict"])
    except (KeyError, ValidationError, RuntimeError) as error:
        raise SegmenterError(f"{path} has a model_config or state_dict that does not fit SegUNet: {error}") from error
    return model.to(device).eval(), _train_state(payload.get("train"))


def _train_state(entry: dict[str, Any] | None) -> TrainState | None:
    if entry is None:
        return None
    return TrainState(
        config=TrainConfig.model_validate(entry["config"]),
        epochs_done=int(entry["epochs_done"]),
        optimizer_state=entry["optimizer"],
        class_weights=entry["class_weights"].cpu(),
    )


@register_segmenter("unet")
def load_unet_segmenter(checkpoint: str | Path | None = None, device: str = "cpu") -> UNetSegmenter:
    """The built-in UNet from a checkpoint of ``caesar seg train`` (the config travels in the file)."""
    if checkpoint is None:
        raise SegmenterError("the unet segmenter needs a checkpoint; train one with `caesar seg train --out ckpt.pt`")
    model, _ = load_unet_checkpoint(checkpoint, device)
    return UNetSegmenter(model, device)
