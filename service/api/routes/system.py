"""``/healthz`` and ``/metrics``: open to probes and scrapers (no token)."""

from __future__ import annotations

import sys

from fastapi import APIRouter, Response
from fastapi.responses import PlainTextResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel, ConfigDict

from service.api.deps import Context

API_VERSION = "1"


class Health(BaseModel):
    model_config = ConfigDict(extra="forbid")
    status: str
    version: str
    job_table: str
    runner_threads: int
    ray: str
    jobs: dict[str, int]


router = APIRouter(tags=["system"])


@router.get("/healthz", response_model=Health)
def healthz(context: Context) -> Health:
    """Liveness and readiness: the job table answers, the runner threads are alive."""
    counts = context.table.counts_by_state()
    ray = sys.modules.get("ray")
    connected = ray is not None and bool(ray.is_initialized())
    return Health(
        status="ok",
        version=API_VERSION,
        job_table=str(context.table.path),
        runner_threads=context.runner.alive_threads(),
        ray="connected" if connected else "not connected",
        jobs=counts,
    )


@router.get("/metrics", response_class=PlainTextResponse)
def metrics(context: Context) -> Response:
    """Prometheus metrics: jobs by state, pairs labeled, request latency."""
    return Response(generate_latest(context.metrics.registry), media_type=CONTENT_TYPE_LATEST)
