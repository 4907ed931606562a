"""The REST service: ``create_app(settings)`` builds the FastAPI app (job routes, store routes, health, metrics).

One process owns the job table and drives the jobs (``service.jobs``); the driver joins Ray from inside this
process (``workers.cluster.connect``), so run it with one uvicorn worker. Domain errors map to HTTP errors here
only: a bad spec is a 422 naming the field, an unknown job a 404, cancelling a finished job a 409.
"""

from __future__ import annotations

import re
import secrets
import sys
import time
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Header, HTTPException, Query, Request, Response
from fastapi import Path as PathParam
from fastapi.responses import JSONResponse, PlainTextResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector
from pydantic import BaseModel, ConfigDict
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from schemas.jobs import JobProgress, JobSpec, JobState, ShardCounts
from service.jobs import JobEvent, JobFinished, JobNotFound, JobRecord, JobRunner, JobTable, RunJob
from service.settings import Settings
from service.stores import (
    EpochStats,
    PathNotAllowed,
    StoreNotFound,
    StoreSummary,
    epoch_stats,
    list_stores,
    resolve_under,
    store_name,
)

API_VERSION = "1"
IDEMPOTENCY_KEY = re.compile(r"^[A-Za-z0-9._:-]{1,200}$")


# -- public schemas --------------------------------------------------------------------------------------------
class JobPublic(BaseModel):
    """A job as the API shows it."""

    model_config = ConfigDict(extra="forbid")
    id: str
    idempotency_key: str
    state: JobState
    spec: JobSpec
    shards: ShardCounts
    pairs_total: int
    pairs_done: int
    pairs_failed: int
    pairs_per_second: float
    eta_seconds: float | None
    error: str
    errors: list[str]  # the latest error events (shard failures, driver warnings), newest last
    cancel_requested: bool
    attempts: int
    created_at: datetime
    updated_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


class JobList(BaseModel):
    model_config = ConfigDict(extra="forbid")
    jobs: list[JobPublic]


class EventPublic(BaseModel):
    model_config = ConfigDict(extra="forbid")
    seq: int
    at: datetime
    kind: str
    message: str


class EventList(BaseModel):
    model_config = ConfigDict(extra="forbid")
    job_id: str
    events: list[EventPublic]


class StoreList(BaseModel):
    model_config = ConfigDict(extra="forbid")
    stores: list[StoreSummary]


class Health(BaseModel):
    model_config = ConfigDict(extra="forbid")
    status: str
    version: str
    job_table: str
    runner_threads: int
    ray: str
    jobs: dict[str, int]


class SpecError(ValueError):
    """A job spec the service refuses; ``field`` is its dotted location in the body."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field, self.message = field, message


# -- the app's state -------------------------------------------------------------------------------------------
@dataclass
class ServiceContext:
    settings: Settings
    table: JobTable
    runner: JobRunner
    metrics: ServiceMetrics


class ServiceMetrics:
    """The app's own Prometheus registry (several apps in one process, as in tests, do not collide)."""

    def __init__(self, table: JobTable) -> None:
        self.registry = CollectorRegistry()
        self.registry.register(_JobStateCollector(table))
        self.submitted = Counter("caesar_jobs_submitted", "jobs created by POST /jobs", registry=self.registry)
        self.pairs_labeled = Counter(
            "caesar_pairs_labeled", "pairs in committed shards, labeled by this process", registry=self.registry
        )
        self.pairs_failed = Counter(
            "caesar_pairs_failed",
            "failed pair rows in committed shards (labeled by this process)",
            registry=self.registry,
        )
        self.latency = Histogram(
            "caesar_http_request_duration_seconds",
            "HTTP request latency by route template",
            ["method", "route", "status"],
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0),
            registry=self.registry,
        )

    def count_pairs(self, done: int, failed: int) -> None:
        self.pairs_labeled.inc(done)
        self.pairs_failed.inc(failed)


class _JobStateCollector(Collector):
    """``caesar_jobs{state=...}``: read from the table at scrape time, so it survives restarts."""

    def __init__(self, table: JobTable) -> None:
        self.table = table

    def collect(self) -> Iterator[GaugeMetricFamily]:
        family = GaugeMetricFamily("caesar_jobs", "jobs in the job table by state", labels=["state"])
        counts = self.table.counts_by_state()
        for state in ("queued", "running", "succeeded", "failed", "cancelling", "cancelled"):
            family.add_metric([state], counts.get(state, 0))
        yield family


def _context(request: Request) -> ServiceContext:
    context: ServiceContext = request.app.state.caesar
    return context


