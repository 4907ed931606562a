"""Option handling shared by the CLI command groups: opening an archive and choosing its sequences."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

if TYPE_CHECKING:
    from pipeline.archives.base import Archive


def open_archive_option(dataset: str, root: str | Path, **options: object) -> Archive:
    """The archive named by ``--dataset`` / ``--root`` (with the reader's ``options``); bad input is a usage error."""
    from pipeline.archives import ArchiveError, open_archive

    try:
        return open_archive(dataset, root, **options)
    except (ArchiveError, ValueError) as error:
        raise typer.BadParameter(str(error), param_hint="--dataset/--root") from None


def select_sequences(archive: Archive, sequences: str | None, split: str | None, default_split: str) -> list[str]:
    """``--sequences`` as given, else the sequences of ``--split`` (``default_split`` for archives with splits)."""
    if sequences:
        return [s.strip() for s in sequences.split(",") if s.strip()]
    if split is None and archive.has_splits:
        split = default_split
    try:
        found = archive.sequences(split)
    except ValueError as error:
        raise typer.BadParameter(str(error), param_hint="--split") from None
    if not found:
        raise typer.BadParameter(f"no sequences of split {split!r} under {archive.root}", param_hint="--split")
    return found


def parse_options(values: list[str] | None, option: str) -> dict[str, Any]:
    """KEY=VALUE pairs (VALUE parsed as JSON when it parses, else kept as a string); dots nest keys."""
    out: dict[str, Any] = {}
    for item in values or []:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise typer.BadParameter(f"expected KEY=VALUE, got {item!r}", param_hint=option)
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
