"""The labeling side of the unsupervised loop: each epoch's labeling job, and the store epoch it leaves.

``in_process_labeling`` runs the job on the connected Ray from the trainer's process; the service variant
(``service.client``) submits the same JobSpec over HTTP. Either way the loop only sees ``EpochLabels``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from pipeline.student.loop import LabelRequest
from pipeline.student.side import EpochLabels
from schemas.jobs import JobProgress, JobSpec, PairSelection, TeacherSpec
from workers.store import open_store


def epoch_job(base: JobSpec, request: LabelRequest) -> JobSpec:
    """``base`` (archive, segmenter, labeler, store) with the epoch's teacher, interval schedule and seed."""
    pairs = base.pairs.model_copy(update={"protocol": "train", "i_max": request.i_max, "seed": request.epoch})
    return base.model_copy(
        update={
            "teacher": TeacherSpec(version=request.teacher_version, checkpoint=str(request.teacher_checkpoint)),
            "pairs": PairSelection.model_validate(pairs.model_dump()),
            "epoch": request.epoch,
        }
    )


def epoch_job_id(request: LabelRequest) -> str:
    """Deterministic, so that a resumed loop resumes the same job from its commit records; the epoch is in it
    because an overlapped loop labels two epochs with one teacher version."""
    return f"{request.teacher_version}-labels-e{request.epoch:03d}"


def epoch_labels(store_uri: str, epoch: int, seconds: float) -> EpochLabels:
    """The committed epoch's units and its quality aggregates from DuckDB."""
    store = open_store(store_uri)
    store_epoch = store.epoch(epoch)
    row = (
        store.connect()
        .execute(
            "SELECT count(*), count_if(status = 'ok'), avg(gt_inlier_ratio), avg(ar_before), avg(ar_after) "
            "FROM pairs WHERE epoch = ?",
            [epoch],
        )
        .fetchone()
    )
    assert row is not None

    def value(x: object) -> float:
        return float("nan") if x is None else float(x)  # type: ignore[arg-type]

    return EpochLabels(
        units=store_epoch.units(),
        read_unit=store_epoch.read_unit,
        pairs=int(row[0]),
        pairs_ok=int(row[1]),
        mean_gt_inlier_ratio=value(row[2]),
        mean_ar_before=value(row[3]),
        mean_ar_after=value(row[4]),
        seconds=seconds,
        store=store.uri,
        store_epoch=epoch,
    )


def in_process_labeling(
    base: JobSpec,
    num_workers: int | None = None,
    on_progress: Callable[[JobProgress], None] | None = None,
) -> Callable[[LabelRequest], EpochLabels]:
    """A ``label_epoch`` for the loop that runs each epoch's job on the connected Ray."""
    from workers.driver import run_job

    def label_epoch(request: LabelRequest) -> EpochLabels:
        start = time.perf_counter()
        final = run_job(epoch_job(base, request), epoch_job_id(request), on_progress, num_workers=num_workers)
        if final.state != "succeeded":
            raise RuntimeError(f"labeling epoch {request.epoch} ended {final.state}: {final.error}")
        labels = epoch_labels(base.store, request.epoch, time.perf_counter() - start)
        if labels.pairs_ok == 0:
            raise RuntimeError(f"labeling epoch {request.epoch} produced no usable labels ({labels.pairs} pairs)")
        return labels

    return label_epoch
