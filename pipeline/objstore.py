"""One object-IO layer for local paths and bucket URIs (``s3://bucket/key``; ``gs://`` where gcsfs is installed).

Archives, label stores and caches read and write through these few functions, so the same code runs on a laptop
folder and on a bucket. Local paths use the OS directly; buckets go through fsspec (s3fs for ``s3://``), whose
S3 client takes the endpoint and credentials from the standard AWS configuration (``AWS_ENDPOINT_URL``,
``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY``, ``AWS_PROFILE``, instance roles). Nothing here logs, stores or
returns credentials: errors name the URI and the cause only.

Errors, the same for every backend:

- ``FileNotFoundError``: no such object or folder (the message names the URI);
- ``ObjectIOError`` (a ValueError): a deterministic refusal: no such bucket, access denied, an invalid name;
- ``ObjectStoreUnavailableError``: a transient failure (connection refused, timeout, throttling, 5xx) that
  lasted through ``deadline_s()`` seconds of retries with exponential backoff and jitter. It is neither an
  OSError nor a ValueError, so code that turns bad input into failed rows lets it through, and the job driver
  retries the whole shard.
"""

from __future__ import annotations

import asyncio
import os
import random
import time
import uuid
from collections.abc import Callable
from pathlib import Path, PurePosixPath
from typing import Any, TypeVar

import pyarrow.fs as pafs

T = TypeVar("T")

REMOTE_SCHEMES = ("s3", "gs")
DEADLINE_ENV = "CAESAR_OBJECT_IO_DEADLINE_S"  # seconds one request is retried on transient errors
DEFAULT_DEADLINE_S = 30.0
BACKOFF_BASE_S = 0.2  # first wait, doubled per retry up to BACKOFF_MAX_S, each scaled by a random 0.5-1
BACKOFF_MAX_S = 5.0
_THROTTLE_CODES = frozenset({"SlowDown", "Throttling", "ThrottlingException", "RequestTimeout", "InternalError"})
_FILESYSTEMS: dict[tuple[str, str], Any] = {}  # (scheme, AWS_ENDPOINT_URL) -> fsspec filesystem, per process


class ObjectIOError(ValueError):
    """A request the object store refused for good (access denied, invalid bucket name, ...)."""


class ObjectStoreUnavailableError(Exception):
    """The object store could not be reached or kept failing transiently through every retry."""


def is_remote(uri: str | Path) -> bool:
    """Whether ``uri`` names a bucket object (``s3://``, ``gs://``) rather than a local path."""
    return str(uri).split("://", 1)[0] in REMOTE_SCHEMES if "://" in str(uri) else False


def normalize(uri: str | Path) -> str:
    """A bucket URI without a trailing slash, or an absolute local path (``file://`` stripped)."""
    text = str(uri)
    if is_remote(text):
        return text.rstrip("/")
    if "://" in text:
        scheme, rest = text.split("://", 1)
        if scheme != "file":
            raise ObjectIOError(
                f"{text}: unsupported URI scheme {scheme!r}; valid: a local path, file://, s3://, gs://"
            )
        text = rest
    return os.path.abspath(os.path.expanduser(text))


def join(base: str | Path, *parts: str) -> str:
    """``base`` with ``/``-separated parts appended (a URI stays a URI)."""
    if not is_remote(base):
        return str(Path(base, *parts))
    return "/".join([str(base).rstrip("/"), *(p.strip("/") for p in parts if p)])


def name(uri: str | Path) -> str:
    """The last path segment."""
    return PurePosixPath(str(uri).split("://", 1)[-1]).name


def parent(uri: str | Path) -> str:
    """The folder holding ``uri``."""
    if not is_remote(uri):
        return str(Path(uri).parent)
    scheme, rest = str(uri).split("://", 1)
    return f"{scheme}://{PurePosixPath(rest).parent}"


def deadline_s() -> float:
    """Seconds a request is retried on transient errors (``CAESAR_OBJECT_IO_DEADLINE_S``, default 30; 0: one try).

    A deadline in time rather than a count of tries: a loaded machine whose tries take longer gets as long."""
    raw = os.environ.get(DEADLINE_ENV, "").strip()
    try:
        return max(0.0, float(raw)) if raw else DEFAULT_DEADLINE_S
    except ValueError:
        raise ObjectIOError(f"{DEADLINE_ENV}={raw!r}: not a number of seconds") from None


def backoff_s(retry: int, base_s: float, max_s: float) -> float:
    """The wait before retry number ``retry`` (1, 2, ...): ``base_s`` doubled per retry, capped at ``max_s``, times
    a random factor in [0.5, 1] (jitter: processes that failed together do not retry in lockstep)."""
    return min(max_s, base_s * 2 ** min(retry - 1, 30)) * random.uniform(0.5, 1.0)


