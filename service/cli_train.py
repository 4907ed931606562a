"""``caesar train``: the unsupervised teacher-student loop, then the final student's evaluation and plots."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from service.cli_common import (
    EXIT_FAILED_ROWS,
    DatasetOpt,
    DeviceOpt,
    LabelerOpt,
    SeedOpt,
    SegmenterOpt,
    SmallOpt,
    bad_input,
    folder_reader_options,
    open_archive_option,
    parse_options,
)

if TYPE_CHECKING:
    from pipeline.student.loop import EpochRecord, LoopConfig, UnsupervisedLoop
    from pipeline.student.trainer import StudentConfig
    from schemas.jobs import JobSpec


def register(app: typer.Typer) -> None:
    app.command("train")(folder_reader_options(train))


def train(
    root: Annotated[str, typer.Option(help="archive root (train and val splits): a folder or s3://bucket/prefix")],
    out: Annotated[Path, typer.Option(help="run folder: store/, teachers/, checkpoints/, epochs.csv, plots")] = Path(
        "runs/caesar"
    ),
    dataset: DatasetOpt = "kitti",
    epochs: Annotated[int, typer.Option(min=1, help="teacher-student epochs (label, train, update the teacher)")] = 4,
    i_end: Annotated[int, typer.Option(min=1, help="I_max at the last epoch (progressive training)")] = 11,
    labeler: LabelerOpt = "caesar",
    labeler_option: Annotated[
        list[str] | None, typer.Option(help="labeler config field, KEY=VALUE (dots nest), repeatable")
    ] = None,
    segmenter: SegmenterOpt = "unet",
    segmenter_checkpoint: Annotated[Path | None, typer.Option(help="F_sem checkpoint (unet: caesar seg train)")] = None,
    cache_root: Annotated[
        Path | None, typer.Option(help="scan cache of F_sem and saliency, shared by labeling and SPD (OUT/cache)")
    ] = None,
    small: SmallOpt = False,
    shard_size: Annotated[
        int,
        typer.Option(
            min=1, help="pairs per labeling shard: one Ray task and one SATR batch (more pairs, fewer EM passes each)"
        ),
    ] = 8,
    workers: Annotated[int | None, typer.Option(min=1, help="labeler actors (default: one per CPU)")] = None,
    max_pairs_per_epoch: Annotated[int | None, typer.Option(min=1, help="cap the labeled pairs of an epoch")] = None,
    ray_address: Annotated[str, typer.Option(help="'local' (a private Ray) or a cluster address")] = "local",
    url: Annotated[str | None, typer.Option(help="submit labeling jobs to this running service instead")] = None,
    token: Annotated[str | None, typer.Option(envvar="CAESAR_TOKEN", help="the service's bearer token")] = None,
    eval_pairs_per_bin: Annotated[int, typer.Option(min=1, help="test pairs per bin for the final evaluation")] = 5,
    max_iterations: Annotated[int, typer.Option(min=1, help="RANSAC iterations of the final evaluation")] = 1_000_000,
    eval_sampler: Annotated[
        str, typer.Option(help="test pairs of the final evaluation: eyoc (EYOC's, the protocol) or dense")
    ] = "eyoc",
    ransac_confidence: Annotated[
        float,
        typer.Option(min=0.0, max=1.0, help="RANSAC's early-stop confidence in the final evaluation (1.0: none)"),
    ] = 1.0,
    device: DeviceOpt = "cpu",
    min_confidence: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="the trainer skips pairs whose label confidence is below this")
    ] = 0.0,
    spd: Annotated[bool, typer.Option(help="the student's SPD distillation (after the first stage)")] = True,
    passes: Annotated[int, typer.Option(min=1, help="student passes over each labeled epoch (1: the paper's)")] = 1,
    max_yaw_deg: Annotated[
        float, typer.Option(min=0.0, max=180.0, help="the student's random source yaw (EYOC: 180; FCGF's KITTI: 0.4)")
    ] = 180.0,
    overlap: Annotated[
        bool, typer.Option(help="label epoch e+1 with epoch e's teacher while the student trains epoch e")
    ] = False,
    seed: SeedOpt = 0,
    ema_decay: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="the teacher's EMA decay, once per epoch (EYOC's scripts: 0.2)")
    ] = 0.2,
    processes: Annotated[int, typer.Option(min=1, help="data-parallel student ranks on this machine")] = 1,
    train_workers: Annotated[
        int | None, typer.Option(min=1, help="data-parallel student ranks as actors on the Ray of --ray-address")
    ] = None,
    gpus_per_worker: Annotated[float, typer.Option(min=0.0, help="GPUs per Ray student rank")] = 0.0,
    folder: dict[str, Any] | None = None,
) -> None:
    """Train a student FCGF without poses: teacher labels -> store -> student -> EMA teacher, epoch by epoch.

    Exit codes: 0 every labeled pair ok, 3 the loop finished with failed labels, 1 a labeling job failed, 2 bad input.
    """
    from pydantic import ValidationError

    from pipeline.pairs import EVAL_SAMPLERS
    from pipeline.student.loop import LoopConfig
    from schemas.jobs import ArchiveOptions, JobSpec, PairSelection, SegmenterSpec, TeacherSpec

    if eval_sampler not in EVAL_SAMPLERS:
        valid = ", ".join(EVAL_SAMPLERS)
        bad_input(f"unknown {eval_sampler!r}; valid: {valid}", "--eval-sampler")
    try:
        config = LoopConfig(
            epochs=epochs,
            i_end=i_end,
            student=student_recipe(small, spd, max_yaw_deg, seed, min_confidence),
            run_name=f"{out.name}-{labeler}",
            passes=passes,
            overlap=overlap,
            ema_decay=ema_decay,
        )
        spec = JobSpec(
            dataset=dataset,
            archive_root=_archive_root(root),
            archive_options=ArchiveOptions.model_validate(folder or {}),
            pairs=PairSelection(protocol="train", split="train", max_pairs=max_pairs_per_epoch),
            teacher=TeacherSpec(version="set-per-epoch"),
            segmenter=SegmenterSpec(
                name=segmenter, checkpoint=str(segmenter_checkpoint.resolve()) if segmenter_checkpoint else None
            ),
            labeler=labeler,
            labeler_options=parse_options(labeler_option, "--labeler-option"),
            store=str((out / "store").resolve()),
            cache=str((cache_root or out / "cache").resolve()),
            shard_size=shard_size,
            device=device,
        )
    except ValidationError as error:
        bad_input(error)
    protocol = EvalProtocol(eval_sampler, max_iterations, ransac_confidence)
    run = TrainingRun(
        spec, out, config, device, url, token, workers, ray_address, processes, train_workers, gpus_per_worker
    )
    records = run_training(run)
    evaluate_run(spec, out, records, eval_pairs_per_bin, protocol, device, seed)
    failed = failed_rows_line(records, spec.store)
    if failed:
        typer.echo(failed)
        raise typer.Exit(EXIT_FAILED_ROWS)


def student_recipe(
    small: bool, spd: bool, max_yaw_deg: float, seed: int, min_confidence: float, **fields: Any
) -> StudentConfig:
    """The student's config from the recipe options ``caesar train`` and ``caesar fit`` share (plus ``fields``)."""
    from pipeline.fcgf import SMALL_FCGF, FCGFConfig
    from pipeline.student.spd import SpdConfig
    from pipeline.student.trainer import StudentConfig
    from pipeline.supervised import AugmentConfig

    return StudentConfig(
        fcgf=SMALL_FCGF if small else FCGFConfig(),
        spd=SpdConfig(enabled=spd),
        augment=AugmentConfig(max_yaw_deg=max_yaw_deg),
        seed=seed,
        min_confidence=min_confidence,
        **fields,
    )


