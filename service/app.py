"""The REST service: ``create_app(settings)`` assembles the routers of ``service.api`` into one FastAPI app.

One process owns the job table (``service.jobs``) and drives the jobs (``service.job_runner``); the driver joins
Ray from inside this process (``workers.cluster.connect``), so run it with one uvicorn worker. Domain errors map
to HTTP errors in the routers: a bad spec is a 422 naming the field, an unknown job a 404, cancelling a finished
job a 409.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager

from fastapi import FastAPI

from schemas.jobs import JobProgress, JobSpec
from service.api.deps import ServiceContext, guarded
from service.api.errors import MethodNotAllowed
from service.api.metrics import LatencyMiddleware, ServiceMetrics
from service.api.routes import jobs, runs, stores, system, ui
from service.api.validation import SpecError, spec_error_response
from service.job_runner import JobRunner, RunJob
from service.jobs import JobTable
from service.settings import Settings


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
    metrics = ServiceMetrics(table)
    runner = JobRunner(
        table,
        run_job or ray_run_job(settings),
        max_concurrent=settings.max_concurrent_jobs,
        num_workers=settings.num_workers,
        progress_interval_s=settings.progress_interval_s,
        on_pairs=metrics.count_pairs,
    )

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
        version=system.API_VERSION,
        description="Pseudo-label jobs (CAESAR) on Ray, and the label stores they write.",
        lifespan=lifespan,
        generate_unique_id_function=lambda route: route.name,  # operationId = the route function's name
    )
    app.state.caesar = ServiceContext(settings, table, runner, metrics)
    app.add_exception_handler(SpecError, spec_error_response)
    writes = guarded(settings.auth_enabled)
    reads = guarded(settings.auth_enabled and settings.read_auth)
    routers = [
        (jobs.write_router, writes),
        (jobs.read_router, reads),
        (stores.router, reads),
        (runs.router, reads),
        (system.router, {}),
        (ui.router, {}),  # the page holds no data; its script calls the routes above with the token
    ]
    for router, guard in routers:
        app.include_router(router, **guard)
    app.add_exception_handler(405, MethodNotAllowed([router for router, _ in routers]))
    app.add_middleware(LatencyMiddleware, histogram=metrics.latency)
    return app
