"""What every ``caesar`` command shares: exit codes, the bad-input helper, option types, opening an archive.

Exit codes (the same for every command): 0 every pair ok; 3 the command finished with failed rows; 1 the job
failed; 2 bad input, said in one line naming the file, option or value (``caesar --debug ...`` adds the
traceback).
"""

from __future__ import annotations

import functools
import inspect
import json
import os
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, NoReturn

import typer
from pydantic import ValidationError
from typer._click import Context as ClickContext  # the click Typer ships (and raises its usage errors from)
from typer._click import echo
from typer._click.exceptions import ClickException, NoArgsIsHelpError, UsageError
from typer.core import TyperGroup

if TYPE_CHECKING:
    from pipeline.archives.base import Archive

EXIT_JOB_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_FAILED_ROWS = 3
DEBUG_ENV = "CAESAR_DEBUG"  # set to 1: bad input prints its traceback too, as --debug does


class BadInput(ClickException):
    """Bad input as the terminal shows it: one line, exit code 2."""

    exit_code = EXIT_BAD_INPUT

    def show(self, file: Any = None) -> None:
        echo(self.format_message(), err=True)


def bad_input(error: Exception | str, option: str | None = None) -> NoReturn:
    """Refuse a command's input: ``error``'s message, naming ``option`` (exit code 2, one line)."""
    cause = error if isinstance(error, Exception) else None
    raise typer.BadParameter(str(error), param_hint=option) from cause


@contextmanager
def refused_as(option: str | None, *errors: type[Exception]) -> Iterator[None]:
    """Inside the block, an exception of the given types is bad input naming ``option``."""
    try:
        yield
    except errors as error:
        bad_input(error, option)


def input_errors() -> tuple[type[Exception], ...]:
    """Errors that mean the user's input is wrong wherever they surface (an archive file, a pair list)."""
    from pipeline.archives.base import ArchiveError
    from pipeline.pairs import PairSelectionError

    return ArchiveError, PairSelectionError


class CaesarGroup(TyperGroup):
    """The root command group: every usage error and input error becomes one line and exit code 2."""

    def invoke(self, ctx: ClickContext) -> Any:
        try:
            return super().invoke(ctx)
        except NoArgsIsHelpError:  # a group called without a command: its help, as Typer shows it
            raise
        except UsageError as error:
            self._show_traceback(ctx, error)
            path = error.ctx.command_path if error.ctx is not None else ctx.command_path
            raise BadInput(f"{path}: {_one_line(error)}") from error
        except input_errors() as error:
            self._show_traceback(ctx, error)
            raise BadInput(f"{ctx.command_path}: {_one_line(error)}") from error

    @staticmethod
    def _show_traceback(ctx: ClickContext, error: BaseException) -> None:
        if ctx.params.get("debug") or os.environ.get(DEBUG_ENV) == "1":
            traceback.print_exception(error)


def _one_line(error: Exception) -> str:
    """An error's message on one line (a pydantic error as its ``field: problem`` list)."""
    message = error.format_message() if isinstance(error, UsageError) else str(error)
    cause = error.__cause__ if isinstance(error, UsageError) else error
    if isinstance(cause, ValidationError):
        fields = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'value'}: {e['msg']}" for e in cause.errors())
        message = message.replace(str(cause), fields)
    return " ".join(message.split())


def debug_option(
    debug: Annotated[bool, typer.Option("--debug", help="print the traceback of bad input too")] = False,
) -> None:
    """The root callback: ``--debug`` is read back from the context by CaesarGroup."""


# -- option types every command declares the same way -------------------------------------------------------
DatasetOpt = Annotated[
    Literal["kitti", "nuscenes", "folder"], typer.Option(help="archive layout: kitti, nuscenes or folder")
]
SequencesOpt = Annotated[
    str | None, typer.Option(help="comma-separated sequences (KITTI numbers, nuScenes scene names, folder names)")
]
SeedOpt = Annotated[int, typer.Option(min=0, help="random seed (pair sampling, random teacher, estimator)")]
DeviceOpt = Annotated[str, typer.Option(help="torch device: cpu, cuda or cuda:N")]
SmallOpt = Annotated[
    bool,
    typer.Option(
        "--small/--full-size",
        help="the narrow FCGF (16/32/64/96 channels) for CPU runs instead of the paper's full-size one (32/64/128/256)",
    ),
]
LabelerOpt = Annotated[str, typer.Option(help="pseudo-labeler: caesar, eyoc or nn")]
SegmenterOpt = Annotated[str, typer.Option(help="frozen segmenter F_sem: unet, oracle, precomputed or a plugin")]
PosesOpt = Annotated[
    str | None,
    typer.Option(
        help="folder archives: the pose file, relative to each sequence folder or absolute "
        "(default: poses.txt, else poses.tum, when present)"
    ),
]
PosesFormatOpt = Annotated[
    Literal["kitti", "tum"] | None,
    typer.Option(
        help="folder archives: pose rows as kitti (12 numbers, row-major 3x4 T_world_lidar) or tum "
        "(timestamp tx ty tz qx qy qz qw); default: tum for a .tum file, else kitti",
    ),
]
BinFieldsOpt = Annotated[
    int,
    typer.Option(min=3, help="folder archives: float32 values per point in .bin files (x, y, z first; 4th: intensity)"),
]
IntensityScaleOpt = Annotated[
    str,
    typer.Option(
        help="folder archives: intensity divisor, or auto (per scan: a maximum above 1 is read as 0-255 "
        "and one above 255 as 0-65535); the segmenter expects intensity in [0, 1]"
    ),
]