def failed_rows_line(records: list[EpochRecord], store: str) -> str | None:
    """The loop's failed labels in one line (exit code 3 follows), or None when every labeled pair was ok."""
    failed = {r.epoch: r.pairs - r.pairs_ok for r in records if r.pairs_ok < r.pairs}
    if not failed:
        return None
    epochs = ", ".join(f"epoch {epoch}: {count}" for epoch, count in failed.items())
    first = next(iter(failed))
    return (
        f"{sum(failed.values())} of {sum(r.pairs for r in records)} labeled pairs failed ({epochs}); "
        f"their reasons: caesar store stats {store} --epoch {first}"
    )


@dataclass(frozen=True)
class TrainingRun:
    """One ``caesar train`` run: the labeling job, the run folder, the loop's recipe, where labels and the student's
    ranks come from."""

    spec: JobSpec
    out: Path
    config: LoopConfig
    device: str = "cpu"
    url: str | None = None  # label through this running service instead of in-process
    token: str | None = None
    workers: int | None = None  # labeler actors (default: one per CPU)
    ray_address: str = "local"
    processes: int = 1  # data-parallel student ranks on this machine
    train_workers: int | None = None  # data-parallel student ranks as Ray actors
    gpus_per_worker: float = 0.0


def run_training(run: TrainingRun, elapsed: Callable[[], str] | None = None) -> list[EpochRecord]:
    """The loop with labeling in-process (local Ray / a cluster) or through a running service; ``elapsed``
    prefixes each epoch's line (the demo's clock)."""
    from pipeline.labeler.base import LabelerOptionsError, labeler_config
    from pipeline.segmentation.base import SegmenterError, make_segmenter
    from pipeline.student.loop import UnsupervisedLoop
    from workers.ranks import RankSetup, start_ranks

    spec, out, config, device = run.spec, run.out, run.config, run.device
    try:
        labeler_config(spec.labeler, spec.labeler_options)
    except LabelerOptionsError as error:
        bad_input(error, "--labeler/--labeler-option")
    archive = open_archive_option(spec.dataset, spec.archive_root, spec.archive_options.given())
    semantics = None
    if spec.segmenter is not None:
        try:
            semantics = make_segmenter(spec.segmenter.name, spec.segmenter.checkpoint, device)
        except (SegmenterError, ValueError, OSError) as error:
            bad_input(error, "--segmenter/--segmenter-checkpoint")
    if run.url is not None:
        from service.client import service_labeling

        label_epoch = service_labeling(spec, run.url, run.token)
    else:
        from workers.training import in_process_labeling

        label_epoch = in_process_labeling(spec, num_workers=run.workers)
    if run.url is None or run.train_workers is not None:
        from workers.cluster import connect

        connect(run.ray_address)
    cache = None
    if semantics is not None and spec.cache is not None:
        from workers.actors import job_cache

        cache = job_cache(spec, semantics, config.student.fcgf.voxel_size)  # the entries the labeling jobs write
    setup = RankSetup(spec, str(out.resolve()), config.student, device)
    ranks = start_ranks(setup, run.processes, run.train_workers, run.gpus_per_worker)
    try:
        loop = UnsupervisedLoop(archive, out, config, label_epoch, semantics, device, cache=cache, ranks=ranks)
        return _run_loop(loop, config, elapsed)
    finally:
        if ranks is not None:
            ranks.close()


