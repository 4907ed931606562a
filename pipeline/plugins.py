"""Entry points of installed packages by name: how the labeler and segmenter registries find plugins."""

from __future__ import annotations

from importlib.metadata import EntryPoint, entry_points


def entry_points_by_name(group: str) -> dict[str, EntryPoint]:
    """The installed entry points of ``group``, by name (the first one found wins)."""
    found: dict[str, EntryPoint] = {}
    for entry_point in entry_points(group=group):
        found.setdefault(entry_point.name, entry_point)
    return found
