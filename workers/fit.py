"""``caesar fit``: a student trained on committed epochs of a label store, with no labeling of its own.

The store is the only link to whoever labeled it (a ``caesar label`` job, a service, a cluster, a bucket): each
epoch is read through its manifest, with the archive root, the segmenter and the scan cache of the job that
labeled it unless given. ``follow_plan`` waits for epochs that are still being labeled, so a labeling service
and this trainer on another machine run the loop through the store alone (the trainer's teachers/teacher-eNNN.pt
is the teacher for the next epoch). The student's half of an epoch is the loop's (``StudentSide``): the same
trainer, data-parallel ranks, teacher update, validation, checkpoints and best.pt.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import pyarrow.compute as pc
from pydantic import BaseModel, ConfigDict, Field

from pipeline.archives.base import Archive
from pipeline.scan_cache import ScanCache
from pipeline.segmentation.base import Segmenter
from pipeline.student.run_folder import log_tensorboard, read_records, select_best, write_records
from pipeline.student.side import Ranks, StudentSide
from pipeline.student.trainer import StudentConfig
from workers.store import LabelStore, StoreError, StoreVersionError
from workers.training import epoch_labels

FIT_STATE = "fit.json"


class FitInputError(ValueError):
    """Input that cannot be trained on, found before training: the message names the store, epoch or scan."""


class FitConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    store: str = Field(..., description="the label store's URI")
    student: StudentConfig = StudentConfig()
    passes: int = Field(1, ge=1, description="student passes over each store epoch")
    ema_decay: float = Field(0.2, ge=0, le=1, description="the teacher's EMA decay per epoch (EYOC's scripts)")
    val_pairs_per_bin: int = Field(4, ge=1, description="validation pairs per distance bin")


@dataclass(frozen=True)
class FitRecord:
    epoch: int  # the fit's epoch: its position in the plan of store epochs
    store_epoch: int
    teacher_version: str  # the teacher that labeled the store epoch
    i_max: int
    teacher_update: str  # "copy" (the store epoch is of the first stage, I_max = 1, or the fit's first) or "ema"
    spd: bool
    pairs: int  # rows of the store epoch
    pairs_ok: int
    failed: int  # rows without labels (status failed): skipped
    below_confidence: int  # rows below --min-confidence: skipped
    trained: int  # pairs trained on (over the passes run in this process)
    loss_reg: float
    loss_spd: float
    val_rho1: float
    val_rho5: float
    teacher_step: float
    teacher_distance: float
    train_seconds: float
    wall_seconds: float


def store_i_max(store: LabelStore, epoch: int) -> int:
    """The largest frame interval the epoch's job sampled (1 when the manifest does not say)."""
    pairs = store.epoch(epoch).manifest.job_spec.get("pairs", {})
    return int(pairs.get("i_max", 1)) if isinstance(pairs, dict) else 1


def check_epoch(store: LabelStore, epoch: int, archive: Archive) -> None:
    """FitInputError unless ``epoch`` is committed, readable by this code and its scans are in ``archive``."""
    committed = store.epochs()
    if epoch not in committed:
        raise FitInputError(f"store {store.uri}: epoch {epoch} is not committed (committed epochs: {committed})")
    try:
        labels = store.epoch(epoch)
        units = labels.units()
        if units:
            labels.read_unit(units[0], columns=["pair_id"])  # refuses a file of another schema version
        table = labels.read(columns=["sequence", "source", "target", "status"])
    except (StoreError, StoreVersionError, OSError) as error:
        raise FitInputError(f"store {store.uri}: epoch {epoch} cannot be read: {error}") from None
    ok = table.filter(pc.equal(table["status"], "ok"))
    frames: dict[str, set[int]] = {}
    for sequence, source, target in zip(*(ok[c].to_pylist() for c in ("sequence", "source", "target")), strict=True):
        if sequence not in frames:
            try:
                frames[sequence] = {int(f) for f in archive.index(sequence).frames}
            except (ValueError, OSError) as error:
                raise FitInputError(
                    f"store {store.uri}: epoch {epoch} labels sequence {sequence}, which archive {archive.root} "
                    f"cannot read: {error}"
                ) from None
        for frame in (source, target):
            if int(frame) not in frames[sequence]:
                raise FitInputError(
                    f"store {store.uri}: epoch {epoch} labels scan {sequence}/{frame}, which is not in archive "
                    f"{archive.root}"
                )