def _run_loop(loop: UnsupervisedLoop, config: LoopConfig, elapsed: Callable[[], str] | None) -> list[EpochRecord]:
    """The loop with one line per epoch."""
    out = loop.out
    if loop.next_epoch:
        typer.echo(f"resuming {out} at epoch {loop.next_epoch}")

    def show(r: EpochRecord) -> None:
        ar = f"AR {r.ar_before:.2f} -> {r.ar_after:.2f}" if math.isfinite(r.ar_before) else "AR n/a (no DCRM)"
        spd = f"L_SPD {r.loss_spd:.3f}" if math.isfinite(r.loss_spd) else "L_SPD n/a (no SPD in this stage)"
        typer.echo(
            (f"[{elapsed()}] " if elapsed else "")
            + f"epoch {r.epoch}: I_max {r.i_max}, {r.pairs_ok}/{r.pairs} pairs labeled, tIR {100 * r.tir:.1f} %, "
            f"{ar}, L_reg {r.loss_reg:.3f}, {spd}, "
            f"val rho1/rho5 {r.val_rho1:.3f}/{r.val_rho5:.3f}, labeling {r.label_seconds:.0f} s, "
            f"training {r.train_seconds:.0f} s, epoch {r.wall_seconds:.0f} s, teacher {r.teacher_update} "
            f"(moved {r.teacher_step:.3f}, {r.teacher_distance:.3f} from the student)"
            + (
                f", {r.below_confidence} pairs below confidence {config.student.min_confidence} skipped"
                if config.student.min_confidence > 0
                else ""
            )
        )

    return loop.run(on_epoch=show)


