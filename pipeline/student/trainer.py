"""Training the student on one label-store epoch: hardest-contrastive L_reg on the pseudo-labels + SPD.

The student and SPD's decoder f_theta share one SGD optimiser. Progress inside an epoch is checkpointed as
``{unit: rows consumed}`` (see ``dataset``), so a killed trainer resumes the epoch where it stopped.

Data-parallel: with ``world_size`` > 1 (a torch.distributed group already joined) each rank reads its shard of the
epoch's units, the step's gradients are all-reduced (``collectives``), every rank's progress is gathered into the
one state file that rank 0 writes, and the state is broadcast from rank 0 at start. A pair's augmentation and
loss sampling are seeded by its id, so a step is the same whichever rank, batch or resume trains the pair.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from pydantic import BaseModel, ConfigDict, Field
from torch.utils.data import DataLoader

from pipeline.archives.base import Archive
from pipeline.atomic import atomic_path
from pipeline.fcgf import SMALL_FCGF, FCGFConfig, HardestContrastiveConfig, ResUNetBN2C, hardest_contrastive_loss
from pipeline.geometry import transform_points
from pipeline.scan_cache import ScanCache, embeddings_at
from pipeline.segmentation.base import Segmenter
from pipeline.sparse import SparseTensor, voxelize
from pipeline.student import collectives
from pipeline.student.dataset import LabeledScanPair, LabelStoreDataset, Unit, collate_pairs
from pipeline.student.spd import SpdConfig, SpdDecoder, spd_loss
from pipeline.supervised import AugmentConfig, augment_pair
from schemas.scan import Scan

STATE_FILE = "student_state.pt"


class StudentConfig(BaseModel):
    """The student's recipe. Defaults: the paper's SGD (momentum 0.9, wd 1e-4), FCGF's loss, EYOC's augmentation."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    fcgf: FCGFConfig = SMALL_FCGF
    loss: HardestContrastiveConfig = HardestContrastiveConfig()
    spd: SpdConfig = SpdConfig()
    augment: AugmentConfig = AugmentConfig()
    batch_size: int = Field(2, ge=1, description="pairs per optimiser step")
    lr: float = Field(0.1, gt=0)
    momentum: float = Field(0.9, ge=0, lt=1)
    weight_decay: float = Field(1e-4, ge=0)
    lr_decay: float = Field(0.99, gt=0, le=1, description="exponential LR decay per epoch")
    checkpoint_every: int = Field(20, ge=1, description="optimiser steps between mid-epoch checkpoints")
    loader_workers: int = Field(0, ge=0, description="DataLoader worker processes reading and joining scans")
    min_confidence: float = Field(
        0.0, ge=0, le=1, description="skip pairs whose label confidence is below this (0: off; version-1 rows: 0)"
    )
    seed: int = 0


@dataclass(frozen=True)
class StudentEpochLog:
    epoch: int
    pairs: int  # pairs trained on (rows with labels)
    skipped: int  # rows not trained on: without labels (failed or empty) or below min_confidence
    steps: int
    loss_reg: float
    loss_spd: float  # NaN when SPD was off
    seconds: float
    below_confidence: int = 0  # of the skipped rows, those whose confidence is below min_confidence
    reduce_seconds: float = 0.0  # this rank's time in the step's collectives (with waiting for the other ranks)


@dataclass(frozen=True)
class _Item:
    coords_src: torch.Tensor
    coords_tgt: torch.Tensor
    points_src_in_tgt: torch.Tensor  # (M, 3) source voxels under the labeler's (augmented) pose
    points_tgt: torch.Tensor
    pairs: torch.Tensor  # (P, 2) label correspondences at voxel level
    spd_src: tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # voxel rows, F_sem, weights
    spd_tgt: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
    radius: float  # positive radius after the augmentation's scale
    generator: torch.Generator  # the pair's own sampling of L_reg's and L_SPD's points


