"""``caesar fit``: train a student on committed epochs of a label store (local or ``s3://``), optionally following
a store that is still being labeled, in this process or on data-parallel ranks (local processes or Ray actors)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from service.cli_common import SeedOpt, SmallOpt, bad_input

if TYPE_CHECKING:
    from pipeline.archives.base import Archive
    from pipeline.scan_cache import ScanCache
    from pipeline.segmentation.base import Segmenter
    from schemas.jobs import JobSpec
    from workers.store import LabelStore


def register(app: typer.Typer) -> None:
    app.command("fit")(fit)


def fit(
    store: Annotated[str, typer.Option(help="the label store: a folder, file:// or s3://bucket/prefix")],
    out: Annotated[Path, typer.Option(help="run folder: checkpoints/ (best.pt), teachers/, epochs.csv, tensorboard/")],
    store_epoch: Annotated[
        list[str] | None,
        typer.Option(help="store epoch N or range A-B to train on, repeatable (default: every committed epoch)"),
    ] = None,
    epochs: Annotated[int, typer.Option(min=1, help="rounds over the chosen store epochs")] = 1,
    root: Annotated[str | None, typer.Option(help="archive root (default: the one in the store's manifest)")] = None,
    dataset: Annotated[
        str | None, typer.Option(help="archive layout: kitti, nuscenes, folder (default: the manifest's)")
    ] = None,
    segmenter: Annotated[str | None, typer.Option(help="F_sem for SPD (default: the labeling job's segmenter)")] = None,
    segmenter_checkpoint: Annotated[Path | None, typer.Option(help="F_sem checkpoint")] = None,
    cache_root: Annotated[
        str | None, typer.Option(help="scan cache SPD reads F_sem from (default: the labeling job's)")
    ] = None,
    small: SmallOpt = False,
    spd: Annotated[bool, typer.Option(help="the student's SPD distillation (store epochs with I_max > 1)")] = True,
    min_confidence: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="skip pairs whose label confidence is below this")
    ] = 0.0,
    max_yaw_deg: Annotated[
        float, typer.Option(min=0.0, max=180.0, help="the student's random source yaw (EYOC: 180; FCGF's KITTI: 0.4)")
    ] = 180.0,
    passes: Annotated[int, typer.Option(min=1, help="student passes over each store epoch")] = 1,
    batch_size: Annotated[int, typer.Option(min=1, help="pairs per optimiser step (per rank)")] = 2,
    checkpoint_every: Annotated[int, typer.Option(min=1, help="optimiser steps between mid-epoch states")] = 20,
    ema_decay: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="the teacher's EMA decay, once per epoch (EYOC's scripts: 0.2)")
    ] = 0.2,
    val_pairs_per_bin: Annotated[int, typer.Option(min=1, help="validation pairs per distance bin")] = 4,
    resume: Annotated[bool, typer.Option(help="continue the run in --out where it stopped")] = False,
    follow: Annotated[
        bool, typer.Option(help="after the chosen epochs, train each next epoch as it is committed")
    ] = False,
    follow_timeout: Annotated[
        float, typer.Option(min=0.0, help="seconds --follow waits for the next commit before it ends")
    ] = 3600.0,
    last_epoch: Annotated[int | None, typer.Option(min=0, help="--follow ends after this store epoch")] = None,
    poll_seconds: Annotated[float, typer.Option(min=0.01, help="how often --follow reads the store")] = 5.0,
    processes: Annotated[int, typer.Option(min=1, help="data-parallel ranks on this machine")] = 1,
    ray_address: Annotated[
        str | None, typer.Option(help="run the ranks as actors on this Ray ('local' or a cluster address)")
    ] = None,
    workers: Annotated[int, typer.Option(min=1, help="ranks on Ray (with --ray-address)")] = 1,
    gpus_per_worker: Annotated[float, typer.Option(min=0.0, help="GPUs per Ray rank")] = 0.0,
    threads: Annotated[int | None, typer.Option(min=1, help="torch threads per rank (default: 1 with ranks)")] = None,
    device: Annotated[str, typer.Option(help="torch device: cpu, cuda (ranks spread over the GPUs), cuda:N")] = "cpu",
    seed: SeedOpt = 0,
) -> None:
    """Train a student FCGF on a label store's committed epochs; best.pt is chosen on the validation split."""
    from pydantic import ValidationError

    from pipeline.student.trainer import STATE_FILE
    from service.cli_train import student_recipe
    from workers.fit import FIT_STATE, FitConfig, FitInputError, StoreFit, check_epoch, describe, follow_plan
    from workers.ranks import RankSetup, start_ranks

    labels = _open_store(store)
    chosen = _chosen_epochs(labels, store_epoch, follow)
    spec = _labeling_spec(labels, chosen, root, dataset, segmenter, segmenter_checkpoint, cache_root, spd)
    try:
        config = FitConfig(
            store=labels.uri,
            student=student_recipe(
                small, spd, max_yaw_deg, seed, min_confidence, batch_size=batch_size, checkpoint_every=checkpoint_every
            ),
            passes=passes,
            ema_decay=ema_decay,
            val_pairs_per_bin=val_pairs_per_bin,
        )
    except ValidationError as error:
        bad_input(str(error))
    held = [name for name in (FIT_STATE, STATE_FILE) if (out / name).exists()]
    if held and not resume:
        bad_input(f"{out} holds a run ({', '.join(held)}): pass --resume to continue it, or give another --out")
    archive = _open_archive(spec)
    try:
        for epoch in chosen:  # every chosen epoch before the first step: a bad one fails the run now, not later
            check_epoch(labels, epoch, archive)
    except FitInputError as error:
        bad_input(str(error))
    ranked = processes > 1 or ray_address is not None
    if ray_address is not None:
        from workers.cluster import connect

        connect(ray_address)
    setup = RankSetup(spec, str(out.resolve()), config.student, device, threads or 1)
    ranks = start_ranks(setup, processes, workers if ray_address is not None else None, gpus_per_worker)
    try:
        if threads is not None and not ranked:
            import torch

            torch.set_num_threads(threads)
        semantics, cache = (None, None) if ranked else _spd_inputs(spec, config.student.fcgf.voxel_size, device)
        run = StoreFit(labels, archive, out, config, semantics, device, cache, ranks)
        (out / "fit_config.json").write_text(config.model_dump_json(indent=1))
        if run.records:
            typer.echo(f"resuming {out} after its epoch {run.records[-1].epoch}")

        def waiting(epoch: int) -> None:
            typer.echo(f"waiting up to {follow_timeout:.0f} s for store epoch {epoch} to be committed")

        plan = follow_plan(labels, chosen, epochs, follow, last_epoch, follow_timeout, poll_seconds, waiting)
        try:
            records = run.run(plan, on_epoch=lambda r: typer.echo(f"epoch {r.epoch}: " + ", ".join(
                f"{k} {v}" for k, v in describe(r).items())))  # fmt: skip
        except FitInputError as error:
            bad_input(str(error))
    finally:
        if ranks is not None:
            ranks.close()
    if not records:
        bad_input(f"store {labels.uri}: no epoch was trained (none committed, none landed within --follow-timeout)")
    typer.echo(f"\nrun folder: {out}\n  best student: {out / 'checkpoints' / 'best.pt'}\n  epochs: {out}/epochs.csv")


