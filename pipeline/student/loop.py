"""The unsupervised teacher-student loop, one epoch at a time (the paper's training pipeline).

Epoch e: the teacher (random init at e = 0) labels the epoch's training pairs into the store (through the
injected ``label_epoch``: the service, or the Ray driver in-process), the student trains on that store epoch,
the teacher is updated (copied from the student while I_max = 1, the first progressive stage; an EMA of the
student afterwards), and the student is validated on the validation split. Checkpoint selection uses the
validation split only, never training or test poses. ``loop.json`` records finished epochs: a crashed run
resumes from the last finished one (the labeling job resumes from its commit records, the student from its
mid-epoch state). The student trains in this process, or on data-parallel ``ranks`` (``workers.ranks``) that
read the store epoch themselves.

With ``overlap`` the labeling job of epoch e + 1 runs while the student trains epoch e, labeled by the teacher
of epoch e (the teacher lags one epoch: epochs 0 and 1 are both labeled by the random init).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import torch
from pydantic import BaseModel, ConfigDict, Field

from pipeline.archives.base import Archive
from pipeline.fcgf import ResUNetBN2C, load_checkpoint, save_checkpoint
from pipeline.pairs import i_max_schedule, limit_per_bin, pairs_of_archive
from pipeline.scan_cache import ScanCache
from pipeline.segmentation.base import Segmenter
from pipeline.student.dataset import Unit
from pipeline.student.run_folder import log_tensorboard, read_records, select_best, update_teacher, write_records
from pipeline.student.trainer import StudentConfig, StudentEpochLog, StudentTrainer
from pipeline.supervised import validation_recall

LOOP_STATE = "loop.json"


class LoopConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    epochs: int = Field(4, ge=1)
    i_end: int = Field(11, ge=1, description="I_max at the last epoch (EYOC: 30 on KITTI)")
    ema_decay: float = Field(
        0.2, ge=0, le=1, description="teacher <- d * teacher + (1 - d) * student once per epoch (EYOC's scripts: 0.2)"
    )
    student: StudentConfig = StudentConfig()
    val_pairs_per_bin: int = Field(4, ge=1, description="validation pairs per distance bin (feature-match recall)")
    run_name: str = Field("caesar", pattern=r"^[A-Za-z0-9._-]+$", description="prefix of the teacher versions")
    passes: int = Field(
        1,
        ge=1,
        description="student passes over each store epoch, each with its own shuffle and augmentations (1: the "
        "paper's one pass per labeled epoch); more passes buy training where labeling is the expensive part",
    )
    overlap: bool = Field(
        False,
        description="label epoch e + 1 with the teacher of epoch e while the student trains epoch e (the teacher "
        "lags one epoch); pays where labeling and training have their own resources (a Ray cluster, a GPU)",
    )


@dataclass(frozen=True)
class LabelRequest:
    """What the loop asks the labeling side for: one store epoch labeled by one teacher."""

    epoch: int
    i_max: int
    teacher_checkpoint: Path
    teacher_version: str


@dataclass(frozen=True)
class EpochLabels:
    """A committed store epoch as the loop consumes it, with its quality aggregates (NaN when unknown)."""

    units: Sequence[Unit]
    read_unit: Callable[..., Any]
    pairs: int
    pairs_ok: int
    mean_gt_inlier_ratio: float  # tIR: the labels' inlier ratio under ground truth (monitoring only)
    mean_ar_before: float
    mean_ar_after: float
    seconds: float
    store: str = ""  # the store's URI and the epoch in it, for ranks that open the epoch themselves
    store_epoch: int = -1


class Ranks(Protocol):
    """Data-parallel ranks training the student (``workers.ranks``): the last finished epoch, rank 0's weights."""

    epoch_done: int
    student: ResUNetBN2C

    def train_epoch(self, student_epoch: int, store_uri: str, store_epoch: int, use_spd: bool) -> StudentEpochLog:
        """Every rank trains its shard of ``store_epoch`` as student epoch ``student_epoch``."""
        ...