Context = Annotated[ServiceContext, Depends(_context)]
_bearer = HTTPBearer(auto_error=False, description="the service token (CAESAR_TOKEN)")
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


def _check_token(context: ServiceContext, credentials: HTTPAuthorizationCredentials | None) -> None:
    expected = context.settings.token
    if expected is None:
        return
    if credentials is None or credentials.scheme.lower() != "bearer":
        raise HTTPException(401, "missing bearer token", headers={"WWW-Authenticate": "Bearer"})
    if not secrets.compare_digest(credentials.credentials.encode(), expected.encode()):
        raise HTTPException(403, "invalid bearer token")


def require_write(context: Context, credentials: Credentials) -> None:
    """Every mutating route: the token is always required (when one is configured)."""
    _check_token(context, credentials)


def require_read(context: Context, credentials: Credentials) -> None:
    """Read routes: the token is required only when ``read_auth`` is set."""
    if context.settings.read_auth:
        _check_token(context, credentials)


def _responses(
    extra: dict[int, str] | None = None, models: dict[int, type[BaseModel]] | None = None
) -> dict[int | str, dict[str, Any]]:
    """OpenAPI responses of a route: the auth errors plus ``extra`` (status -> description)."""
    found: dict[int | str, dict[str, Any]] = {
        401: {"description": "missing bearer token"},
        403: {"description": "wrong bearer token"},
    }
    for status, description in (extra or {}).items():
        found[status] = {"description": description}
        if models and status in models:
            found[status]["model"] = models[status]
    return found


# -- spec validation -------------------------------------------------------------------------------------------
def validate_spec(spec: JobSpec, settings: Settings) -> JobSpec:
    """The spec with every path resolved under its roots, or SpecError naming the first bad field."""
    if spec.shard_size > settings.max_shard_size:
        raise SpecError("shard_size", f"shard_size {spec.shard_size} exceeds the service's {settings.max_shard_size}")
    _check_labeler(spec)
    archive_root = _resolve(settings.data_roots, spec.archive_root, "archive_root", must_exist=True)
    if not archive_root.is_dir():
        raise SpecError("archive_root", f"archive_root {spec.archive_root!r} is not a folder")
    _check_archive(spec, archive_root)
    model_roots = settings.data_roots + settings.store_roots
    teacher = spec.teacher
    if teacher.checkpoint is not None:
        checkpoint = _resolve(model_roots, teacher.checkpoint, "teacher.checkpoint", must_exist=True)
        teacher = teacher.model_copy(update={"checkpoint": str(checkpoint)})
    segmenter = spec.segmenter
    if segmenter is not None and segmenter.checkpoint is not None:
        checkpoint = _resolve(model_roots, segmenter.checkpoint, "segmenter.checkpoint", must_exist=True)
        segmenter = segmenter.model_copy(update={"checkpoint": str(checkpoint)})
    store = _resolve(settings.store_roots, spec.store, "store", must_exist=False)
    if store in settings.store_roots:
        raise SpecError("store", f"store {spec.store!r} is a store root itself; name a folder under it")
    if store.exists() and not store.is_dir():
        raise SpecError("store", f"store {spec.store!r} exists and is not a folder")
    return spec.model_copy(
        update={"archive_root": str(archive_root), "store": str(store), "teacher": teacher, "segmenter": segmenter}
    )


def _resolve(roots: tuple[Path, ...], value: str, field: str, *, must_exist: bool) -> Path:
    try:
        return resolve_under(roots, value, must_exist=must_exist, what=field)
    except PathNotAllowed as error:
        raise SpecError(field, str(error)) from None


def _check_labeler(spec: JobSpec) -> None:
    from pipeline.labeler.base import LABELERS, LabelerOptionsError, labeler_config

    try:
        labeler_config(spec.labeler, spec.labeler_options)
    except LabelerOptionsError as error:
        raise SpecError("labeler" if spec.labeler not in LABELERS else "labeler_options", str(error)) from None
    if spec.labeler == "caesar" and spec.segmenter is None:
        raise SpecError("segmenter", "the caesar labeler needs a segmenter (F_sem); give segmenter.name")


def _check_archive(spec: JobSpec, root: Path) -> None:
    from pipeline.archives import ArchiveError, open_archive

    try:
        archive = open_archive(spec.dataset, root)
        if spec.pairs.sequences:
            known = set(archive.sequences(None))
            missing = [s for s in spec.pairs.sequences if s not in known]
            if missing:
                raise SpecError("pairs.sequences", f"unknown sequences {missing}; the archive has {sorted(known)}")
        elif not archive.sequences(spec.pairs.split):
            raise SpecError("pairs.split", f"the archive has no sequences of split {spec.pairs.split!r}")
    except (ArchiveError, OSError) as error:
        raise SpecError("archive_root", f"cannot open {spec.dataset} archive {spec.archive_root!r}: {error}") from None
    except ValueError as error:  # an unknown split name
        if isinstance(error, SpecError):
            raise
        raise SpecError("pairs.split", str(error)) from None


