"""The ``caesar`` command line: one Typer app, heavy imports inside the commands."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from service.cli_cache import cache_app
from service.cli_common import open_archive_option, select_sequences
from service.cli_demo import register as register_demo_command
from service.cli_fit import register as register_fit_command
from service.cli_label_pair import register as register_label_pair_command
from service.cli_seg import seg_app
from service.cli_service import register as register_service_commands
from service.cli_train import register as register_train_command

if TYPE_CHECKING:
    from pipeline.synth.archive import SynthConfig

# rich_markup_mode=None: help texts print literally (rich would turn "00:train:300" into an emoji shortcode)
app = typer.Typer(
    name="caesar",
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode=None,
    help="CAESAR pseudo-label service",
)
app.add_typer(seg_app, name="seg", help="the frozen segmentation model: train and evaluate")
app.add_typer(cache_app, name="cache", help="the scan cache: build it for an archive, its statistics")
register_service_commands(app)  # serve, label, jobs, store
register_train_command(app)  # train: the unsupervised loop
register_fit_command(app)  # fit: a student from a label store
register_demo_command(app)  # demo: the whole product on the embedded default
register_label_pair_command(app)  # label-pair: one pair, the stage table


class Dataset(str, Enum):
    kitti = "kitti"
    nuscenes = "nuscenes"
    folder = "folder"


class Protocol(str, Enum):
    eval = "eval"
    train = "train"


DatasetOpt = Annotated[Dataset, typer.Option(help="archive layout")]
RootOpt = Annotated[Path, typer.Option(exists=True, file_okay=False, help="archive root folder")]
SequencesOpt = Annotated[
    str | None, typer.Option(help="comma-separated sequences (KITTI numbers or nuScenes scene names)")
]
SplitOpt = Annotated[
    str | None,
    typer.Option(help="split used when --sequences is not given: train, val or test (default: test; folder: all)"),
]
SeedOpt = Annotated[int, typer.Option(help="random seed (pairs and estimator)")]


@app.command()
def pairs(
    dataset: DatasetOpt = Dataset.kitti,
    root: RootOpt = Path("."),
    out: Annotated[Path, typer.Option(help="CSV file to write")] = Path("pairs.csv"),
    sequences: SequencesOpt = None,
    split: SplitOpt = None,
    protocol: Annotated[Protocol, typer.Option(help="eval: distance bins; train: intervals 1..I_max")] = Protocol.eval,
    i_max: Annotated[int, typer.Option(min=1, help="largest frame interval of training pairs")] = 1,
    overlap: Annotated[bool, typer.Option(help="also estimate each pair's overlap (reads both scans)")] = False,
    seed: SeedOpt = 0,
) -> None:
    """Write scan pairs with their ground-truth relative pose T_target_source, distance and overlap."""
    from dataclasses import replace

    from tqdm import tqdm

    from pipeline.geometry import overlap_ratio
    from pipeline.pairs import pairs_of_archive, write_pairs_csv

    archive = open_archive_option(dataset.value, root)
    found = pairs_of_archive(archive, select_sequences(archive, sequences, split, "test"), protocol.value, seed, i_max)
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
    typer.echo(f"wrote {len(found)} pairs to {out}")


@app.command("eval")
def evaluate(
    dataset: DatasetOpt = Dataset.kitti,
    root: RootOpt = Path("."),
    out: Annotated[Path, typer.Option(help="JSON report to write")] = Path("report.json"),
    sequences: SequencesOpt = None,
    split: SplitOpt = None,
    pairs_file: Annotated[
        Path | None, typer.Option("--pairs", exists=True, dir_okay=False, help="CSV with sequence,source,target")
    ] = None,
    features: Annotated[str, typer.Option(help="fpfh, or the path of an FCGF checkpoint")] = "fpfh",
    voxel: Annotated[float, typer.Option(min=0.01, help="voxel size (m) of the features")] = 0.3,
    estimator: Annotated[str, typer.Option(help="estimator: ransac, sc2")] = "ransac",
    max_iterations: Annotated[int, typer.Option(min=1, help="RANSAC iterations at most")] = 4_000_000,
    max_pairs_per_bin: Annotated[int | None, typer.Option(min=1, help="evenly subsample each bin (quick runs)")] = None,
    device: Annotated[str, typer.Option(help="torch device of learned features (cpu, cuda, cuda:1)")] = "cpu",
    seed: SeedOpt = 0,
) -> None:
    """Register pairs and write a JSON report with RR per distance bin and mRR."""
    from pydantic import ValidationError

    from pipeline.evaluate import EvalConfig, format_recall_table, run_evaluation, write_report
    from pipeline.pairs import attach_ground_truth, pairs_of_archive, read_pairs_csv
    from pipeline.registration import ESTIMATORS, FpfhConfig, RansacConfig, make_features

    _known(estimator, ESTIMATORS, "--estimator")
    try:
        config = EvalConfig(
            features=features,
            estimator=estimator,
            fpfh=FpfhConfig(voxel_m=voxel, normal_radius_m=3 * voxel, feature_radius_m=5 * voxel),
            ransac=RansacConfig(max_iterations=max_iterations),
            max_pairs_per_bin=max_pairs_per_bin,
            device=device,
            seed=seed,
        )
        extractor = make_features(config.features, config.fpfh, config.device)
    except ValidationError as error:
        raise typer.BadParameter(str(error)) from None
    except ValueError as error:
        raise typer.BadParameter(str(error), param_hint="--features") from None
    archive = open_archive_option(dataset.value, root)
    if pairs_file is not None:
        try:
            chosen = attach_ground_truth(archive, read_pairs_csv(pairs_file))
        except ValueError as error:
            raise typer.BadParameter(str(error), param_hint="--pairs") from None
    else:
        chosen = pairs_of_archive(archive, select_sequences(archive, sequences, split, "test"), "eval", seed)
    report = run_evaluation(archive, chosen, config, extractor=extractor)
    write_report(report, out)
    typer.echo(format_recall_table(report.summary, f"{features} + {estimator} on {root}"))
    if report.n_errors:
        typer.echo(f"{report.n_errors} pair(s) could not be read; see 'error' in {out}")
    typer.echo(f"report: {out}")


def _known(name: str, registry: dict, option: str) -> None:
    if name not in registry:
        raise typer.BadParameter(f"unknown {name!r}; valid: {', '.join(sorted(registry))}", param_hint=option)


@app.command()
def synth(
    out: Annotated[Path, typer.Option(help="folder to write kitti/ and nuscenes/ into")] = Path("data/synth"),
    sequences: Annotated[
        str, typer.Option(help="NAME:SPLIT:FRAMES list (10 Hz frames), e.g. 00:train:300,06:val:150,08:test:300")
    ] = "00:train:300,06:val:150,08:test:300",
    layouts: Annotated[str, typer.Option(help="comma-separated: kitti, nuscenes")] = "kitti,nuscenes",
    seed: Annotated[int, typer.Option(help="seed of the synthetic world (scenes, trajectories, sensor noise)")] = 0,
) -> None:
    """Generate the synthetic LiDAR archive (KITTI and nuScenes layouts, SemanticKITTI labels)."""
    from pydantic import ValidationError

    from pipeline.synth.archive import SynthConfig, parse_sequences

    try:
        config = SynthConfig(
            seed=seed, sequences=parse_sequences(sequences), layouts=tuple(s.strip() for s in layouts.split(","))
        )
    except (ValueError, ValidationError) as error:
        raise typer.BadParameter(str(error)) from None
    _synthesize(out, config)


def _synthesize(out: Path, config: SynthConfig) -> None:
    from tqdm import tqdm

    from pipeline.synth.archive import synthesize

    with tqdm(total=config.n_scans(), desc="simulating", unit="scan") as bar:
        reports = synthesize(out, config, on_scan=lambda: bar.update())
    for r in reports:
        typer.echo(f"{r.layout:>9}: {r.scans} {r.lidar} scans in {r.seconds:.1f} s ({r.scans_per_s:.1f} scans/s)")
    typer.echo(f"archive: {out}")


@app.command("train-supervised")
def train_supervised(
    dataset: DatasetOpt = Dataset.kitti,
    root: RootOpt = Path("."),
    out: Annotated[Path, typer.Option(help="run folder: checkpoints, metrics.csv, tensorboard/")] = Path(
        "runs/fcgf_supervised"
    ),
    epochs: Annotated[int, typer.Option(min=1)] = 10,
    small: Annotated[bool, typer.Option(help="a narrow FCGF (16/32/64/96) for CPU runs and the demo")] = False,
    progressive: Annotated[bool, typer.Option(help="FCGF+C: I_max grows from 1 to --i-end over the epochs")] = False,
    i_end: Annotated[int, typer.Option(min=1, help="largest frame interval of training pairs")] = 11,
    batch_size: Annotated[int, typer.Option(min=1)] = 2,
    lr: Annotated[float, typer.Option(min=0.0)] = 0.1,
    max_pairs_per_epoch: Annotated[int | None, typer.Option(min=1, help="cap the pairs of an epoch")] = None,
    val_pairs_per_bin: Annotated[int, typer.Option(min=1, help="validation pairs per distance bin")] = 4,
    max_yaw_deg: Annotated[
        float | None, typer.Option(min=0.0, help="random yaw of the source (default: FCGF's KITTI loader, 0.4)")
    ] = None,
    device: Annotated[str, typer.Option(help="torch device (cpu, cuda, cuda:1)")] = "cpu",
    seed: SeedOpt = 0,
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
        raise typer.BadParameter(str(error)) from None
    archive = open_archive_option(dataset.value, root)
    try:
        trainer = SupervisedTrainer(archive, out, config, device)
    except ValueError as error:
        raise typer.BadParameter(str(error), param_hint="--out") from None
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