# ---- reading -------------------------------------------------------------------------------------------------


def read_bytes(uri: str | Path) -> bytes:
    """An object's or file's bytes."""
    if not is_remote(uri):
        return Path(uri).read_bytes()
    fs, path = _remote(uri)
    return retry(str(uri), "read", lambda: fs.cat_file(path))


def exists(uri: str | Path) -> bool:
    """Whether ``uri`` is an object or a file (not a folder)."""
    if not is_remote(uri):
        return Path(uri).is_file()
    fs, path = _remote(uri)
    return bool(retry(str(uri), "stat", lambda: fs.isfile(path)))


def is_dir(uri: str | Path) -> bool:
    """Whether anything lies below ``uri`` (on buckets, folders exist only through their objects)."""
    if not is_remote(uri):
        return Path(uri).is_dir()
    fs, path = _remote(uri)
    return bool(retry(str(uri), "stat", lambda: fs.isdir(path)))


def list_dir(uri: str | Path) -> tuple[list[str], list[str]]:
    """(file names, subfolder names) directly below ``uri``, sorted; FileNotFoundError when it is no folder.

    On buckets this is one paginated LIST request with a delimiter, never one request per object.
    """
    if not is_remote(uri):
        entries = list(os.scandir(uri))
        files = sorted(e.name for e in entries if e.is_file())
        return files, sorted(e.name for e in entries if e.is_dir())
    fs, path = _remote(uri)
    infos = retry(str(uri), "list", lambda: fs.ls(path, detail=True, refresh=True))
    files = sorted(name(i["name"]) for i in infos if i["type"] == "file")
    folders = sorted(name(i["name"]) for i in infos if i["type"] == "directory")
    if not files and not folders:
        raise FileNotFoundError(f"{uri}: no such folder (no objects below it)")
    return files, folders


def list_files(uri: str | Path) -> list[str]:
    """Paths of every file below the folder ``uri``, recursively, relative to it, sorted; [] when absent.

    Names starting with ``.`` (in-flight local temporaries) are left out.
    """
    if not is_remote(uri):
        base = Path(uri)
        if not base.is_dir():
            return []
        found = [Path(d, f).relative_to(base).as_posix() for d, _, fs in os.walk(base) for f in fs]
    else:
        fs, path = _remote(uri)
        keys = retry(str(uri), "list", lambda: fs.find(path, refresh=True))
        found = [k[len(path) + 1 :] for k in keys if k.startswith(path + "/")]
    return sorted(f for f in found if not name(f).startswith("."))


# ---- writing -------------------------------------------------------------------------------------------------


def write_bytes(uri: str | Path, data: bytes) -> None:
    """Write ``data`` so that readers see the old content or all of the new, never part of it.

    Locally: a temporary file beside ``uri``, fsynced, then ``os.replace``. On buckets a single PUT is atomic.
    """
    if is_remote(uri):
        fs, path = _remote(uri)
        retry(str(uri), "write", lambda: fs.pipe_file(path, data))
        return
    local = Path(uri)
    local.parent.mkdir(parents=True, exist_ok=True)
    tmp = local.with_name(f".{local.name}.{uuid.uuid4().hex}.tmp")
    try:
        _write_synced(tmp, data)
        os.replace(tmp, local)
    finally:
        tmp.unlink(missing_ok=True)


def create(uri: str | Path, data: bytes) -> bool:
    """Create ``uri`` with ``data`` unless it exists (first writer wins); True when this call created it.

    Locally: ``os.link`` of a complete temporary file (fails with EEXIST; ``os.rename`` would replace). On
    buckets: a conditional PUT (``If-None-Match: *``). Finding exactly ``data`` in place also counts as created:
    that is what a PUT retried after a lost response finds.
    """
    if is_remote(uri):
        fs, path = _remote(uri)
        try:
            retry(str(uri), "create", lambda: fs.pipe_file(path, data, mode="create"))
        except FileExistsError:
            return read_bytes(uri) == data
        return True
    local = Path(uri)
    local.parent.mkdir(parents=True, exist_ok=True)
    tmp = local.with_name(f".{local.name}.{uuid.uuid4().hex}.tmp")
    try:
        _write_synced(tmp, data)
        try:
            os.link(tmp, local)  # atomic create-if-absent of a complete file
        except FileExistsError:
            return local.read_bytes() == data
        return True
    finally:
        tmp.unlink(missing_ok=True)


def delete(uri: str | Path) -> None:
    """Remove a file or object; nothing happens when it is absent."""
    if not is_remote(uri):
        Path(uri).unlink(missing_ok=True)
        return
    fs, path = _remote(uri)
    try:
        retry(str(uri), "delete", lambda: fs.rm_file(path))
    except FileNotFoundError:
        pass


