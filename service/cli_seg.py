"""``caesar seg``: train the built-in segmenter F_sem and score any segmenter (per-class IoU, mIoU)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from service.cli_common import DatasetOpt, DeviceOpt, SequencesOpt, bad_input, open_archive_option, select_sequences

if TYPE_CHECKING:
    from collections.abc import Iterator

    from pipeline.archives.base import Archive
    from pipeline.segmentation.metrics import ScanScore, SegmentationScores
    from schemas.scan import Scan

seg_app = typer.Typer(
    name="seg",
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode=None,
    help="the frozen segmentation model F_sem: train, evaluate",
)

MaxScansOpt = Annotated[int | None, typer.Option(min=1, help="use this many scans, evenly spaced (quick runs)")]
ThreadsOpt = Annotated[int | None, typer.Option(min=1, help="torch CPU threads (default: torch's choice)")]


@seg_app.command()
def train(
    archive: Annotated[Path, typer.Option(exists=True, file_okay=False, help="labelled archive root")],
    out: Annotated[Path, typer.Option(help="checkpoint to write; resumed when it exists")],
    dataset: DatasetOpt = "kitti",
    sequences: SequencesOpt = None,
    split: Annotated[str | None, typer.Option(help="split used when --sequences is not given (default: train)")] = None,
    max_scans: MaxScansOpt = None,
    epochs: Annotated[int, typer.Option(min=1, help="total epochs (a resumed run continues up to this)")] = 5,
    batch_size: Annotated[int, typer.Option(min=1, help="scans per step")] = 2,
    lr: Annotated[float, typer.Option(help="Adam learning rate of epoch 1")] = 0.01,
    lr_decay: Annotated[float, typer.Option(help="learning-rate factor per epoch")] = 0.7,
    class_weighting: Annotated[str, typer.Option(help="none or inverse_sqrt")] = "inverse_sqrt",
    augment: Annotated[bool, typer.Option(help="random yaw, mirror and scale per scan")] = True,
    voxel_size: Annotated[float, typer.Option(help="voxel edge (m)")] = 0.2,
    input_features: Annotated[str, typer.Option(help="comma-separated: intensity, height")] = "intensity,height",
    encoder_channels: Annotated[str, typer.Option(help="4 widths at strides 1, 2, 4, 8")] = "16,32,64,96",
    decoder_channels: Annotated[str, typer.Option(help="3 widths at strides 1, 2, 4")] = "32,32,64",
    log: Annotated[Path | None, typer.Option(help="per-epoch CSV (default: --out with .csv)")] = None,
    seed: Annotated[int, typer.Option(help="initialisation, order and augmentation seed")] = 0,
    device: DeviceOpt = "cpu",
    threads: ThreadsOpt = None,
) -> None:
    """Train the built-in sparse-conv UNet on labelled scans; one checkpoint and one CSV row per epoch."""
    from pydantic import ValidationError

    from pipeline.segmentation.unet import EpochLog, TrainConfig, UNetConfig, scan_keys, train_unet

    _set_threads(threads)
    try:
        config = UNetConfig(
            voxel_size=voxel_size,
            input_features=_names(input_features),
            encoder_channels=_ints(encoder_channels, "--encoder-channels"),
            decoder_channels=_ints(decoder_channels, "--decoder-channels"),
        )
        train_config = TrainConfig(
            epochs=epochs,
            batch_size=batch_size,
            learning_rate=lr,
            lr_decay=lr_decay,
            class_weighting=class_weighting,
            augment=augment,
            seed=seed,
        )
    except ValidationError as error:
        bad_input(error)
    source = open_archive_option(dataset, archive)
    keys = scan_keys(source, select_sequences(source, sequences, split, "train"), max_scans)
    typer.echo(f"training on {len(keys)} scans of {archive}; checkpoint {out}")

    def report(entry: EpochLog) -> None:
        typer.echo(
            f"epoch {entry.epoch:3d}  loss {entry.loss:.4f}  voxel accuracy {100 * entry.voxel_accuracy:5.1f} %  "
            f"lr {entry.learning_rate:.2e}  {entry.seconds:.0f} s"
        )

    try:
        logs = train_unet(source, keys, config, train_config, out, log, device, on_epoch=report)
    except ValueError as error:
        bad_input(error)
    if not logs:
        typer.echo(f"{out} already has {epochs} epochs; nothing to do (raise --epochs to continue)")


@seg_app.command("eval")
def evaluate(
    checkpoint: Annotated[Path | None, typer.Option(help="weights (unet, plugins) or predictions folder")] = None,
    segmenter: Annotated[str, typer.Option(help="unet, oracle, precomputed or an installed plugin")] = "unet",
    option: Annotated[list[str] | None, typer.Option(help="segmenter option KEY=VALUE (repeatable)")] = None,
    dataset: DatasetOpt = "kitti",
    root: Annotated[Path | None, typer.Option(exists=True, file_okay=False, help="labelled archive root")] = None,
    sequences: SequencesOpt = None,
    split: Annotated[str | None, typer.Option(help="split used when --sequences is not given (default: test)")] = None,
    max_scans: MaxScansOpt = None,
    scan: Annotated[Path | None, typer.Option(exists=True, dir_okay=False, help="one KITTI .bin scan")] = None,
    labels: Annotated[Path | None, typer.Option(exists=True, dir_okay=False, help="its SemanticKITTI .label")] = None,
    out: Annotated[Path, typer.Option(help="JSON report to write")] = Path("seg_report.json"),
    device: DeviceOpt = "cpu",
    threads: ThreadsOpt = None,
) -> None:
    """Per-class IoU and mIoU (classes present in the ground truth) on an archive's scans or one labelled scan."""
    from pipeline.segmentation import SegmenterError, make_segmenter
    from pipeline.segmentation.metrics import evaluate_segmenter, format_iou_table

    _set_threads(threads)
    scans: Iterator[Scan]
    if (root is None) == (scan is None):
        bad_input("give either --root (an archive) or --scan with --labels (one scan)")
    try:
        model = make_segmenter(segmenter, checkpoint, device, **_options(option or []))
    except SegmenterError as error:
        bad_input(error, "--segmenter/--checkpoint/--option")
    if scan is not None:
        source, scans = f"{scan}", iter([_read_scan(scan, labels)])
    elif root is not None:
        archive = open_archive_option(dataset, root)
        keys = _archive_keys(archive, select_sequences(archive, sequences, split, "test"), max_scans)
        source, scans = f"{root} ({len(keys)} scans)", (archive.load(*key) for key in keys)
    try:
        scores, per_scan = evaluate_segmenter(model, scans)
    except (SegmenterError, ValueError) as error:
        bad_input(error)
    typer.echo(format_iou_table(scores, f"{segmenter} on {source}"))
    out.write_text(json.dumps(_report(segmenter, checkpoint, source, scores, per_scan), indent=2))
    typer.echo(f"report: {out}")