def _open_store(uri: str) -> LabelStore:
    from workers.store import StoreError, open_store

    try:
        return open_store(uri)
    except StoreError as error:
        bad_input(f"store {uri}: {error}")


def _chosen_epochs(store: LabelStore, values: list[str] | None, follow: bool) -> list[int]:
    """``--store-epoch`` values (N or A-B) in the order given; every committed epoch by default."""
    from workers.store import StoreError

    try:
        committed = store.epochs()
    except StoreError as error:
        bad_input(f"store {store.uri}: {error}")
    if not values:
        if not committed and not follow:
            bad_input(f"store {store.uri}: no committed epoch (label one first, or --follow the labeling)")
        return committed
    chosen: list[int] = []
    for value in values:
        first, sep, last = value.partition("-")
        if not first.isdigit() or (sep and not last.isdigit()):
            bad_input(f"--store-epoch {value!r}: expected an epoch N or a range A-B")
        start, end = int(first), int(last) if sep else int(first)
        if end < start:
            bad_input(f"--store-epoch {value!r}: the range ends before it starts")
        chosen.extend(range(start, end + 1))
    missing = [e for e in chosen if e not in committed]
    if missing:
        bad_input(f"store {store.uri}: epoch {missing[0]} is not committed (committed epochs: {committed})")
    return chosen