def follow_plan(
    store: LabelStore,
    epochs: list[int],
    rounds: int = 1,
    follow: bool = False,
    last: int | None = None,
    timeout_s: float = 3600.0,
    poll_s: float = 5.0,
    on_wait: Callable[[int], None] | None = None,
) -> Iterator[int]:
    """The store epochs to train on, in order: ``epochs`` ``rounds`` times; with ``follow``, then every next epoch
    as its manifest lands (polled every ``poll_s``), until ``last`` is trained or none lands within ``timeout_s``."""
    for _ in range(rounds):
        yield from epochs
    if not follow:
        return
    wanted = (max(epochs) + 1) if epochs else 0
    while last is None or wanted <= last:
        if on_wait is not None:
            on_wait(wanted)
        deadline = time.monotonic() + timeout_s
        while wanted not in store.epochs():
            if time.monotonic() >= deadline:
                return
            time.sleep(poll_s)
        yield wanted
        wanted += 1


class StoreFit:
    """A run folder of ``caesar fit``: the student side, fit.json / epochs.csv, TensorBoard, best.pt."""

    def __init__(
        self,
        store: LabelStore,
        archive: Archive,
        out: Path,
        config: FitConfig,
        segmenter: Segmenter | None,
        device: str = "cpu",
        cache: ScanCache | None = None,
        ranks: Ranks | None = None,
    ) -> None:
        self.store, self.archive, self.out, self.config = store, archive, out, config
        self.side = StudentSide(
            archive, out, config.student, segmenter, device, cache, ranks, config.passes, config.ema_decay,
            config.val_pairs_per_bin,
        )  # fmt: skip
        self.records = [FitRecord(**row) for row in read_records(out, FIT_STATE)]

    def run(self, plan: Iterable[int], on_epoch: Callable[[FitRecord], None] | None = None) -> list[FitRecord]:
        """Train on the plan's store epochs in order; a resumed run skips (and checks) the finished ones."""
        for index, store_epoch in enumerate(plan):
            if index < len(self.records):
                if self.records[index].store_epoch != store_epoch:
                    raise FitInputError(
                        f"{self.out} trained store epoch {self.records[index].store_epoch} as its epoch {index}; "
                        f"this plan gives epoch {store_epoch} there (resume with the same --store-epoch)"
                    )
                continue
            check_epoch(self.store, store_epoch, self.archive)
            record = self.run_epoch(index, store_epoch)
            if on_epoch is not None:
                on_epoch(record)
        return self.records

    def run_epoch(self, index: int, store_epoch: int) -> FitRecord:
        start = time.perf_counter()
        labels = epoch_labels(self.store.uri, store_epoch, 0.0)
        i_max = store_i_max(self.store, store_epoch)
        first_stage = i_max == 1 or index == 0
        use_spd = i_max > 1  # the first stage trains without SPD, as the loop does
        got = self.side.epoch(index, labels, use_spd, first_stage, self.config.model_dump_json())
        record = FitRecord(
            epoch=index,
            store_epoch=store_epoch,
            teacher_version=self.store.epoch(store_epoch).manifest.teacher_version,
            i_max=i_max,
            teacher_update="copy" if first_stage else "ema",
            pairs=labels.pairs,
            pairs_ok=labels.pairs_ok,
            failed=labels.pairs - labels.pairs_ok,
            wall_seconds=time.perf_counter() - start,
            **asdict(got),
        )
        self.records.append(record)
        write_records(self.out, FIT_STATE, self.records)
        log_tensorboard(self.out, record)
        select_best(self.out / "checkpoints", self.records)
        return record


def describe(record: FitRecord) -> dict[str, Any]:
    """The record's line for the CLI, as key -> shown value."""
    return {
        "store epoch": record.store_epoch,
        "pairs": f"{record.trained} trained / {record.pairs} ({record.failed} failed, "
        f"{record.below_confidence} below confidence)",
        "L_reg": f"{record.loss_reg:.3f}",
        "L_SPD": f"{record.loss_spd:.3f}" if record.spd else "off",
        "val rho1/rho5": f"{record.val_rho1:.3f}/{record.val_rho5:.3f}",
        f"teacher ({record.teacher_update})": f"moved {record.teacher_step:.3f}, {record.teacher_distance:.3f} "
        "from the student",
        "training": f"{record.train_seconds:.0f} s",
    }