def _set_threads(threads: int | None) -> None:
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


def _names(text: str) -> tuple[Any, ...]:
    return tuple(s.strip() for s in text.split(",") if s.strip())


def _ints(text: str, option: str) -> Any:
    try:
        return tuple(int(s) for s in _names(text))
    except ValueError:
        bad_input(f"expected comma-separated integers, got {text!r}", option)


def _options(items: list[str]) -> dict[str, Any]:
    """KEY=VALUE pairs; a value that parses as JSON (16, 0.5, true) is that value, anything else a string."""
    options: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            bad_input(f"expected KEY=VALUE, got {item!r}", "--option")
        try:
            options[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            options[key.strip()] = value
    return options


def _archive_keys(archive: Archive, sequences: list[str], max_scans: int | None) -> list[tuple[str, int]]:
    from pipeline.archives import ArchiveError
    from pipeline.segmentation.unet import scan_keys

    try:
        return scan_keys(archive, sequences, max_scans)
    except (ArchiveError, ValueError) as error:
        bad_input(error, "--sequences")


def _read_scan(scan: Path, labels: Path | None) -> Scan:
    """A KITTI ``.bin`` (float32 x4) with its SemanticKITTI ``.label``; sequence = folder name, frame = file stem."""
    from pipeline.archives import ArchiveError
    from pipeline.archives.formats import bin_from_bytes, build_scan, read_bytes, read_label
    from schemas.semantics import raw_to_train

    if labels is None:
        bad_input("--scan needs --labels (the ground truth to score against)", "--labels")
    try:
        data = read_bytes(scan)
        cloud = bin_from_bytes(data, 4, scan)  # (N, 4) x, y, z, reflectance
        train_ids = raw_to_train(read_label(labels, len(cloud)))
    except ArchiveError as error:
        bad_input(error, "--scan/--labels")
    frame = int(scan.stem) if scan.stem.isdigit() else 0
    return build_scan(scan.parent.name, frame, data, scan, cloud[:, :3], cloud[:, 3], None, train_ids)


def _report(
    segmenter: str, checkpoint: Path | None, source: str, scores: SegmentationScores, per_scan: list[ScanScore]
) -> dict[str, Any]:
    return {
        "segmenter": segmenter,
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "source": source,
        "num_scans": len(per_scan),
        **scores.to_dict(),
        "per_scan": [{"scan_id": s.scan_id, "miou": s.miou, "accuracy": s.accuracy} for s in per_scan],
    }