def _spec_error_response(_: Request, error: Exception) -> JSONResponse:
    assert isinstance(error, SpecError)
    loc = ["body", *error.field.split(".")]
    return JSONResponse(
        status_code=422, content={"detail": [{"loc": loc, "msg": error.message, "type": "value_error"}]}
    )


# -- routes ----------------------------------------------------------------------------------------------------
def _public(context: ServiceContext, record: JobRecord) -> JobPublic:
    progress: JobProgress = context.runner.live_progress(record.id) or record.progress
    errors = [f"{e.at.isoformat()} {e.kind}: {e.message}" for e in context.table.recent_errors(record.id)]
    return JobPublic(
        id=record.id,
        idempotency_key=record.idempotency_key,
        state=record.state,
        spec=record.spec,
        shards=progress.shards,
        pairs_total=progress.pairs_total,
        pairs_done=progress.pairs_done,
        pairs_failed=progress.pairs_failed,
        pairs_per_second=progress.pairs_per_second,
        eta_seconds=progress.eta_seconds if record.state in ("running", "cancelling") else None,
        error=progress.error,
        errors=errors,
        cancel_requested=record.cancel_requested,
        attempts=record.attempts,
        created_at=record.created_at,
        updated_at=record.updated_at,
        started_at=record.started_at,
        finished_at=record.finished_at,
    )


def _event_public(event: JobEvent) -> EventPublic:
    return EventPublic(seq=event.seq, at=event.at, kind=event.kind, message=event.message)


def _get_job(context: ServiceContext, job_id: str) -> JobRecord:
    try:
        return context.table.get(job_id)
    except JobNotFound as error:
        raise HTTPException(404, str(error)) from None


JobId = Annotated[str, PathParam(min_length=1, max_length=64, description="the job id")]
jobs_router = APIRouter(prefix="/jobs", tags=["jobs"])


@jobs_router.post(
    "",
    status_code=201,
    response_model=JobPublic,
    dependencies=[Depends(require_write)],
    responses=_responses({200: "the existing job of this idempotency key"}, {200: JobPublic}),
)
def submit_job(
    spec: JobSpec,
    context: Context,
    response: Response,
    idempotency_key: Annotated[
        str | None, Header(description="client-chosen key; the same key returns the same job (default: spec hash)")
    ] = None,
) -> JobPublic:
    """Create a labeling job (201), or return the existing job of the same idempotency key (200)."""
    if idempotency_key is not None and not IDEMPOTENCY_KEY.fullmatch(idempotency_key):
        raise SpecError("Idempotency-Key", "Idempotency-Key must be 1-200 characters of A-Z a-z 0-9 . _ : -")
    normalised = validate_spec(spec, context.settings)
    record, created = context.table.create(normalised, idempotency_key or normalised.spec_hash())
    if created:
        context.metrics.submitted.inc()
        context.runner.submit(record.id)
    else:
        response.status_code = 200
    response.headers["Location"] = f"/jobs/{record.id}"
    return _public(context, record)


