"""``caesar cache build`` / ``caesar cache stats``: the scan cache of a whole archive, and what a cache root holds."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from service.cli_common import (
    DatasetOpt,
    DeviceOpt,
    SegmenterOpt,
    bad_input,
    folder_reader_options,
    open_archive_option,
    refused_as,
    select_sequences,
)

cache_app = typer.Typer(no_args_is_help=True, help="the scan cache: F_sem and saliency per scan, computed once")


@cache_app.command("build")
@folder_reader_options
def build(
    archive_root: Annotated[Path, typer.Option(exists=True, file_okay=False, help="archive root folder")],
    cache_root: Annotated[Path, typer.Option(help="cache root (created if absent)")],
    dataset: DatasetOpt = "kitti",
    segmenter: SegmenterOpt = "unet",
    segmenter_checkpoint: Annotated[Path | None, typer.Option(help="F_sem checkpoint (unet: caesar seg train)")] = None,
    split: Annotated[str | None, typer.Option(help="split whose sequences are cached (default: train)")] = None,
    sequences: Annotated[str | None, typer.Option(help="comma-separated sequences; overrides --split")] = None,
    voxel_size: Annotated[float, typer.Option(help="the labeler's (teacher's) voxel edge in metres")] = 0.3,
    precision: Annotated[str, typer.Option(help="float16 (half the bytes) or float32 (exact)")] = "float16",
    workers: Annotated[int | None, typer.Option(min=1, help="cache actors (default: one per CPU)")] = None,
    shard_size: Annotated[int, typer.Option(min=1, help="scans per actor call")] = 16,
    device: DeviceOpt = "cpu",
    ray_address: Annotated[str, typer.Option(help="'local' (a private Ray) or a cluster address")] = "local",
    folder: dict[str, Any] | None = None,
) -> None:
    """Fill the scan cache for the chosen sequences of an archive (resumable: valid entries are kept)."""
    from pydantic import ValidationError
    from tqdm import tqdm

    from pipeline.scan_cache import ScanCacheError, check_writable
    from schemas.jobs import ArchiveOptions, SegmenterSpec
    from workers.cache_build import CacheBuildSpec, CacheBuildStats, build_cache, plan_scans
    from workers.cluster import connect

    try:
        spec = CacheBuildSpec(
            dataset=dataset,
            archive_root=str(archive_root.resolve()),
            archive_options=ArchiveOptions.model_validate(folder or {}),
            cache_root=str(cache_root.resolve()),
            segmenter=SegmenterSpec(
                name=segmenter, checkpoint=str(segmenter_checkpoint.resolve()) if segmenter_checkpoint else None
            ),
            voxel_size=voxel_size,
            precision=precision,
            shard_size=shard_size,
            device=device,
        )
    except ValidationError as error:
        bad_input(error)
    _check_segmenter(spec.segmenter.name, spec.segmenter.checkpoint)
    try:
        check_writable(spec.cache_root)
    except ScanCacheError as error:
        bad_input(error, "--cache-root")
    archive = open_archive_option(dataset, archive_root, folder)
    scans = plan_scans(archive, select_sequences(archive, sequences, split, "train"))
    connect(ray_address)
    with tqdm(total=len(scans), desc="caching", unit="scan") as bar:

        def show(progress: CacheBuildStats) -> None:
            bar.update(progress.scans - bar.n)

        stats = build_cache(spec, scans, workers, show)
    typer.echo(
        f"{stats.scans} scans in {stats.seconds:.1f} s on {stats.workers} workers: {stats.hits} already present, "
        f"{stats.computed} computed, {stats.replaced} replaced, {len(stats.failed)} failed; "
        f"{stats.bytes_per_scan / 1e6:.2f} MB per scan"
    )
    for scan_id, reason in stats.failed:
        typer.echo(f"  failed {scan_id}: {reason}")
    typer.echo(f"cache: {spec.cache_root}")


def _check_segmenter(name: str, checkpoint: str | None) -> None:
    """Refuse an unknown segmenter or a bad checkpoint here, before Ray starts, naming the options."""
    from pipeline.segmentation.base import SegmenterError, make_segmenter

    try:
        make_segmenter(name, checkpoint)
    except (SegmenterError, ValueError, OSError) as error:
        bad_input(error, "--segmenter/--segmenter-checkpoint")


@cache_app.command("stats")
def stats(cache_root: Annotated[Path, typer.Option(exists=True, file_okay=False, help="cache root")]) -> None:
    """Entries and bytes per (segmenter, voxel size, precision) key of a cache root."""
    from pipeline.scan_cache import ScanCacheError, cache_stats

    try:
        keys = cache_stats(cache_root)
    except ScanCacheError as error:
        bad_input(error, "--cache-root")
    typer.echo(f"{'key':<48} {'segmenter':<12} {'entries':>8} {'MB':>10} {'MB/entry':>9}")
    for key in keys:
        typer.echo(
            f"{key.folder:<48} {key.segmenter:<12} {key.entries:>8} {key.bytes / 1e6:>10.1f} "
            f"{key.bytes_per_entry / 1e6:>9.2f}"
        )
    typer.echo(f"{len(keys)} keys, {sum(k.entries for k in keys)} entries, {sum(k.bytes for k in keys) / 1e6:.1f} MB")


@cache_app.command("prune")
def prune(
    cache_root: Annotated[Path, typer.Option(exists=True, file_okay=False, help="cache root")],
    max_gb: Annotated[float, typer.Option(min=0, help="the cap: entry bytes left under the root, GB")],
) -> None:
    """Remove the least recently used entries until the cache holds at most --max-gb (they are recomputed when
    a job needs them again)."""
    from pipeline.scan_cache import ScanCacheError, prune_cache

    with refused_as("--cache-root", ScanCacheError):
        result = prune_cache(cache_root, int(max_gb * 1e9))
    typer.echo(
        f"{cache_root}: {result.removed} entries removed ({result.bytes_removed / 1e9:.2f} GB), "
        f"{result.bytes_left / 1e9:.2f} GB left"
    )
