"""The service's settings, read once from ``CAESAR_*`` environment variables and validated at start-up.

Nothing else in the service reads the environment: the app factory takes a ``Settings`` value, so tests build
one directly. Path lists use the OS path separator (``:`` on Linux) or commas; an entry that is a bucket URI
(``CAESAR_DATA_ROOTS=/data,s3://lidar/kitti``) allows that bucket prefix, matched on whole path segments.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

ENV_PREFIX = "CAESAR_"

# field name -> environment variable; the one table the README's settings section mirrors
ENV_VARS: dict[str, str] = {
    "data_roots": "CAESAR_DATA_ROOTS",
    "store_roots": "CAESAR_STORE_ROOTS",
    "job_db": "CAESAR_JOB_DB",
    "token": "CAESAR_TOKEN",
    "no_auth": "CAESAR_NO_AUTH",
    "read_auth": "CAESAR_READ_AUTH",
    "ray_address": "CAESAR_RAY_ADDRESS",
    "ray_num_cpus": "CAESAR_RAY_NUM_CPUS",
    "ray_object_store_memory": "CAESAR_RAY_OBJECT_STORE_MEMORY",
    "num_workers": "CAESAR_NUM_WORKERS",
    "max_shard_size": "CAESAR_MAX_SHARD_SIZE",
    "max_concurrent_jobs": "CAESAR_MAX_CONCURRENT_JOBS",
    "progress_interval_s": "CAESAR_PROGRESS_INTERVAL_S",
    "failed_pairs_limit": "CAESAR_FAILED_PAIRS_LIMIT",
}
_PATH_LISTS = {"data_roots": "data_buckets", "store_roots": "store_buckets"}  # local roots -> bucket prefixes
_REMOTE_SCHEMES = ("s3://", "gs://")


class SettingsError(ValueError):
    """A bad environment; the message names the variable."""


class Settings(BaseModel):
    """Where the service may read archives and write stores, how it authenticates, how it reaches Ray."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    data_roots: tuple[Path, ...] = Field(..., min_length=1, description="archives and checkpoints must lie under one")
    store_roots: tuple[Path, ...] = Field(..., min_length=1, description="label stores must lie under one")
    data_buckets: tuple[str, ...] = Field((), description="bucket prefixes archives may lie under (s3://b/p)")
    store_buckets: tuple[str, ...] = Field((), description="bucket prefixes label stores may lie under")
    job_db: Path = Field(..., description="the service's DuckDB job table (one writer: this process)")
    token: str | None = Field(None, min_length=8, description="bearer token of the mutating routes")
    no_auth: bool = Field(False, description="allow running without a token (local development only)")
    read_auth: bool = Field(True, description="whether the read routes need the token too (0 opens them)")
    ray_address: str = Field("local", description="'local' starts a Ray on this machine; 'host:port' joins one")
    ray_num_cpus: int | None = Field(None, ge=1, description="CPUs of a local Ray")
    ray_object_store_memory: int | None = Field(None, ge=78_643_200, description="object store bytes of a local Ray")
    num_workers: int | None = Field(None, ge=1, le=4096, description="labeler actors per job (None: the driver's)")
    max_shard_size: int = Field(256, ge=1, le=10_000, description="largest shard_size a job may ask for")
    max_concurrent_jobs: int = Field(1, ge=1, le=16, description="jobs the runner drives at once")
    progress_interval_s: float = Field(1.0, ge=0.0, le=600.0, description="least time between progress writes")
    failed_pairs_limit: int = Field(100, ge=0, le=100_000, description="failed pairs listed by the stats route")

    @field_validator("data_roots", "store_roots")
    @classmethod
    def _absolute(cls, roots: tuple[Path, ...]) -> tuple[Path, ...]:
        return tuple(Path(r).expanduser().resolve() for r in roots)

    @field_validator("data_buckets", "store_buckets")
    @classmethod
    def _prefixes(cls, prefixes: tuple[str, ...]) -> tuple[str, ...]:
        for prefix in prefixes:
            bucket_and_key = prefix.split("://", 1)[-1].strip("/")
            if not prefix.startswith(_REMOTE_SCHEMES) or not bucket_and_key or ".." in bucket_and_key.split("/"):
                raise ValueError(f"{prefix!r} is not a bucket prefix like s3://bucket or s3://bucket/prefix")
        return tuple(p.rstrip("/") for p in prefixes)

    @model_validator(mode="after")
    def _auth(self) -> Settings:
        if self.token is None and not self.no_auth:
            raise ValueError("token: set CAESAR_TOKEN (8+ characters), or CAESAR_NO_AUTH=1 for local development")
        return self

    @property
    def auth_enabled(self) -> bool:
        return self.token is not None

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> Settings:
        """Settings from ``CAESAR_*`` variables; a bad or missing value raises SettingsError naming the variable."""
        env = os.environ if environ is None else environ
        values: dict[str, object] = {}
        for name, var in ENV_VARS.items():
            raw = env.get(var)
            if raw is None or raw == "":
                continue
            if name in _PATH_LISTS:
                entries = [p for p in re.split(rf"[,{re.escape(os.pathsep)}](?!//)", raw) if p]  # keep s3://
                values[name] = tuple(p for p in entries if not p.startswith(_REMOTE_SCHEMES))
                values[_PATH_LISTS[name]] = tuple(p for p in entries if p.startswith(_REMOTE_SCHEMES))
            elif name in ("no_auth", "read_auth"):
                values[name] = raw.strip().lower() in ("1", "true", "yes", "on")
            else:
                values[name] = raw
        try:
            return cls.model_validate(values)
        except ValidationError as error:
            problems = "; ".join(
                f"{_variable(str(e['loc'][0])) if e['loc'] else 'settings'}: {e['msg']}" for e in error.errors()
            )
            raise SettingsError(f"bad service settings: {problems}") from None


def _variable(field: str) -> str:
    """The environment variable of a settings field (bucket prefixes come from the roots' variables)."""
    roots = {bucket: root for root, bucket in _PATH_LISTS.items()}
    return ENV_VARS.get(roots.get(field, field), field)


def under_bucket_prefix(uri: str, prefixes: tuple[str, ...]) -> bool:
    """Whether a bucket URI lies under one of ``prefixes``, on whole path segments: ``s3://lidar/kitti-private``
    is not under ``s3://lidar/kitti``, and a URI with a ``..`` segment is under none."""
    if ".." in uri.split("://", 1)[-1].split("/"):
        return False
    uri = uri.rstrip("/")
    return any(uri == p or uri.startswith(p + "/") for p in prefixes)
