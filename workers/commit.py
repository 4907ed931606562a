"""The one step of the label store that needs more than ``pyarrow.fs``: create a small record if it is absent.

Commit records, epoch claims and attempt markers are created through a ``CommitLog``; whoever creates a key
first wins and every later ``create`` of it returns False without touching it. ``LocalCommitLog`` does this on
a POSIX filesystem (also NFS v3+, Lustre, ...) with ``os.link`` of a fully written temporary file: ``link``
fails with EEXIST when the name exists (``os.rename`` would silently replace it), and the record is complete
the moment it becomes visible (an ``O_EXCL`` create would show an empty file until written). An object-store
implementation is a conditional PUT (S3 ``If-None-Match: *``, GCS ``ifGenerationMatch=0``) with the same
three methods.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import Protocol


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


class LocalCommitLog:
    """``CommitLog`` on a local or network POSIX filesystem below ``root``."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def create(self, key: str, data: bytes) -> bool:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
        try:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            try:
                os.link(tmp, path)  # atomic create-if-absent of a complete file
            except FileExistsError:
                return False
            return True
        finally:
            tmp.unlink(missing_ok=True)

    def read(self, key: str) -> bytes | None:
        try:
            return self._path(key).read_bytes()
        except FileNotFoundError:
            return None

    def list(self, prefix: str) -> list[str]:
        base = self._path(prefix)
        if not base.is_dir():
            return []
        keys = []
        for dirpath, _, filenames in os.walk(base):
            for name in filenames:
                if not name.startswith("."):  # in-flight temporaries
                    keys.append(Path(dirpath, name).relative_to(self.root).as_posix())
        return sorted(keys)

    def _path(self, key: str) -> Path:
        if key.startswith("/") or ".." in Path(key).parts:
            raise ValueError(f"commit-log keys are relative paths inside the store, got {key!r}")
        return self.root / key
