"""``/jobs``: submit (idempotent), list, read, cancel, and the event log.

Two routers, so the app guards them apart: ``write_router`` always needs the token (when one is configured),
``read_router`` only when reads are protected (``CAESAR_READ_AUTH``).
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Body, Header, HTTPException, Query, Response
from fastapi import Path as PathParam
from pydantic import BaseModel, ConfigDict

from schemas.jobs import JobProgress, JobSpec, JobState, ShardCounts
from service.api.deps import Context, ServiceContext
from service.api.validation import validate_spec
from service.job_runner import JobFinished
from service.jobs import JobEvent, JobNotFound, JobRecord

IDEMPOTENCY_KEY = r"^[A-Za-z0-9._:-]{1,200}$"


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
    cache_hits: int  # scan-cache lookups of the job's shards: valid entries read
    cache_misses: int  # no entry: computed and written
    cache_replaced: int  # a bad entry: recomputed and replaced
    pairs_below_confidence: int | None  # published ok pairs below spec.min_confidence; None: not counted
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


# what GET /jobs/{id} shows of the driver's progress (the job's state is the table's)
PROGRESS_FIELDS = (JobPublic.model_fields.keys() & JobProgress.model_fields.keys()) - {"state"}


def _public(context: ServiceContext, record: JobRecord) -> JobPublic:
    progress: JobProgress = context.runner.live_progress(record.id) or record.progress
    if record.state not in ("running", "cancelling"):  # an ETA only while shards are still scheduled
        progress = progress.model_copy(update={"eta_seconds": None})
    errors = [f"{e.at.isoformat()} {e.kind}: {e.message}" for e in context.table.recent_errors(record.id)]
    return JobPublic(
        **progress.model_dump(include=PROGRESS_FIELDS),
        id=record.id,
        idempotency_key=record.idempotency_key,
        state=record.state,
        spec=record.spec,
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
# OpenAPI links: from a job (as POST /jobs answers it) to its state, its events and its cancel
JOB_LINKS = {
    name: {"operationId": operation, "parameters": {"job_id": "$response.body#/id"}}
    for name, operation in (("GetJob", "get_job"), ("GetJobEvents", "job_events"), ("CancelJob", "cancel_job"))
}
# a spec that runs on any service whose data root holds a KITTI-layout archive "kitti" with a test split
SPEC_EXAMPLES = {
    "nn": {
        "summary": "nearest-neighbour labels of two evaluation pairs, small random teacher",
        "value": {
            "dataset": "kitti",
            "archive_root": "kitti",
            "pairs": {"protocol": "eval", "split": "test", "max_pairs": 2},
            "teacher": {"version": "t0", "small": True},
            "labeler": "nn",
            "store": "examples/nn",
            "shard_size": 2,
        },
    }
}
read_router = APIRouter(prefix="/jobs", tags=["jobs"])
write_router = APIRouter(prefix="/jobs", tags=["jobs"])


@write_router.post(
    "",
    status_code=201,
    response_model=JobPublic,
    responses={
        201: {"description": "the new job", "links": JOB_LINKS},
        200: {"description": "the existing job of this idempotency key", "model": JobPublic, "links": JOB_LINKS},
        400: {"description": "a body that cannot be read as JSON (not UTF-8)"},
    },
)
def submit_job(
    spec: Annotated[JobSpec, Body(openapi_examples=SPEC_EXAMPLES)],
    context: Context,
    response: Response,
    idempotency_key: Annotated[
        str | None,
        Header(
            alias="Idempotency-Key",
            pattern=IDEMPOTENCY_KEY,
            description="client-chosen key (1-200 of A-Z a-z 0-9 . _ : -); the same key returns the same job "
            "(default: the spec's hash)",
        ),
    ] = None,
) -> JobPublic:
    """Create a labeling job (201), or return the existing job of the same idempotency key (200)."""
    normalised = validate_spec(spec, context.settings)
    record, created = context.table.create(normalised, idempotency_key or normalised.spec_hash())
    if created:
        context.metrics.submitted.inc()
        context.runner.submit(record.id)
    else:
        response.status_code = 200
    response.headers["Location"] = f"/jobs/{record.id}"
    return _public(context, record)


@read_router.get("", response_model=JobList)
def list_jobs(
    context: Context,
    state: Annotated[JobState | None, Query(description="only jobs in this state")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
) -> JobList:
    """Jobs, newest first."""
    return JobList(jobs=[_public(context, r) for r in context.table.list_jobs(state, limit, offset)])


@read_router.get("/{job_id}", response_model=JobPublic, responses={404: {"description": "no such job"}})
async def get_job(job_id: JobId, context: Context) -> JobPublic:
    """A job's state, shard counts, throughput, ETA and errors (from memory: no table query, no thread hop)."""
    return _public(context, _get_job(context, job_id))


@write_router.post(
    "/{job_id}/cancel",
    response_model=JobPublic,
    responses={404: {"description": "no such job"}, 409: {"description": "the job already finished"}},
)
def cancel_job(job_id: JobId, context: Context) -> JobPublic:
    """Stop scheduling new shards; running shards finish (or abort) and the job ends ``cancelled``."""
    try:
        return _public(context, context.runner.cancel(job_id))
    except JobNotFound as error:
        raise HTTPException(404, str(error)) from None
    except JobFinished as error:
        raise HTTPException(409, str(error)) from None


@read_router.get("/{job_id}/events", response_model=EventList, responses={404: {"description": "no such job"}})
def job_events(
    job_id: JobId,
    context: Context,
    after: Annotated[int, Query(ge=0, le=2**62, description="only events with seq > after")] = 0,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
) -> EventList:
    """The job's event log: state changes, shard failures and driver warnings, with timestamps."""
    _get_job(context, job_id)
    return EventList(job_id=job_id, events=[_event_public(e) for e in context.table.events(job_id, after, limit)])
