"""The ``caesar`` command line: one Typer app, heavy imports inside the commands."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer

from service.cli_cache import cache_app
from service.cli_common import (
    EXIT_FAILED_ROWS,
    CaesarGroup,
    DatasetOpt,
    DeviceOpt,
    SeedOpt,
    SequencesOpt,
    SmallOpt,
    bad_input,
    debug_option,
    folder_reader_options,
    open_archive_option,
    refused_as,
    select_sequences,
)
from service.cli_demo import register as register_demo_command
from service.cli_fit import register as register_fit_command
from service.cli_label_pair import register as register_label_pair_command
from service.cli_seg import seg_app
from service.cli_service import register as register_service_commands
from service.cli_synth import register as register_synth_command
from service.cli_train import register as register_train_command

# rich_markup_mode=None: help texts print literally (rich would turn "00:train:300" into an emoji shortcode)
app = typer.Typer(
    name="caesar",
    cls=CaesarGroup,
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode=None,
    help="CAESAR pseudo-label service. Exit codes: 0 every pair ok, 3 finished with failed rows, 1 the job "
    "failed, 2 bad input.",
)
app.callback()(debug_option)
app.add_typer(seg_app, name="seg", help="the frozen segmentation model: train and evaluate")
app.add_typer(cache_app, name="cache", help="the scan cache: build it for an archive, its statistics")
register_service_commands(app)  # serve, label, jobs, store
register_train_command(app)  # train: the unsupervised loop
register_fit_command(app)  # fit: a student from a label store
register_demo_command(app)  # demo: the whole product on the embedded default
register_label_pair_command(app)  # label-pair: one pair, the stage table
register_synth_command(app)  # synth: the synthetic archive


class Protocol(str, Enum):
    eval = "eval"
    train = "train"


class Sampler(str, Enum):
    eyoc = "eyoc"
    dense = "dense"


class PoseSource(str, Enum):
    semantickitti = "semantickitti"
    kitti = "kitti"


RootOpt = Annotated[Path, typer.Option(exists=True, file_okay=False, help="archive root folder")]
SplitOpt = Annotated[
    str | None,
    typer.Option(
        help="split used when --sequences is not given: train, val or test (default: test; folders have none)"
    ),
]
SamplerOpt = Annotated[
    Sampler,
    typer.Option(help="evaluation pairs: eyoc (EYOC's test pairs, the protocol) or dense (short archives)"),
]
PoseSourceOpt = Annotated[
    PoseSource | None,
    typer.Option(
        help="KITTI pose file where a sequence has both: semantickitti (sequences/NN/poses.txt, EYOC's; the "
        "default) or kitti (poses/NN.txt)"
    ),
]


@app.command()
@folder_reader_options
def pairs(
    dataset: DatasetOpt = "kitti",
    root: RootOpt = Path("."),
    out: Annotated[Path, typer.Option(help="CSV file to write")] = Path("pairs.csv"),
    sequences: SequencesOpt = None,
    split: SplitOpt = None,
    protocol: Annotated[Protocol, typer.Option(help="eval: distance bins; train: intervals 1..I_max")] = Protocol.eval,
    sampler: SamplerOpt = Sampler.eyoc,
    pose_source: PoseSourceOpt = None,
    i_max: Annotated[int, typer.Option(min=1, help="largest frame interval of training pairs")] = 1,
    stride: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="training pairs start every this many frames (default: EYOC's 11 on KITTI and folders, 8 on nuScenes)",
        ),
    ] = None,
    overlap: Annotated[bool, typer.Option(help="also estimate each pair's overlap (reads both scans)")] = False,
    seed: SeedOpt = 0,
    folder: dict[str, Any] | None = None,
) -> None:
    """Write scan pairs with their ground-truth relative pose T_target_source, distance and overlap."""
    from dataclasses import replace

    from tqdm import tqdm

    from pipeline.geometry import overlap_ratio
    from pipeline.pairs import pairs_of_archive, write_pairs_csv

    archive = open_archive_option(dataset, root, folder, pose_source.value if pose_source else None)
    chosen = select_sequences(archive, sequences, split, "test")
    found = pairs_of_archive(archive, chosen, protocol.value, seed, i_max, stride=stride, sampler=sampler.value)
    if not found:
        bad_input(no_pairs_found(archive, chosen, protocol.value), "--sequences/--split/--protocol")
    if overlap:
        found = [
            replace(
                p,
                overlap=overlap_ratio(
                    archive.load(p.sequence, p.source).points,
                    archive.load(p.sequence, p.target).points,
                    p.T_target_source,
                ),
            )
            if p.T_target_source is not None
            else p
            for p in tqdm(found, desc="overlap", unit="pair")
        ]
    write_pairs_csv(out, found)
    drawn = f" ({sampler.value} sampler)" if protocol is Protocol.eval else ""
    typer.echo(f"wrote {len(found)} pairs{drawn} to {out}")


def no_pairs_found(archive: Any, sequences: list[str], protocol: str) -> str:
    """What a selection without pairs searched: the sequences, their frame counts, the protocol's rule."""
    counts = ", ".join(f"{s} ({len(archive.index(s).frames)} frames)" for s in sequences)
    rule = "distance bins 5-50 m" if protocol == "eval" else "a pair every --stride frames"
    short = "; --sampler dense for drives too short for EYOC's test pairs" if protocol == "eval" else ""
    return f"no {protocol} pairs ({rule}) in {archive.root}, sequences {counts}; give --pairs CSV to list pairs{short}"