@jobs_router.get("", response_model=JobList, dependencies=[Depends(require_read)], responses=_responses())
def list_jobs(
    context: Context,
    state: Annotated[JobState | None, Query(description="only jobs in this state")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
) -> JobList:
    """Jobs, newest first."""
    return JobList(jobs=[_public(context, r) for r in context.table.list_jobs(state, limit, offset)])


@jobs_router.get(
    "/{job_id}",
    response_model=JobPublic,
    dependencies=[Depends(require_read)],
    responses=_responses({404: "no such job"}),
)
async def get_job(job_id: JobId, context: Context) -> JobPublic:
    """A job's state, shard counts, throughput, ETA and errors (from memory: no table query, no thread hop)."""
    return _public(context, _get_job(context, job_id))


@jobs_router.post(
    "/{job_id}/cancel",
    response_model=JobPublic,
    dependencies=[Depends(require_write)],
    responses=_responses({404: "no such job", 409: "the job already finished"}),
)
def cancel_job(job_id: JobId, context: Context) -> JobPublic:
    """Stop scheduling new shards; running shards finish (or abort) and the job ends ``cancelled``."""
    try:
        return _public(context, context.runner.cancel(job_id))
    except JobNotFound as error:
        raise HTTPException(404, str(error)) from None
    except JobFinished as error:
        raise HTTPException(409, str(error)) from None


@jobs_router.get(
    "/{job_id}/events",
    response_model=EventList,
    dependencies=[Depends(require_read)],
    responses=_responses({404: "no such job"}),
)
def job_events(
    job_id: JobId,
    context: Context,
    after: Annotated[int, Query(ge=0, le=2**62, description="only events with seq > after")] = 0,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
) -> EventList:
    """The job's event log: state changes, shard failures and driver warnings, with timestamps."""
    _get_job(context, job_id)
    return EventList(job_id=job_id, events=[_event_public(e) for e in context.table.events(job_id, after, limit)])


stores_router = APIRouter(prefix="/stores", tags=["stores"])


@stores_router.get("", response_model=StoreList, dependencies=[Depends(require_read)], responses=_responses())
def get_stores(context: Context) -> StoreList:
    """The label stores (with committed epochs) under the configured store roots."""
    return StoreList(stores=list_stores(context.settings.store_roots))


@stores_router.get(
    "/{name:path}/epochs/{epoch}/stats",
    response_model=EpochStats,
    dependencies=[Depends(require_read)],
    responses=_responses({404: "no such store or epoch"}),
)
def get_epoch_stats(
    name: Annotated[str, PathParam(min_length=1, max_length=1024, description="store name (GET /stores)")],
    epoch: Annotated[int, PathParam(ge=0, le=100_000)],
    context: Context,
) -> EpochStats:
    """Counts by status and distance bin, quantiles of inlier ratio and AR, failed pairs with their reasons."""
    roots = context.settings.store_roots
    try:
        path = resolve_under(roots, name, must_exist=True, what="store")
        return epoch_stats(path, store_name(roots, path), epoch, context.settings.failed_pairs_limit)
    except (PathNotAllowed, StoreNotFound) as error:
        raise HTTPException(404, str(error)) from None


system_router = APIRouter(tags=["system"])


@system_router.get("/healthz", response_model=Health)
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


@system_router.get("/metrics", response_class=PlainTextResponse)
def metrics(context: Context) -> Response:
    """Prometheus metrics: jobs by state, pairs labeled, request latency."""
    return Response(generate_latest(context.metrics.registry), media_type=CONTENT_TYPE_LATEST)


class _LatencyMiddleware:
    """Observes every HTTP request's latency by route template (a plain ASGI middleware: no extra task)."""

    def __init__(self, app: ASGIApp, histogram: Histogram) -> None:
        self.app, self.histogram = app, histogram

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start, status = time.perf_counter(), 500

        async def observe(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, observe)
        finally:
            template = getattr(scope.get("route"), "path", "unmatched")
            self.histogram.labels(scope["method"], template, str(status)).observe(time.perf_counter() - start)


# -- the factory -----------------------------------------------------------------------------------------------
def ray_run_job(settings: Settings) -> RunJob:
    """The real driver: join (or start) Ray from this process, then ``workers.driver.run_job``."""

    def run(
        spec: JobSpec,
        job_id: str,
        on_progress: Callable[[JobProgress], None] | None = None,
        should_cancel: Callable[[], bool] | None = None,
        num_workers: int | None = None,
    ) -> JobProgress:
        from workers.cluster import connect
        from workers.driver import run_job

        connect(
            settings.ray_address, num_cpus=settings.ray_num_cpus, object_store_memory=settings.ray_object_store_memory
        )
        return run_job(spec, job_id, on_progress=on_progress, should_cancel=should_cancel, num_workers=num_workers)

    return run


def create_app(settings: Settings, run_job: RunJob | None = None) -> FastAPI:
    """The service. ``run_job`` replaces the Ray driver (HTTP-layer tests); the job table opens here."""
    table = JobTable(settings.job_db)
    metrics_ = ServiceMetrics(table)
    runner = JobRunner(
        table,
        run_job or ray_run_job(settings),
        max_concurrent=settings.max_concurrent_jobs,
        num_workers=settings.num_workers,
        progress_interval_s=settings.progress_interval_s,
        on_pairs=metrics_.count_pairs,
    )
    context = ServiceContext(settings, table, runner, metrics_)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        runner.start()
        try:
            yield
        finally:
            runner.stop()
            table.close()

    app = FastAPI(
        title="caesar-labels",
        version=API_VERSION,
        description="Pseudo-label jobs (CAESAR) on Ray, and the label stores they write.",
        lifespan=lifespan,
    )
    app.state.caesar = context
    app.add_exception_handler(SpecError, _spec_error_response)
    app.include_router(jobs_router)
    app.include_router(stores_router)
    app.include_router(system_router)

    app.add_middleware(_LatencyMiddleware, histogram=metrics_.latency)
    return app
