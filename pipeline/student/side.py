"""The student's half of an epoch, shared by the unsupervised loop and ``caesar fit``: the passes over a committed
store epoch (in this process or on data-parallel ranks), the teacher's update, validation and the checkpoint.

Run folder: ``student_state.pt`` (the trainer's state), ``teachers/teacher-eNNN.pt`` (the teacher that labels epoch
NNN; the update after epoch e writes e + 1), ``checkpoints/student-eNNN.pt`` (each carrying its run's config).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from pipeline.archives.base import Archive
from pipeline.fcgf import ResUNetBN2C, load_checkpoint, save_checkpoint
from pipeline.pairs import limit_per_bin, pairs_of_archive
from pipeline.scan_cache import ScanCache
from pipeline.segmentation.base import Segmenter
from pipeline.student.dataset import Unit
from pipeline.student.run_folder import update_teacher
from pipeline.student.trainer import StudentConfig, StudentEpochLog, StudentTrainer
from pipeline.supervised import validation_recall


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
class StudentOutcome:
    """What one epoch did to the student and the teacher (the passes' means; NaN when no pass ran here)."""

    spd: bool
    trained: int  # pairs trained on, over the passes that ran in this process
    below_confidence: int
    loss_reg: float
    loss_spd: float
    val_rho1: float
    val_rho5: float
    train_seconds: float
    teacher_step: float
    teacher_distance: float


def _mean(values: list[float]) -> float:
    """The passes' mean; NaN when no pass ran in this process (all finished before an interruption)."""
    return sum(values) / len(values) if values else float("nan")


class StudentSide:
    """The student, its trainer (or ranks), the teacher files and the validation pairs of one run folder."""

    def __init__(
        self,
        archive: Archive,
        out: Path,
        config: StudentConfig,
        segmenter: Segmenter | None,
        device: str = "cpu",
        cache: ScanCache | None = None,
        ranks: Ranks | None = None,
        passes: int = 1,
        ema_decay: float = 0.2,
        val_pairs_per_bin: int = 4,
    ) -> None:
        """``ranks``: train on data-parallel ranks instead of in this process."""
        self.archive, self.out, self.config, self.segmenter, self.device = archive, out, config, segmenter, device
        self.cache, self.ranks, self.passes, self.ema_decay = cache, ranks, passes, ema_decay
        for sub in ("teachers", "checkpoints"):
            (out / sub).mkdir(parents=True, exist_ok=True)
        dim = getattr(segmenter, "embedding_dim", None)
        self.trainer = None if ranks else StudentTrainer(archive, out, config, dim, device)
        # checkpoint selection, not the protocol: the dense sampler's pairs, many even on a short validation split
        val = pairs_of_archive(archive, archive.sequences("val"), "eval", seed=config.seed, sampler="dense")
        self.val_pairs = limit_per_bin(val, val_pairs_per_bin)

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

    def teacher_path(self, epoch: int) -> Path:
        return self.out / "teachers" / f"teacher-e{epoch:03d}.pt"

    def epoch(
        self, epoch: int, labels: EpochLabels, use_spd: bool, copy_teacher: bool, config_json: str
    ) -> StudentOutcome:
        """Passes ``epoch * passes ..`` over ``labels``, then teacher e + 1 from teacher e (a copy of the student
        when ``copy_teacher`` or when there is no teacher e), validation, ``student-eNNN.pt`` with ``config_json``."""
        logs = []
        for student_epoch in range(epoch * self.passes, (epoch + 1) * self.passes):
            if student_epoch <= self.epoch_done:
                continue  # a pass finished before an interruption
            logs.append(self.train_pass(student_epoch, labels, use_spd))
        if self.teacher_path(epoch).exists():
            teacher, _ = load_checkpoint(self.teacher_path(epoch), self.device)
        else:
            teacher, copy_teacher = ResUNetBN2C(self.config.fcgf).to(self.device), True
        step, distance = update_teacher(teacher, self.student, copy_teacher, self.ema_decay)
        save_checkpoint(self.teacher_path(epoch + 1), teacher, {"epoch": epoch})
        rho1, rho5 = validation_recall(self.student, self.archive, self.val_pairs, self.device)
        extra = {"epoch": epoch, "run_config": config_json}  # the recipe travels with the weights
        save_checkpoint(self.out / "checkpoints" / f"student-e{epoch:03d}.pt", self.student, extra)
        return StudentOutcome(
            spd=use_spd and any(g.loss_spd == g.loss_spd for g in logs),
            trained=sum(g.pairs for g in logs),
            below_confidence=max((g.below_confidence for g in logs), default=0),
            loss_reg=_mean([g.loss_reg for g in logs]),
            loss_spd=_mean([g.loss_spd for g in logs]),
            val_rho1=rho1,
            val_rho5=rho5,
            train_seconds=sum(g.seconds for g in logs),
            teacher_step=step,
            teacher_distance=distance,
        )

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