class StudentTrainer:
    """Owns the student, f_theta and the optimiser; one ``train_epoch`` per label-store epoch."""

    def __init__(
        self,
        archive: Archive,
        out_dir: str | Path,
        config: StudentConfig,
        semantic_dim: int | None,
        device: str = "cpu",
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        """``rank`` / ``world_size`` > 1: a data-parallel rank of a joined torch.distributed group."""
        self.archive, self.out_dir, self.config = archive, Path(out_dir), config
        self.device = torch.device(device)
        self.rank, self.world_size = rank, world_size
        self.out_dir.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(config.seed)
        self.student = ResUNetBN2C(config.fcgf).to(self.device)
        self.decoder = SpdDecoder(config.fcgf.out_channels, semantic_dim or 1, config.spd).to(self.device)
        params = [*self.student.parameters(), *self.decoder.parameters()]
        self.optimizer = torch.optim.SGD(
            params, lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay
        )
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizer, gamma=config.lr_decay)
        self.state_path = self.out_dir / STATE_FILE
        self.epoch_done = -1  # last finished epoch
        self.consumed: dict[Unit, int] = {}  # progress inside the running epoch
        self.running_epoch: int | None = None
        self.trained_pair_ids: list[str] = []  # pairs this rank trained on in the last train_epoch call, in order
        self.reduce_seconds = 0.0  # of the last train_epoch call
        if self.rank == 0 and self.state_path.exists():
            self._apply(torch.load(self.state_path, map_location=self.device, weights_only=True))
        if self.world_size > 1:  # every rank starts from rank 0's state (its file need not be shared)
            payload = [_to_cpu(self._payload()) if self.rank == 0 else None]
            dist.broadcast_object_list(payload, src=0, device=self._collective_device)
            assert payload[0] is not None
            self._apply(payload[0])

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def _collective_device(self) -> torch.device:
        return collectives.collective_device(self.device)

    # --- state ---------------------------------------------------------------------------------------------
    def _save(self) -> None:
        """Every rank calls it at the same step; rank 0 writes the state with all ranks' progress."""
        consumed = dict(self.consumed)
        if self.distributed:
            gathered: list[dict[Unit, int] | None] = [None] * self.world_size
            dist.all_gather_object(gathered, consumed)
            consumed = {unit: rows for part in gathered for unit, rows in (part or {}).items()}
        if self.rank == 0:
            with atomic_path(self.state_path) as tmp:
                torch.save(self._payload(consumed), tmp)

    def _payload(self, consumed: dict[Unit, int] | None = None) -> dict[str, Any]:
        consumed = self.consumed if consumed is None else consumed
        return {
            "student": self.student.state_dict(),
            "decoder": self.decoder.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "epoch_done": self.epoch_done,
            "running_epoch": -1 if self.running_epoch is None else self.running_epoch,
            "consumed": [[file, group, rows] for (file, group), rows in sorted(consumed.items())],
        }

    def _apply(self, payload: dict[str, Any]) -> None:
        self.student.load_state_dict(payload["student"])
        self.decoder.load_state_dict(payload["decoder"])
        self.optimizer.load_state_dict(payload["optimizer"])
        self.scheduler.load_state_dict(payload["scheduler"])
        self.epoch_done = int(payload["epoch_done"])
        running = int(payload["running_epoch"])
        self.running_epoch = None if running < 0 else running
        self.consumed = {(str(f), int(g)): int(r) for f, g, r in payload["consumed"]}

    # --- training ------------------------------------------------------------------------------------------
    def train_epoch(
        self,
        epoch: int,
        units: Sequence[Unit],
        read_unit: Callable[..., Any],
        segmenter: Segmenter | None,
        use_spd: bool,
        stop_after_steps: int | None = None,
        cache: ScanCache | None = None,
    ) -> StudentEpochLog | None:
        """Train on one store epoch (resuming it if it was interrupted); None when stopped early on request.

        SPD's targets F_sem come from the scan ``cache`` when given (the labeler's entries), else the segmenter.
        """
        cfg, start = self.config, time.perf_counter()
        if epoch <= self.epoch_done:
            raise ValueError(f"epoch {epoch} was already trained (last finished: {self.epoch_done})")
        if self.running_epoch != epoch:
            self.running_epoch, self.consumed = epoch, {}
        use_spd = use_spd and cfg.spd.enabled and segmenter is not None
        dataset = LabelStoreDataset(
            units, read_unit, self.archive, epoch, cfg.seed, self.rank, self.world_size, self.consumed,
            cfg.min_confidence,
        )  # fmt: skip
        loader = DataLoader(
            dataset, batch_size=cfg.batch_size, collate_fn=collate_pairs, num_workers=cfg.loader_workers
        )
        pairs = skipped = steps = below = 0
        self.trained_pair_ids = []
        self.reduce_seconds = 0.0
        reg_total = spd_total = 0.0
        for batch in self._batches(loader):
            trained = [p for p in batch if p.source is not None]
            skipped += len(batch) - len(trained)
            below += sum(p.below_confidence for p in batch)
            self.trained_pair_ids.extend(p.pair_id for p in trained)
            n, reg_sum, spd_sum = self.step_pairs(epoch, trained, segmenter, use_spd, cache)
            if n:
                reg_total, spd_total, pairs, steps = (
                    reg_total + reg_sum / n,
                    spd_total + spd_sum / n,
                    pairs + n,
                    steps + 1,
                )
            for p in batch:
                self.consumed[p.unit] = max(self.consumed.get(p.unit, 0), p.row + 1)
            if steps and steps % cfg.checkpoint_every == 0:
                self._save()
            if stop_after_steps is not None and steps >= stop_after_steps:
                self._save()
                return None
        self.scheduler.step()
        if self.distributed:
            collectives.average_buffers(self.student, self.world_size)
            skipped, below = (int(x) for x in self._sum([skipped, below]))
        self.epoch_done, self.running_epoch, self.consumed = epoch, None, {}
        self._save()
        n = max(steps, 1)
        return StudentEpochLog(
            epoch, pairs, skipped, steps, reg_total / n, spd_total / n if use_spd else float("nan"),
            time.perf_counter() - start, below, self.reduce_seconds,
        )  # fmt: skip

    def _batches(self, loader: DataLoader[LabeledScanPair]) -> Iterator[list[LabeledScanPair]]:
        """The loader's batches; across ranks, one (possibly empty) batch per step until every shard is done."""
        if not self.distributed:
            yield from loader
            return
        batches = iter(loader)
        while True:
            batch = next(batches, None)
            start = time.perf_counter()
            active = collectives.any_active(batch is not None, self._collective_device)
            self.reduce_seconds += time.perf_counter() - start
            if not active:
                return
            yield batch or []

    def _sum(self, values: list[float]) -> list[float]:
        buffer = torch.tensor(values, dtype=torch.float64, device=self._collective_device)
        dist.all_reduce(buffer)
        return [float(v) for v in buffer.tolist()]

    def step_pairs(
        self,
        epoch: int,
        pairs: Sequence[LabeledScanPair],
        segmenter: Segmenter | None,
        use_spd: bool,
        cache: ScanCache | None = None,
    ) -> tuple[int, float, float]:
        """One optimiser step on this rank's ``pairs`` (with labels) of student epoch ``epoch``, the step of every
        rank at once; returns (pairs, sum of L_reg, sum of L_SPD) over the ranks."""
        use_spd = use_spd and self.config.spd.enabled and segmenter is not None
        self.student.train()
        self.decoder.train()
        items = [self._item(p, epoch, segmenter if use_spd else None, cache) for p in pairs]
        return self._step(items, use_spd)

    def _item(self, pair: LabeledScanPair, epoch: int, segmenter: Segmenter | None, cache: ScanCache | None) -> _Item:
        assert pair.source is not None and pair.target is not None
        cfg = self.config
        pair_seed = zlib.crc32(pair.pair_id.encode())
        rng = np.random.default_rng([cfg.seed, epoch, pair_seed])
        src, tgt, T, scale = augment_pair(
            pair.source.points, pair.target.points, pair.T_target_source, cfg.augment, rng
        )
        vox_src, vox_tgt = voxelize(src, cfg.fcgf.voxel_size), voxelize(tgt, cfg.fcgf.voxel_size)
        src_rows = vox_src.point_to_voxel.numpy()[pair.source_index]
        tgt_rows = vox_tgt.point_to_voxel.numpy()[pair.target_index]
        pairs = np.unique(np.stack([src_rows, tgt_rows], axis=1), axis=0)
        rep_src = transform_points(T, src[vox_src.voxel_to_point.numpy()])
        rep_tgt = tgt[vox_tgt.voxel_to_point.numpy()]
        empty = (torch.zeros(0, dtype=torch.int64), torch.zeros(0, 1), torch.zeros(0))
        spd_src = spd_tgt = empty
        if segmenter is not None and len(pair.spd_source_index):
            spd_src = _spd_targets(pair.source, segmenter, cache, pair.spd_source_index, vox_src.point_to_voxel,
                                   pair.spd_weights)  # fmt: skip
            spd_tgt = _spd_targets(pair.target, segmenter, cache, pair.spd_target_index, vox_tgt.point_to_voxel,
                                   pair.spd_weights)  # fmt: skip
        return _Item(
            vox_src.coords,
            vox_tgt.coords,
            torch.from_numpy(rep_src.astype(np.float32)),
            torch.from_numpy(rep_tgt.astype(np.float32)),
            torch.from_numpy(pairs.astype(np.int64)),
            spd_src,
            spd_tgt,
            cfg.loss.positive_radius_m * scale,
            torch.Generator().manual_seed((cfg.seed * 100_003 + epoch) * 2**32 + pair_seed),
        )

    def _step(self, items: list[_Item], use_spd: bool) -> tuple[int, float, float]:
        """One optimiser step on the batch's pairs (of every rank): the gradient of the mean over the pairs of
        L_reg + w * L_SPD. Returns (pairs, sum of L_reg, sum of L_SPD) over the ranks; no step with no pairs."""
        cfg, dev = self.config, self.device
        reg_terms, spd_terms = [], []
        self.optimizer.zero_grad(set_to_none=True)
        for item in items:
            # both clouds of a pair in one forward pass, as batch items 0 and 1
            coords_tgt = item.coords_tgt.clone()
            coords_tgt[:, 0] = 1
            coords = torch.cat([item.coords_src, coords_tgt]).to(dev)
            ones = torch.ones(len(coords), cfg.fcgf.in_channels, device=dev)
            out = self.student(SparseTensor.from_coords(coords, ones))
            f_src, f_tgt = out.features[: len(item.coords_src)], out.features[len(item.coords_src) :]
            loss_cfg = cfg.loss.model_copy(update={"positive_radius_m": item.radius})
            reg = hardest_contrastive_loss(
                f_src, f_tgt, item.points_src_in_tgt.to(dev), item.points_tgt.to(dev), item.pairs.to(dev),
                loss_cfg, item.generator,
            ).total  # fmt: skip
            reg_terms.append(reg)
            if use_spd:
                offset = len(item.coords_src)
                spd = sum(
                    (
                        spd_loss(self.decoder, out, rows.to(dev) + shift, emb.to(dev), w.to(dev), item.generator)
                        for (rows, emb, w), shift in ((item.spd_src, 0), (item.spd_tgt, offset))
                    ),
                    start=torch.zeros((), device=dev),
                )
                spd_terms.append(spd)
        reg_sum = torch.stack(reg_terms).sum() if reg_terms else torch.zeros((), device=dev)
        spd_sum = torch.stack(spd_terms).sum() if spd_terms else torch.zeros((), device=dev)
        n = len(items)
        if not self.distributed:
            if n:
                ((reg_sum + cfg.spd.weight * spd_sum) / n).backward()
                self.optimizer.step()
            return n, float(reg_sum.item()), float(spd_sum.item())
        if n:
            (reg_sum + cfg.spd.weight * spd_sum).backward()
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        sums = [n, reg_sum.item(), spd_sum.item()]
        start = time.perf_counter()
        total, reg_all, spd_all = collectives.reduce_step(params, sums, self._collective_device)
        self.reduce_seconds += time.perf_counter() - start
        if total:
            for p in params:
                if p.grad is not None:
                    p.grad.div_(total)
            self.optimizer.step()
        return int(total), reg_all, spd_all