def dcrm_candidates(spec: JobSpec) -> int:
    """K of the labeler's DCRM (the largest rank AR can take); the default config's for labelers without one."""
    from pipeline.labeler.base import labeler_config
    from pipeline.labeler.dcrm import DcrmConfig

    dcrm = getattr(labeler_config(spec.labeler, spec.labeler_options), "dcrm", DcrmConfig())
    return int(dcrm.k_candidates)


@dataclass(frozen=True)
class EvalProtocol:
    """How the loop's final evaluation chooses its test pairs and stops RANSAC."""

    sampler: str  # pipeline.pairs.EVAL_SAMPLERS
    max_iterations: int
    confidence: float  # 1.0: every iteration (EYOC's)


def evaluate_run(
    spec: JobSpec,
    out: Path,
    records: list[EpochRecord],
    pairs_per_bin: int,
    protocol: EvalProtocol,
    device: str,
    seed: int,
    baselines: dict[str, str] | None = None,
) -> None:
    """Table 1 for the best student (chosen on the validation split) on the test split, and the PNG plots."""
    from pipeline.archives import open_archive
    from pipeline.evaluate import EvalConfig, format_recall_table, protocol_line, run_evaluation, write_report
    from pipeline.metrics import RecallSummary
    from pipeline.pairs import pairs_of_archive
    from pipeline.registration import RansacConfig
    from pipeline.student.plots import (
        plot_average_rank,
        plot_inlier_ratio,
        plot_recall_bars,
        plot_validation_recall,
    )

    typer.echo(format_epoch_table(records))
    archive = open_archive(spec.dataset, spec.archive_root, **spec.archive_options.given())
    test = pairs_of_archive(archive, archive.sequences("test"), "eval", seed=seed, sampler=protocol.sampler)
    best = out / "checkpoints" / "best.pt"
    summaries: dict[str, RecallSummary] = {}
    for name, features in {"student": str(best), **(baselines or {})}.items():
        config = EvalConfig(
            sampler=protocol.sampler,
            features=features,
            ransac=RansacConfig(max_iterations=protocol.max_iterations, confidence=protocol.confidence),
            max_pairs_per_bin=pairs_per_bin,
            device=device,
            seed=seed,
        )
        report = run_evaluation(archive, test, config)
        write_report(report, out / f"report_{name.replace(' ', '_')}.json")
        summaries[name] = report.summary
        title = f"\n{name} ({features}) + RANSAC on the test split, {protocol_line(config)}"
        typer.echo(format_recall_table(report.summary, title))
    plot_recall_bars(summaries, out / "rr_per_bin.png")
    plot_average_rank(records, out / "average_rank.png", dcrm_candidates(spec))
    plot_inlier_ratio(records, out / "label_inlier_ratio.png")
    plot_validation_recall(records, out / "validation_recall.png")
    typer.echo(f"\nrun folder: {out}\n  store: {spec.store}\n  checkpoints: {out / 'checkpoints'}")
    typer.echo(
        f"  plots: {out}/rr_per_bin.png, average_rank.png, label_inlier_ratio.png, validation_recall.png\n"
        f"  epochs: {out}/epochs.csv"
    )


def format_epoch_table(records: list[EpochRecord]) -> str:
    """The loop's trend, one line per epoch: the labels' tIR and AR, the student's validation rho_1 / rho_5."""

    def cell(value: float, scale: float = 1.0, digits: int = 2) -> str:
        return f"{scale * value:.{digits}f}" if math.isfinite(value) else "-"

    lines = ["\nepoch  I_max  tIR %  AR before -> after  val rho_1 %  val rho_5 %  (best.pt: the highest rho_5)"]
    for r in records:
        lines.append(
            f"{r.epoch:5d}  {r.i_max:5d}  {cell(r.tir, 100, 1):>5}  {cell(r.ar_before):>9} -> {cell(r.ar_after):<5}"
            f"  {cell(r.val_rho1, 100, 1):>11}  {cell(r.val_rho5, 100, 1):>11}"
        )
    return "\n".join(lines)


def _archive_root(root: str) -> str:
    """A bucket URI as given, or an existing folder made absolute; a usage error naming --root otherwise."""
    from pipeline import objstore

    if objstore.is_remote(root):
        return root
    if not Path(root).is_dir():
        bad_input(f"{root}: no such folder", "--root")
    return str(Path(root).resolve())
