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
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from pydantic import BaseModel, ConfigDict, Field

from pipeline.archives.base import Archive
from pipeline.fcgf import ResUNetBN2C, save_checkpoint
from pipeline.pairs import i_max_schedule
from pipeline.scan_cache import ScanCache
from pipeline.segmentation.base import Segmenter
from pipeline.student.run_folder import log_tensorboard, read_records, select_best, write_records
from pipeline.student.side import EpochLabels, Ranks, StudentSide
from pipeline.student.trainer import StudentConfig, StudentTrainer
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
    trained: int = 0  # pairs trained on, over the passes run in this process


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
        self.side = StudentSide(
            archive, self.out, config.student, segmenter, device, cache, ranks, config.passes, config.ema_decay,
            config.val_pairs_per_bin,
        )  # fmt: skip
        self.records: list[EpochRecord] = self._load_records()

    @property
    def next_epoch(self) -> int:
        return len(self.records)

    def i_max(self, epoch: int) -> int:
        return i_max_schedule(epoch, self.config.epochs, self.config.i_end)

    def teacher_path(self, epoch: int) -> Path:
        return self.side.teacher_path(epoch)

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
        got = self.side.epoch(epoch, labels, use_spd, first_stage, self.config.model_dump_json())
        record = EpochRecord(
            epoch=epoch,
            i_max=i_max,
            teacher_version=self.label_request(epoch).teacher_version,
            teacher_update="copy" if first_stage else "ema",
            pairs=labels.pairs,
            pairs_ok=labels.pairs_ok,
            tir=labels.mean_gt_inlier_ratio,
            ar_before=labels.mean_ar_before,
            ar_after=labels.mean_ar_after,
            label_seconds=labels.seconds,
            wall_seconds=time.perf_counter() - start,
            **asdict(got),
        )
        self.records.append(record)
        write_records(self.out, LOOP_STATE, self.records)
        log_tensorboard(self.out, record)
        select_best(self.out / "checkpoints", self.records)
        return record

    @property
    def student(self) -> ResUNetBN2C:
        return self.side.student

    @property
    def epoch_done(self) -> int:
        return self.side.epoch_done

    @property
    def trainer(self) -> StudentTrainer | None:
        return self.side.trainer

    def validate(self, model: ResUNetBN2C) -> tuple[float, float]:
        """Mean top-1 / top-5 feature-match recall on the validation pairs (their poses are the only GT used)."""
        return validation_recall(model, self.archive, self.side.val_pairs, self.device)

    def best_checkpoint(self) -> Path:
        return self.out / "checkpoints" / "best.pt"

    def _load_records(self) -> list[EpochRecord]:
        return [EpochRecord(**row) for row in read_records(self.out, LOOP_STATE)]
