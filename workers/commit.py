"""The one step of the label store that needs more than plain writes: create a small record if it is absent.

Commit records, epoch claims and attempt markers are created through a ``CommitLog``; whoever creates a key
first wins and every later ``create`` of it returns False without touching it. ``ObjectCommitLog`` does this
through ``pipeline.objstore.create`` below a store root that is a local path or a bucket URI:

- on a POSIX filesystem (also NFS v3+, Lustre, ...) with ``os.link`` of a fully written temporary file: ``link``
  fails with EEXIST when the name exists (``os.rename`` would silently replace it), and the record is complete
  the moment it becomes visible (an ``O_EXCL`` create would show an empty file until written);
- on S3 (and MinIO, R2, moto) with a conditional PUT, ``If-None-Match: *``: the store answers 412 to every
  writer after the first, so a losing writer learns it lost and touches nothing of the winner's.
"""

from __future__ import annotations

from pathlib import PurePosixPath
from typing import Protocol

from pipeline import objstore


class CommitLog(Protocol):
    """Create-if-absent small records under store-relative keys ("a/b/c.json")."""

    def create(self, key: str, data: bytes) -> bool:
        """Write ``data`` under ``key`` unless it exists; True when this call created it."""
        ...

    def read(self, key: str) -> bytes | None:
        """The record's bytes, or None when it does not exist."""
        ...

    def list(self, prefix: str) -> list[str]:
        """Keys of the records below the folder ``prefix``, recursively, sorted."""
        ...


class ObjectCommitLog:
    """``CommitLog`` below ``root``: a local (or network) folder, or a bucket prefix such as ``s3://b/labels``."""

    def __init__(self, root: str) -> None:
        self.root = objstore.normalize(root)

    def create(self, key: str, data: bytes) -> bool:
        return objstore.create(self._uri(key), data)

    def read(self, key: str) -> bytes | None:
        try:
            return objstore.read_bytes(self._uri(key))
        except FileNotFoundError:
            return None

    def list(self, prefix: str) -> list[str]:
        base = self._uri(prefix)
        return [f"{prefix.rstrip('/')}/{rel}" for rel in objstore.list_files(base)]

    def _uri(self, key: str) -> str:
        if key.startswith("/") or ".." in PurePosixPath(key).parts:
            raise ValueError(f"commit-log keys are relative paths inside the store, got {key!r}")
        return objstore.join(self.root, key)