# ---- Arrow ----------------------------------------------------------------------------------------------------


def arrow_filesystem(uri: str | Path) -> tuple[pafs.FileSystem, str]:
    """A pyarrow filesystem for ``uri`` and the path of ``uri`` on it (for Parquet datasets and DuckDB scans)."""
    if not is_remote(uri):
        return pafs.LocalFileSystem(), normalize(uri)
    fs, path = _remote(uri)
    return pafs.PyFileSystem(pafs.FSSpecHandler(fs)), path


# ---- retries and errors --------------------------------------------------------------------------------------


def retry(uri: str, what: str, call: Callable[[], T]) -> T:
    """``call()``, retried with exponential backoff (and jitter) while it fails transiently, until ``deadline_s()``
    seconds have passed since the first try (the last wait ends at the deadline, so one more try is made there).

    Other failures are raised at once as FileNotFoundError, FileExistsError or ObjectIOError naming ``uri``.
    """
    deadline = deadline_s()
    start = time.monotonic()
    tries = 0
    while True:
        tries += 1
        try:
            return call()
        except Exception as error:
            if not _transient(error):
                raise _deterministic(uri, what, error) from None
            left = start + deadline - time.monotonic()
            if left <= 0:
                waited = time.monotonic() - start
                raise ObjectStoreUnavailableError(
                    f"{uri}: {what} failed {tries} times over {waited:.1f} s (retry deadline {deadline:g} s, "
                    f"{DEADLINE_ENV}): {_cause(error)}"
                ) from None
            time.sleep(min(left, backoff_s(tries, BACKOFF_BASE_S, BACKOFF_MAX_S)))


def _transient(error: BaseException) -> bool:
    """Connection errors, timeouts, throttling and 5xx anywhere in the exception's chain."""
    import aiohttp
    import botocore.exceptions as bx

    seen: BaseException | None = error
    while seen is not None:
        if isinstance(seen, bx.ClientError):
            status = seen.response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0)
            code = seen.response.get("Error", {}).get("Code", "")
            return status >= 500 or status == 429 or code in _THROTTLE_CODES
        transient_types = (
            bx.ConnectionError,
            bx.HTTPClientError,
            bx.ResponseStreamingError,
            bx.IncompleteReadError,
            aiohttp.ClientError,
            asyncio.TimeoutError,
            TimeoutError,
            ConnectionError,
        )
        if isinstance(seen, transient_types):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def _deterministic(uri: str, what: str, error: Exception) -> Exception:
    if isinstance(error, FileNotFoundError):
        if "bucket" in str(error).lower():  # the whole bucket is missing: a refusal, not an absent object
            return ObjectIOError(f"{uri}: {what} failed ({error})")
        missing = "no such folder (no objects below it)" if what == "list" else "no such object"
        return FileNotFoundError(f"{uri}: {missing}")
    if isinstance(error, FileExistsError):
        return FileExistsError(f"{uri}: already exists")
    if isinstance(error, PermissionError):
        return ObjectIOError(f"{uri}: {what} denied ({_cause(error)})")
    return ObjectIOError(f"{uri}: {what} failed ({_cause(error)})")


def _cause(error: BaseException) -> str:
    return f"{type(error).__name__}: {error}"


def _remote(uri: str | Path) -> tuple[Any, str]:
    """The process's fsspec filesystem for the URI's scheme and the bucket/key path."""
    scheme, path = str(uri).split("://", 1)
    key = (scheme, os.environ.get("AWS_ENDPOINT_URL", ""))
    if key not in _FILESYSTEMS:
        _FILESYSTEMS[key] = _new_filesystem(scheme)
    return _FILESYSTEMS[key], path.rstrip("/")


def _new_filesystem(scheme: str) -> Any:
    import fsspec

    if scheme != "s3":
        return fsspec.filesystem(scheme, skip_instance_cache=True)
    # retries are ours (``retry``); listings are never cached: other processes write the same bucket
    fs = fsspec.filesystem(
        "s3",
        skip_instance_cache=True,
        use_listings_cache=False,
        config_kwargs={"retries": {"mode": "standard", "total_max_attempts": 1}, "connect_timeout": 5},
    )
    fs.retries = 1
    return fs


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


__all__ = [
    "ObjectIOError",
    "ObjectStoreUnavailableError",
    "arrow_filesystem",
    "backoff_s",
    "create",
    "deadline_s",
    "delete",
    "exists",
    "is_dir",
    "is_remote",
    "join",
    "list_dir",
    "list_files",
    "name",
    "normalize",
    "parent",
    "read_bytes",
    "retry",
    "write_bytes",
]