def _to_cpu(value: Any) -> Any:
    """A state payload with its tensors on the CPU (broadcast between ranks on different devices)."""
    if isinstance(value, torch.Tensor):
        return value.cpu()
    if isinstance(value, dict):
        return {k: _to_cpu(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_to_cpu(v) for v in value]
    return value


def _spd_targets(
    scan: Scan,
    segmenter: Segmenter,
    cache: ScanCache | None,
    raw_index: np.ndarray,
    point_to_voxel: torch.Tensor,
    weights: np.ndarray,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(voxel rows, F_sem (S, d_sem), c_i) of SPD targets, one per voxel (the first target in it)."""
    rows = point_to_voxel.numpy()[raw_index]
    _, first = np.unique(rows, return_index=True)
    return (
        torch.from_numpy(rows[first].astype(np.int64)),
        torch.from_numpy(semantic_embeddings(scan, raw_index[first], segmenter, cache).astype(np.float32)),
        torch.from_numpy(weights[first].astype(np.float32)),
    )


def semantic_embeddings(scan: Scan, raw_index: np.ndarray, segmenter: Segmenter, cache: ScanCache | None) -> np.ndarray:
    """F_sem (K, d_sem) of raw points ``raw_index`` (K,) of ``scan``.

    SPD's targets are the labeler's voxel representatives, so the scan cache holds them; when one is not in the
    entry (the labels came from another voxel size), the segmenter runs on the scan.
    """
    if cache is not None:
        found = embeddings_at(cache.cues(scan), raw_index)
        if found is not None:
            return found
    return segmenter(scan).embeddings[raw_index]
