"""``caesar label-pair``: run a labeler on one pair of an archive and print the stage table."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from service.cli_common import (
    EXIT_FAILED_ROWS,
    DatasetOpt,
    DeviceOpt,
    LabelerOpt,
    SegmenterOpt,
    SmallOpt,
    bad_input,
    folder_reader_options,
    open_archive_option,
    parse_options,
    refused_as,
)

if TYPE_CHECKING:
    from schemas.labels import PairLabels


def register(app: typer.Typer) -> None:
    app.command("label-pair")(folder_reader_options(label_pair))


def _scan_id(value: str, option: str) -> tuple[str, int]:
    sequence, sep, frame = value.rpartition("/")
    if not sep or not frame.isdigit():
        bad_input(f"expected SEQUENCE/FRAME (a frame id, e.g. 08/000010), got {value!r}", option)
    return sequence, int(frame)


def label_pair(
    source: Annotated[
        str, typer.Argument(help="source scan as SEQUENCE/FRAME, e.g. 08/000010 (a folder's frame id: its stem number)")
    ],
    target: Annotated[str, typer.Argument(help="target scan as SEQUENCE/FRAME")],
    root: Annotated[Path, typer.Option(exists=True, file_okay=False, help="archive root")],
    dataset: DatasetOpt = "kitti",
    labeler: LabelerOpt = "caesar",
    option: Annotated[list[str] | None, typer.Option(help="labeler config field KEY=VALUE (dots nest)")] = None,
    teacher: Annotated[Path | None, typer.Option(exists=True, help="FCGF checkpoint (default: random init)")] = None,
    small: SmallOpt = False,
    segmenter: SegmenterOpt = "unet",
    segmenter_checkpoint: Annotated[Path | None, typer.Option(help="F_sem checkpoint")] = None,
    device: DeviceOpt = "cpu",
    seed: Annotated[int, typer.Option(min=0, help="seed of the random teacher")] = 0,
    folder: dict[str, Any] | None = None,
) -> None:
    """Label one pair; with ground-truth poses it also prints the labels' inlier ratio (tIR) and AR_gt."""
    import numpy as np

    from pipeline.geometry import transform_points
    from pipeline.labeler.base import LabelerOptionsError, make_labeler
    from pipeline.labeler.confidence import confidence_line
    from pipeline.labeler.dcrm import average_rank_gt, dcrm
    from pipeline.labeler.runner import PairLabelingRunner, build_teacher
    from pipeline.metrics import pose_errors
    from pipeline.pairs import PairSelectionError, attach_ground_truth, check_listed_pairs
    from pipeline.segmentation.base import SegmenterError, make_segmenter
    from schemas.label_store import GT_INLIER_THRESHOLD_M
    from schemas.scan import ScanPair

    (seq_src, frame_src), (seq_tgt, frame_tgt) = _scan_id(source, "SOURCE"), _scan_id(target, "TARGET")
    if seq_src != seq_tgt:
        bad_input("both scans must belong to one sequence", "SOURCE/TARGET")
    archive = open_archive_option(dataset, root, folder)
    listed = [ScanPair(seq_src, frame_src, frame_tgt)]
    with refused_as("SOURCE/TARGET", PairSelectionError):
        check_listed_pairs(archive, listed, "SOURCE/TARGET")
    try:
        the_labeler = make_labeler(labeler, parse_options(option, "--option"))
    except LabelerOptionsError as error:
        bad_input(error, "--labeler/--option")
    semantics = None
    if the_labeler.needs_semantics:
        try:
            semantics = make_segmenter(segmenter, segmenter_checkpoint, device)
        except (SegmenterError, ValueError, OSError) as error:
            bad_input(error, "--segmenter/--segmenter-checkpoint")
    model = build_teacher(str(teacher) if teacher else None, seed, small, device)
    [pair] = attach_ground_truth(archive, listed)
    [row] = PairLabelingRunner(model, the_labeler, semantics, device).label(archive, [pair])
    labels = row.labels
    typer.echo(f"{pair.pair_id} with the {labeler} labeler: {labels.status} {labels.error}".rstrip())
    typer.echo(f"{'stage':<10}{'seconds':>9}")
    for stage, seconds in labels.timings:
        typer.echo(f"{stage:<10}{seconds:9.3f}")
    typer.echo(f"{'total':<10}{sum(s for _, s in labels.timings):9.3f}")
    if labels.status != "ok":
        raise typer.Exit(EXIT_FAILED_ROWS)
    typer.echo(quality_line(labels, labeler))
    typer.echo(confidence_line(labels))
    if pair.T_target_source is None:
        typer.echo("no ground truth for this pair: tIR and AR_gt need poses")
        return
    src_scan, tgt_scan = archive.load(pair.sequence, pair.source), archive.load(pair.sequence, pair.target)
    moved = transform_points(pair.T_target_source, src_scan.points[labels.source_index].astype(np.float64))
    residual = np.linalg.norm(moved - tgt_scan.points[labels.target_index], axis=1)
    tir = float((residual < GT_INLIER_THRESHOLD_M).mean())
    typer.echo(f"tIR {100 * tir:.1f} % (labels within {GT_INLIER_THRESHOLD_M} m under the ground truth)")
    if np.isfinite(labels.T_target_source).all():
        rre, rte = pose_errors(labels.T_target_source, pair.T_target_source)
        typer.echo(f"pose of the labels: RRE {rre:.2f} deg, RTE {rte:.2f} m")
    if the_labeler.needs_semantics and semantics is not None:
        from pipeline.labeler.inputs import PairInput, prepare_cloud

        clouds = [prepare_cloud(s.points, model, semantics(s), device) for s in (src_scan, tgt_scan)]
        config = getattr(the_labeler, "dcrm_config", None)
        if config is not None:
            teacher_dcrm = dcrm(PairInput(*clouds), config)
            ar_gt = average_rank_gt(
                teacher_dcrm.forward, clouds[0].positions, clouds[1].positions, pair.T_target_source
            )
            typer.echo(f"AR_gt of the teacher's candidates {ar_gt:.3f}")


def quality_line(labels: PairLabels, labeler: str) -> str:
    """The labels' counts, AR and pose score; a value the labeler does not produce (NaN) is said to not apply."""
    ar = (
        f"AR {labels.ar_before:.3f} -> {labels.ar_after:.3f} after {labels.satr_iterations} SATR iterations"
        if math.isfinite(labels.ar_before)
        else f"AR does not apply (the {labeler} labeler ranks no DCRM candidates)"
    )
    score = f"{labels.pose_score:.3f}" if math.isfinite(labels.pose_score) else "does not apply (no pose estimated)"
    return (
        f"labels {labels.num_labels} (of {labels.n_proposals} proposals), SPD targets "
        f"{len(labels.spd_source_index)}, {ar}, pose score {score}"
    )