@app.command("eval")
@folder_reader_options
def evaluate(
    dataset: DatasetOpt = "kitti",
    root: RootOpt = Path("."),
    out: Annotated[Path, typer.Option(help="JSON report to write")] = Path("report.json"),
    sequences: SequencesOpt = None,
    split: SplitOpt = None,
    pairs_file: Annotated[
        Path | None,
        typer.Option(
            "--pairs", exists=True, dir_okay=False, help="CSV with sequence,source,target (frame ids) to evaluate"
        ),
    ] = None,
    sampler: SamplerOpt = Sampler.eyoc,
    pose_source: PoseSourceOpt = None,
    features: Annotated[str, typer.Option(help="fpfh, or the path of an FCGF checkpoint")] = "fpfh",
    voxel: Annotated[float, typer.Option(min=0.01, help="voxel size (m) of the features")] = 0.3,
    estimator: Annotated[str, typer.Option(help="estimator: ransac, sc2")] = "ransac",
    max_iterations: Annotated[int, typer.Option(min=1, help="RANSAC iterations (EYOC's: 4,000,000)")] = 4_000_000,
    confidence: Annotated[
        float,
        typer.Option(min=0.0, max=1.0, help="RANSAC's early-stop confidence; 1.0 (EYOC's) runs every iteration"),
    ] = 1.0,
    max_pairs_per_bin: Annotated[int | None, typer.Option(min=1, help="evenly subsample each bin (quick runs)")] = None,
    device: DeviceOpt = "cpu",
    seed: SeedOpt = 0,
    folder: dict[str, Any] | None = None,
) -> None:
    """Register pairs and write a JSON report with RR per distance bin and mRR (exit code 3: unreadable pairs)."""
    from pydantic import ValidationError

    from pipeline.evaluate import EvalConfig, format_recall_table, protocol_line, run_evaluation, write_report
    from pipeline.pairs import (
        PairSelectionError,
        attach_ground_truth,
        check_listed_pairs,
        pairs_of_archive,
        read_pairs_csv,
    )
    from pipeline.registration import ESTIMATORS, FpfhConfig, RansacConfig, make_features

    _known(estimator, ESTIMATORS, "--estimator")
    with refused_as(None, ValidationError):
        config = EvalConfig(
            sampler="list" if pairs_file is not None else sampler.value,
            features=features,
            estimator=estimator,
            fpfh=FpfhConfig(voxel_m=voxel, normal_radius_m=3 * voxel, feature_radius_m=5 * voxel),
            ransac=RansacConfig(max_iterations=max_iterations, confidence=confidence),
            max_pairs_per_bin=max_pairs_per_bin,
            device=device,
            seed=seed,
        )
    with refused_as("--features", ValueError):
        extractor = make_features(config.features, config.fpfh, config.device)
    archive = open_archive_option(dataset, root, folder, pose_source.value if pose_source else None)
    if pairs_file is not None:
        with refused_as("--pairs", PairSelectionError):
            listed = read_pairs_csv(pairs_file)
            check_listed_pairs(archive, listed, str(pairs_file))
        chosen = attach_ground_truth(archive, listed)
    else:
        searched = select_sequences(archive, sequences, split, "test")
        chosen = pairs_of_archive(archive, searched, "eval", seed, sampler=sampler.value)
        if not chosen:
            bad_input(no_pairs_found(archive, searched, "eval"), "--sequences/--split")
    report = run_evaluation(archive, chosen, config, extractor=extractor)
    write_report(report, out)
    typer.echo(format_recall_table(report.summary, f"{features} + {estimator} on {root}, {protocol_line(config)}"))
    typer.echo(f"report: {out}")
    if report.n_errors:
        typer.echo(f"{report.n_errors} pair(s) could not be read; see 'error' in {out}")
        raise typer.Exit(EXIT_FAILED_ROWS)


