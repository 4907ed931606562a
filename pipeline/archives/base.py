"""The archive interface that every scan reader implements, and the registry that names them."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Protocol, TypeVar

from pipeline import objstore
from schemas.scan import Scan, SequenceIndex


class ArchiveError(ValueError):
    """Bad or missing input in an archive; the message names the file and the problem."""


class Archive(Protocol):
    """A LiDAR archive in a folder or under a bucket prefix: sequences of frames with sensor poses."""

    root: str  # an absolute local path or a bucket URI (s3://bucket/prefix)
    has_splits: bool  # whether sequences(split) knows train / val / test
    train_start_every: int  # training pairs start every this many frames (KITTI 11, nuScenes 8)
    train_intervals_count_scans: bool  # a training interval counts scans on disk (folders), not frame numbers
    train_max_distance_m: float | None  # training pairs farther apart are dropped (nuScenes 100 m)

    def sequences(self, split: str | None = None) -> list[str]:
        """Sequence names present on disk, optionally only those of a split ("train", "val", "test")."""
        ...

    def index(self, sequence: str) -> SequenceIndex:
        """Frames present on disk and their world poses."""
        ...

    def load(self, sequence: str, frame: int) -> Scan:
        """Read one scan; raises ArchiveError naming the file on bad input."""
        ...


A = TypeVar("A", bound=type)
ARCHIVES: dict[str, Callable[..., Archive]] = {}


def register_archive(name: str) -> Callable[[A], A]:
    def add(cls: A) -> A:
        ARCHIVES[name] = cls
        return cls

    return add


def open_archive(dataset: str, root: str | Path, **options: object) -> Archive:
    """Open an archive by dataset name ("kitti", "nuscenes", "folder") at a local path or bucket URI."""
    if dataset not in ARCHIVES:
        raise ValueError(f"unknown dataset {dataset!r}; valid: {', '.join(sorted(ARCHIVES))}")
    return ARCHIVES[dataset](root, **options)


def archive_root(root: str | Path) -> str:
    """An archive root as archives keep it: an absolute local path, or a bucket URI without a trailing slash."""
    try:
        return objstore.normalize(root)
    except objstore.ObjectIOError as error:
        raise ArchiveError(str(error)) from None