@dataclass(frozen=True)
class EpochRecord:
    epoch: int
    i_max: int
    teacher_version: str
    teacher_update: str  # "copy" (first stage) or "ema"
    spd: bool
    pairs: int
    pairs_ok: int
    tir: float
    ar_before: float
    ar_after: float
    loss_reg: float
    loss_spd: float
    val_rho1: float
    val_rho5: float
    label_seconds: float
    train_seconds: float
    below_confidence: int = 0  # pairs the trainer skipped for a label confidence below min_confidence
    wall_seconds: float = float("nan")  # the epoch's wall time: waiting for its labels, training, validation
    teacher_step: float = float("nan")  # how far the teacher's update moved it (L2 over its parameters)
    teacher_distance: float = float("nan")  # the updated teacher's L2 distance from the student


def _mean(values: list[float]) -> float:
    """The passes' mean; NaN when no pass ran in this process (all finished before an interruption)."""
    return sum(values) / len(values) if values else float("nan")


class UnsupervisedLoop:
    """Owns a run folder: teachers/, the student state, student checkpoints, epochs.csv, loop.json."""

    def __init__(
        self,
        archive: Archive,
        out_dir: str | Path,
        config: LoopConfig,
        label_epoch: Callable[[LabelRequest], EpochLabels],
        segmenter: Segmenter | None,
        device: str = "cpu",
        cache: ScanCache | None = None,
        ranks: Ranks | None = None,
    ) -> None:
        """``ranks``: train on data-parallel ranks instead of in this process."""
        self.archive, self.out, self.config = archive, Path(out_dir), config
        self.label_epoch, self.segmenter, self.device = label_epoch, segmenter, device
        self.cache = cache  # the scan cache the labeling jobs fill; SPD reads F_sem from it
        for sub in ("teachers", "checkpoints"):
            (self.out / sub).mkdir(parents=True, exist_ok=True)
        semantic_dim = getattr(segmenter, "embedding_dim", None)
        self.ranks = ranks
        self.trainer = None if ranks else StudentTrainer(archive, self.out, config.student, semantic_dim, device)
        val = pairs_of_archive(archive, archive.sequences("val"), "eval", seed=config.student.seed)
        self.val_pairs = limit_per_bin(val, config.val_pairs_per_bin)
        self.records: list[EpochRecord] = self._load_records()

    @property
    def next_epoch(self) -> int:
        return len(self.records)

    def i_max(self, epoch: int) -> int:
        return i_max_schedule(epoch, self.config.epochs, self.config.i_end)

    def teacher_path(self, epoch: int) -> Path:
        return self.out / "teachers" / f"teacher-e{epoch:03d}.pt"

    def teacher_version(self, epoch: int) -> str:
        return f"{self.config.run_name}-e{epoch:03d}"

    def label_request(self, epoch: int) -> LabelRequest:
        """Epoch ``epoch``'s labeling job: its own teacher, or with ``overlap`` the previous epoch's."""
        teacher = max(epoch - 1, 0) if self.config.overlap else epoch
        return LabelRequest(epoch, self.i_max(epoch), self.teacher_path(teacher), self.teacher_version(teacher))

    def run(self, on_epoch: Callable[[EpochRecord], None] | None = None) -> list[EpochRecord]:
        if self.next_epoch == 0 and not self.teacher_path(0).exists():
            # epoch 0's teacher: a random init, as the paper allows (no pre-training, no identity-pose prior)
            torch.manual_seed(self.config.student.seed + 1)
            save_checkpoint(self.teacher_path(0), ResUNetBN2C(self.config.student.fcgf), {"epoch": -1})
        epochs = range(self.next_epoch, self.config.epochs)
        # one labeling job at a time, in a thread: it waits on Ray or the service while this thread trains
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="labeling") as labeling:
            pending: Future[EpochLabels] | None = None
            for epoch in epochs:
                start = time.perf_counter()
                labels = (pending or labeling.submit(self.label_epoch, self.label_request(epoch))).result()
                pending = None
                if self.config.overlap and epoch + 1 < self.config.epochs:
                    pending = labeling.submit(self.label_epoch, self.label_request(epoch + 1))
                record = self.run_epoch(epoch, labels, start)
                if on_epoch is not None:
                    on_epoch(record)
        return self.records

    def run_epoch(self, epoch: int, labels: EpochLabels, start: float) -> EpochRecord:
        """Train the student on epoch ``epoch``'s labels, update the teacher, validate, record (``start``: the
        epoch's perf_counter start, before its labels were awaited)."""
        i_max = self.i_max(epoch)
        first_stage = i_max == 1
        use_spd = not first_stage  # the first stage trains without SPD (the paper)
        logs = []
        for student_epoch in range(epoch * self.config.passes, (epoch + 1) * self.config.passes):
            if student_epoch <= self.epoch_done:
                continue  # a pass finished before an interruption
            logs.append(self.train_pass(student_epoch, labels, use_spd))
        teacher, _ = load_checkpoint(self.teacher_path(epoch), self.device)
        step, distance = update_teacher(teacher, self.student, first_stage, self.config.ema_decay)
        save_checkpoint(self.teacher_path(epoch + 1), teacher, {"epoch": epoch})
        rho1, rho5 = self.validate(self.student)
        extra = {"epoch": epoch, "loop_config": self.config.model_dump_json()}  # the recipe travels with the weights
        save_checkpoint(self.out / "checkpoints" / f"student-e{epoch:03d}.pt", self.student, extra)
        record = EpochRecord(
            epoch=epoch,
            i_max=i_max,
            teacher_version=self.label_request(epoch).teacher_version,
            teacher_update="copy" if first_stage else "ema",
            spd=use_spd and any(g.loss_spd == g.loss_spd for g in logs),
            pairs=labels.pairs,
            pairs_ok=labels.pairs_ok,
            tir=labels.mean_gt_inlier_ratio,
            ar_before=labels.mean_ar_before,
            ar_after=labels.mean_ar_after,
            loss_reg=_mean([g.loss_reg for g in logs]),
            loss_spd=_mean([g.loss_spd for g in logs]),
            val_rho1=rho1,
            val_rho5=rho5,
            label_seconds=labels.seconds,
            train_seconds=sum(g.seconds for g in logs),
            below_confidence=max((g.below_confidence for g in logs), default=0),
            wall_seconds=time.perf_counter() - start,
            teacher_step=step,
            teacher_distance=distance,
        )
        self.records.append(record)
        write_records(self.out, LOOP_STATE, self.records)
        log_tensorboard(self.out, record)
        select_best(self.out / "checkpoints", self.records)
        return record

    @property
    def student(self) -> ResUNetBN2C:
        return self.ranks.student if self.ranks is not None else self._trainer.student

    @property
    def epoch_done(self) -> int:
        """The last finished student epoch (pass)."""
        return self.ranks.epoch_done if self.ranks is not None else self._trainer.epoch_done

    @property
    def _trainer(self) -> StudentTrainer:
        assert self.trainer is not None
        return self.trainer

    def train_pass(self, student_epoch: int, labels: EpochLabels, use_spd: bool) -> StudentEpochLog:
        """One student pass over the labels, here or on the ranks."""
        if self.ranks is not None:
            if not labels.store:
                raise ValueError("data-parallel ranks read the store epoch themselves: the labels need its URI")
            return self.ranks.train_epoch(student_epoch, labels.store, labels.store_epoch, use_spd)
        log = self._trainer.train_epoch(
            student_epoch, labels.units, labels.read_unit, self.segmenter, use_spd, cache=self.cache
        )
        assert log is not None  # no early stop was requested
        return log

    def validate(self, model: ResUNetBN2C) -> tuple[float, float]:
        """Mean top-1 / top-5 feature-match recall on the validation pairs (their poses are the only GT used)."""
        return validation_recall(model, self.archive, self.val_pairs, self.device)

    def best_checkpoint(self) -> Path:
        return self.out / "checkpoints" / "best.pt"

    def _load_records(self) -> list[EpochRecord]:
        return [EpochRecord(**row) for row in read_records(self.out, LOOP_STATE)]
