"""``caesar synth``: the synthetic LiDAR archive (KITTI and nuScenes layouts, SemanticKITTI labels)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from service.cli_common import refused_as

if TYPE_CHECKING:
    from pipeline.synth.archive import SynthConfig


def register(app: typer.Typer) -> None:
    app.command()(synth)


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

    with refused_as(None, ValueError, ValidationError):
        config = SynthConfig(
            seed=seed, sequences=parse_sequences(sequences), layouts=tuple(s.strip() for s in layouts.split(","))
        )
    synthesize_archive(out, config)


def synthesize_archive(out: Path, config: SynthConfig) -> None:
    """Write the archive with a progress bar, then one line per layout (scans, time, rate)."""
    from tqdm import tqdm

    from pipeline.synth.archive import synthesize

    with tqdm(total=config.n_scans(), desc="simulating", unit="scan") as bar:
        reports = synthesize(out, config, on_scan=lambda: bar.update())
    for r in reports:
        typer.echo(f"{r.layout:>9}: {r.scans} {r.lidar} scans in {r.seconds:.1f} s ({r.scans_per_s:.1f} scans/s)")
    typer.echo(f"archive: {out}")