def _known(name: str, registry: dict, option: str) -> None:
    if name not in registry:
        bad_input(f"unknown {name!r}; valid: {', '.join(sorted(registry))}", option)


@app.command("train-supervised")
@folder_reader_options
def train_supervised(
    dataset: DatasetOpt = "kitti",
    root: RootOpt = Path("."),
    out: Annotated[Path, typer.Option(help="run folder: checkpoints, metrics.csv, tensorboard/")] = Path(
        "runs/fcgf_supervised"
    ),
    epochs: Annotated[int, typer.Option(min=1, help="training epochs (a resumed run continues up to this)")] = 10,
    small: SmallOpt = False,
    progressive: Annotated[bool, typer.Option(help="FCGF+C: I_max grows from 1 to --i-end over the epochs")] = False,
    i_end: Annotated[int, typer.Option(min=1, help="largest frame interval of training pairs")] = 11,
    batch_size: Annotated[int, typer.Option(min=1, help="pairs per training step")] = 2,
    lr: Annotated[float, typer.Option(min=0.0, help="SGD learning rate at the first epoch")] = 0.1,
    max_pairs_per_epoch: Annotated[int | None, typer.Option(min=1, help="cap the pairs of an epoch")] = None,
    val_pairs_per_bin: Annotated[int, typer.Option(min=1, help="validation pairs per distance bin")] = 4,
    max_yaw_deg: Annotated[
        float | None, typer.Option(min=0.0, help="random yaw of the source (default: FCGF's KITTI loader, 0.4)")
    ] = None,
    device: DeviceOpt = "cpu",
    seed: SeedOpt = 0,
    folder: dict[str, Any] | None = None,
) -> None:
    """Train FCGF with ground-truth poses (the supervised baseline); resumes from OUT/last.pt."""
    import yaml
    from pydantic import ValidationError

    from pipeline.fcgf import SMALL_FCGF, FCGFConfig
    from pipeline.supervised import FCGF_KITTI_AUGMENT, SupervisedConfig, SupervisedTrainer

    augment = FCGF_KITTI_AUGMENT
    if max_yaw_deg is not None:
        augment = augment.model_copy(update={"max_yaw_deg": max_yaw_deg})
    try:
        config = SupervisedConfig(
            fcgf=SMALL_FCGF if small else FCGFConfig(),
            augment=augment,
            epochs=epochs,
            progressive=progressive,
            i_end=i_end,
            batch_size=batch_size,
            lr=lr,
            max_pairs_per_epoch=max_pairs_per_epoch,
            val_pairs_per_bin=val_pairs_per_bin,
            seed=seed,
        )
    except ValidationError as error:
        bad_input(error)
    archive = open_archive_option(dataset, root, folder)
    try:
        trainer = SupervisedTrainer(archive, out, config, device)
    except ValueError as error:
        bad_input(error, "--out")
    (out / "config.yaml").write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))
    if trainer.start_epoch:
        typer.echo(f"resuming {out} at epoch {trainer.start_epoch}")
    for log in trainer.run():
        typer.echo(
            f"epoch {log.epoch:3d}  I_max {log.i_max:2d}  pairs {log.pairs:4d}  loss {log.loss:.4f}  "
            f"val rho1 {log.val_rho1:.3f} rho5 {log.val_rho5:.3f}  {log.seconds:.0f} s"
        )
    typer.echo(f"checkpoints: {out}/last.pt, {out}/epoch_*.pt; log: {out}/metrics.csv")


def main() -> None:
    app()