FrameIdsOpt = Annotated[
    Literal["stem", "index"],
    typer.Option(
        help="folder archives: frame ids are the file stems' numbers where every stem is a number (stem), or "
        "indices in natural name order (index, how stores of numbered folders labeled before stems counted read)",
    ),
]
# the folder reader's options: command-line name -> (option type, default)
FOLDER_PARAMETERS: dict[str, tuple[Any, Any]] = {
    "poses": (PosesOpt, None),
    "poses_format": (PosesFormatOpt, None),
    "bin_fields": (BinFieldsOpt, 4),
    "intensity_scale": (IntensityScaleOpt, "auto"),
    "frame_ids": (FrameIdsOpt, "stem"),
}


def folder_reader_options(command: Callable[..., None]) -> Callable[..., None]:
    """Give a command the folder reader's options; it receives the ones given as one dict, ``folder``."""
    signature = inspect.signature(command, eval_str=True)  # the option types themselves, not their text
    kept = [p for p in signature.parameters.values() if p.name != "folder"]
    added = [
        inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=hint)
        for name, (hint, default) in FOLDER_PARAMETERS.items()
    ]

    @functools.wraps(command)
    def with_folder_options(**values: Any) -> None:
        given = {name: values.pop(name) for name in FOLDER_PARAMETERS}
        command(**values, folder=folder_options(**given))

    with_folder_options.__signature__ = signature.replace(parameters=[*kept, *added])  # type: ignore[attr-defined]
    with_folder_options.__annotations__ = {p.name: p.annotation for p in [*kept, *added]} | {
        "return": signature.return_annotation
    }
    return with_folder_options


def folder_options(
    poses: str | None = None,
    poses_format: str | None = None,
    bin_fields: int = 4,
    intensity_scale: str = "auto",
    frame_ids: str = "stem",
) -> dict[str, Any]:
    """The folder reader's options that differ from its defaults (as the job spec's ``archive_options``)."""
    with refused_as("--intensity-scale", ValueError):
        scale = None if intensity_scale == "auto" else float(intensity_scale)
    if scale is not None and not scale > 0:
        bad_input(f"expected auto or a positive divisor, got {intensity_scale!r}", "--intensity-scale")
    given = {"poses": poses, "poses_format": poses_format, "intensity_scale": scale}
    options = {k: v for k, v in given.items() if v is not None}
    return (
        options
        | ({"bin_fields": bin_fields} if bin_fields != 4 else {})
        | ({"frame_ids": frame_ids} if frame_ids != "stem" else {})
    )


def open_archive_option(
    dataset: str, root: str | Path, options: dict[str, Any] | None = None, pose_source: str | None = None
) -> Archive:
    """The archive named by ``--dataset`` / ``--root`` (folder: with its reader's options; KITTI: ``--pose-source``)."""
    from pipeline.archives import ArchiveError, open_archive

    if options and dataset != "folder":
        names = ", ".join("--" + name.replace("_", "-") for name in sorted(options))
        bad_input(f"{names}: options of folder archives, not of {dataset} ones", "--dataset")
    if pose_source is not None and dataset != "kitti":
        bad_input(f"applies to --dataset kitti, not {dataset}", "--pose-source")
    reader = dict(options or {}) | ({"pose_source": pose_source} if pose_source is not None else {})
    with refused_as("--dataset/--root", ArchiveError, ValueError):
        return open_archive(dataset, root, **reader)


def select_sequences(archive: Archive, sequences: str | None, split: str | None, default_split: str) -> list[str]:
    """``--sequences`` as given, else the sequences of ``--split`` (``default_split`` for archives with splits)."""
    if sequences:
        return [s.strip() for s in sequences.split(",") if s.strip()]
    if split is None and archive.has_splits:
        split = default_split
    with refused_as("--split", ValueError):
        found = archive.sequences(split)
    if not found:
        bad_input(f"no sequences of split {split!r} under {archive.root}", "--split")
    return found


def parse_options(values: list[str] | None, option: str) -> dict[str, Any]:
    """KEY=VALUE pairs (VALUE parsed as JSON when it parses, else kept as a string); dots nest keys."""
    out: dict[str, Any] = {}
    for item in values or []:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            bad_input(f"expected KEY=VALUE, got {item!r}", option)
        try:
            value: Any = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = out
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out