def _labeling_spec(
    store: LabelStore,
    epochs: list[int],
    root: str | None,
    dataset: str | None,
    segmenter: str | None,
    checkpoint: Path | None,
    cache_root: str | None,
    spd: bool,
) -> JobSpec:
    """The job that labeled the first chosen epoch (its archive, segmenter, scan cache), with the overrides."""
    from pydantic import ValidationError

    from schemas.jobs import JobSpec, PairSelection, SegmenterSpec, TeacherSpec
    from workers.store import StoreError, StoreVersionError

    committed = store.epochs()
    first = epochs[0] if epochs else (committed[0] if committed else None)
    try:
        recorded: dict[str, object] = dict(store.epoch(first).manifest.job_spec) if first is not None else {}
    except (StoreError, StoreVersionError) as error:
        bad_input(f"store {store.uri}: epoch {first} cannot be read: {error}")
    fields: dict[str, object] = {
        "pairs": PairSelection(), "teacher": TeacherSpec(version="fit"), "labeler": "nn", "store": store.uri,
    } | {k: v for k, v in recorded.items() if k in JobSpec.model_fields}  # fmt: skip
    if root is not None:
        from service.cli_train import _archive_root

        fields["archive_root"] = _archive_root(root)
    elif "archive_root" not in fields:
        bad_input(f"store {store.uri}: its manifest names no archive root; give --root")
    if dataset is not None:
        fields["dataset"] = dataset
    if segmenter is not None:
        fields["segmenter"] = SegmenterSpec(
            name=segmenter, checkpoint=str(checkpoint.resolve()) if checkpoint else None
        )
    if cache_root is not None:
        fields["cache"] = cache_root
    if not spd:  # no F_sem needed: the labeler field must not ask for one either
        fields |= {"segmenter": None, "cache": None, "labeler": "nn", "labeler_options": {}}
    try:
        return JobSpec.model_validate(fields)
    except ValidationError as error:
        bad_input(f"store {store.uri}: the labeling job in its manifest does not validate here: {error}")


def _open_archive(spec: JobSpec) -> Archive:
    from pipeline.archives import ArchiveError, open_archive

    try:
        return open_archive(spec.dataset, spec.archive_root)
    except (ArchiveError, ValueError, OSError) as error:
        bad_input(f"archive {spec.archive_root}: {error} (give --root where the store's scans are)")


def _spd_inputs(spec: JobSpec, voxel_size: float, device: str) -> tuple[Segmenter | None, ScanCache | None]:
    """The segmenter and scan cache SPD reads F_sem from (None, None without a segmenter)."""
    from pipeline.segmentation.base import SegmenterError, make_segmenter
    from workers.actors import job_cache

    if spec.segmenter is None:
        return None, None
    try:
        semantics = make_segmenter(spec.segmenter.name, spec.segmenter.checkpoint, device)
    except (SegmenterError, ValueError, OSError) as error:
        bad_input(f"segmenter {spec.segmenter.name} ({spec.segmenter.checkpoint}): {error}")
    return semantics, job_cache(spec, semantics, voxel_size)
