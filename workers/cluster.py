"""Connecting to Ray: a local one-machine cluster by default, or an existing cluster by address.

``connect("local")`` starts a private Ray on this machine (never joins one already running here, unlike a bare
``ray.init()``) with a capped object store (Ray's default is 30 % of RAM); any other address joins that
cluster: ``"auto"`` (a cluster started on this node with ``ray start``), ``"<head-ip>:6379"``, or
``"ray://<head-ip>:10001"`` (Ray Client). Ray 2.60 turns token auth on for new local clusters and writes the
token to ``~/.ray/auth_token``; processes started from here inherit ``RAY_AUTH_MODE`` and read that file, and
joining a remote cluster with auth needs ``RAY_AUTH_TOKEN`` (or ``RAY_AUTH_TOKEN_PATH``) set beforehand.
"""

from __future__ import annotations

from typing import Any

DEFAULT_OBJECT_STORE_BYTES = 1 << 30  # 1 GiB for a local Ray: shard results are small, scans stay in actors
NAMESPACE = "caesar"  # labeler actors are named inside it


def connect(address: str = "local", num_cpus: int | None = None, object_store_memory: int | None = None) -> None:
    """Connect this process to Ray once; later calls (with any arguments) are no-ops while connected."""
    import ray

    if ray.is_initialized():
        return
    if address == "local":
        ray.init(
            address="local",
            num_cpus=num_cpus,
            object_store_memory=object_store_memory or DEFAULT_OBJECT_STORE_BYTES,
            include_dashboard=False,
            namespace=NAMESPACE,
        )
    else:
        if num_cpus is not None or object_store_memory is not None:
            raise ValueError("num_cpus and object_store_memory size a local Ray only; a cluster sizes its own nodes")
        ray.init(address=address, namespace=NAMESPACE)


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
