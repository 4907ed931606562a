"""Connecting to Ray: a local one-machine cluster by default, or an existing cluster by address.

``connect("local")`` starts a private Ray on this machine (never joins one already running here, unlike a bare
``ray.init()``) with a capped object store (Ray's default is 30 % of RAM); any other address joins that
cluster: ``"auto"`` (a cluster started on this node with ``ray start``), ``"<head-ip>:6379"``, or
``"ray://<head-ip>:10001"`` (Ray Client). Ray 2.60 turns token auth on for new local clusters and writes the
token to ``~/.ray/auth_token``; processes started from here inherit ``RAY_AUTH_MODE`` and read that file, and
joining a remote cluster with auth needs ``RAY_AUTH_TOKEN`` (or ``RAY_AUTH_TOKEN_PATH``) set beforehand.

A local Ray starts quietly: what Ray logs while it starts (the token-authentication notice, "Started a local
Ray instance") goes to ``caesar-startup.log`` in the session's log folder (``/tmp/ray/session_latest/logs``),
not to the terminal.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

DEFAULT_OBJECT_STORE_BYTES = 1 << 30  # 1 GiB for a local Ray: shard results are small, scans stay in actors
NAMESPACE = "caesar"  # labeler actors are named inside it
STARTUP_LOG = "caesar-startup.log"  # in the Ray session's log folder: what Ray said while a local one started


def connect(address: str = "local", num_cpus: int | None = None, object_store_memory: int | None = None) -> None:
    """Connect this process to Ray once; later calls (with any arguments) are no-ops while connected."""
    import ray

    if ray.is_initialized():
        return
    if address == "local":
        with _held_ray_records() as records:
            context = ray.init(
                address="local",
                num_cpus=num_cpus,
                object_store_memory=object_store_memory or DEFAULT_OBJECT_STORE_BYTES,
                include_dashboard=False,
                namespace=NAMESPACE,
            )
        session_dir = Path(context.address_info["session_dir"])  # type: ignore[attr-defined]  # a RayContext
        _write_startup_log(session_dir / "logs" / STARTUP_LOG, records)
    else:
        if num_cpus is not None or object_store_memory is not None:
            raise ValueError("num_cpus and object_store_memory size a local Ray only; a cluster sizes its own nodes")
        ray.init(address=address, namespace=NAMESPACE)


class _Held(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@contextmanager
def _held_ray_records() -> Iterator[list[logging.LogRecord]]:
    """Inside the block, the "ray" logger's records are kept in the yielded list instead of printed."""
    ray_logger = logging.getLogger("ray")
    held, handlers, propagate = _Held(), ray_logger.handlers[:], ray_logger.propagate
    ray_logger.handlers, ray_logger.propagate = [held], False
    try:
        yield held.records
    finally:
        ray_logger.handlers, ray_logger.propagate = handlers, propagate


def _write_startup_log(path: Path, records: list[logging.LogRecord]) -> None:
    """Append the held start-up records to the session's start-up log."""
    formatter = logging.Formatter("%(asctime)s %(levelname)s %(name)s -- %(message)s")
    with open(path, "a", encoding="utf-8") as log:
        log.writelines(formatter.format(record) + "\n" for record in records)


def shutdown() -> None:
    """Disconnect (and stop a local Ray that ``connect("local")`` started)."""
    import ray

    if ray.is_initialized():
        ray.shutdown()


def is_connected() -> bool:
    import ray

    return bool(ray.is_initialized())


def cluster_resources() -> dict[str, Any]:
    """CPUs, GPUs and alive nodes of the connected cluster (what the driver sizes its pool with)."""
    import ray

    resources = ray.cluster_resources()
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return {"cpus": float(resources.get("CPU", 0)), "gpus": float(resources.get("GPU", 0)), "nodes": len(nodes)}
