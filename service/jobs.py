"""The job table: a DuckDB file the service owns, with each job's spec, state, progress and event log.

The table is the source of truth: a job's spec, state, latest progress and event log live there, so a service
that dies (SIGKILL, OOM, a lost node) resumes its unfinished jobs when it starts again: ``running`` and
``queued`` jobs are queued again and the driver skips the shards whose commit records exist; ``cancelling``
jobs become ``cancelled``. This process is the table's only writer (DuckDB holds a file lock), which is why
``uvicorn --workers N`` is refused: the second worker cannot open the table, and N workers would be N drivers.
The runner threads that drive the jobs through Ray are ``service.job_runner``'s.
"""

from __future__ import annotations

import secrets
import threading
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, cast

import duckdb

from schemas.jobs import JobProgress, JobSpec, JobState

UNFINISHED_STATES = ("queued", "running", "cancelling")
ERROR_EVENT_KINDS = ("error", "shard_failed", "driver")  # the events GET /jobs/{id} lists as errors
RECENT_ERRORS = 20
_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id VARCHAR PRIMARY KEY,
    idempotency_key VARCHAR NOT NULL UNIQUE,
    spec VARCHAR NOT NULL,
    state VARCHAR NOT NULL,
    progress VARCHAR NOT NULL,
    cancel_requested BOOLEAN NOT NULL DEFAULT FALSE,
    attempts INTEGER NOT NULL DEFAULT 0,
    created_at TIMESTAMP NOT NULL,
    updated_at TIMESTAMP NOT NULL,
    started_at TIMESTAMP,
    finished_at TIMESTAMP
);
CREATE SEQUENCE IF NOT EXISTS job_event_seq;
CREATE TABLE IF NOT EXISTS job_events (
    seq BIGINT PRIMARY KEY DEFAULT nextval('job_event_seq'),
    job_id VARCHAR NOT NULL,
    event_at TIMESTAMP NOT NULL,
    kind VARCHAR NOT NULL,
    message VARCHAR NOT NULL
);
"""
_COLUMNS = (
    "id, idempotency_key, spec, state, progress, cancel_requested, attempts, "
    "created_at, updated_at, started_at, finished_at"
)


class JobNotFound(LookupError):
    """No job has this id."""


@dataclass(frozen=True)
class JobRecord:
    """One row of the job table."""

    id: str
    idempotency_key: str
    spec: JobSpec
    state: JobState
    progress: JobProgress
    cancel_requested: bool
    attempts: int  # times a runner started it; > 1 means it was resumed
    created_at: datetime
    updated_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


@dataclass(frozen=True)
class JobEvent:
    """One entry of a job's event log."""

    seq: int
    job_id: str
    at: datetime
    kind: str  # created, state, shard_failed, pairs_failed, driver, resumed, cancel_requested, error
    message: str


def _now() -> datetime:
    """UTC now, naive: DuckDB's TIMESTAMP (TIMESTAMPTZ would need pytz to read back)."""
    return datetime.now(timezone.utc).replace(tzinfo=None)


def _utc(value: datetime | None) -> datetime | None:
    return None if value is None else value.replace(tzinfo=timezone.utc)


class JobTable:
    """The jobs and their events in one DuckDB file; every method is safe to call from any thread."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._db = duckdb.connect(str(self.path))
        except duckdb.IOException as error:
            raise RuntimeError(
                f"cannot open the job table {self.path}: {error}. Only one service process may own it "
                "(uvicorn --workers N is not supported)"
            ) from None
        self._lock = threading.RLock()
        # write-through mirror: this process is the only writer, so reads (GET /jobs/{id}) never wait on DuckDB
        self._records: dict[str, JobRecord] = {}
        self._errors: dict[str, deque[JobEvent]] = {}
        with self._lock:
            self._db.execute(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @contextmanager
    def _cursor(self) -> Iterator[duckdb.DuckDBPyConnection]:
        with self._lock:
            yield self._db

    def create(self, spec: JobSpec, key: str) -> tuple[JobRecord, bool]:
        """The job of idempotency ``key``: (existing, False) when one exists, else (new queued job, True)."""
        with self._cursor() as db:
            existing = self._by_key(db, key)
            if existing is not None:
                return existing, False
            job_id = secrets.token_hex(8)
            now = _now()
            try:
                db.execute(
                    f"INSERT INTO jobs ({_COLUMNS}) VALUES (?, ?, ?, 'queued', ?, FALSE, 0, ?, ?, NULL, NULL)",
                    [job_id, key, spec.model_dump_json(), JobProgress(state="queued").model_dump_json(), now, now],
                )
            except duckdb.ConstraintException:  # another process raced us: the UNIQUE key decides
                found = self._by_key(db, key)
                if found is None:
                    raise
                return found, False
            self._event(db, job_id, "created", f"job created with idempotency key {key}")
            record = self._by_id(db, job_id)
            assert record is not None
            return record, True

    def get(self, job_id: str) -> JobRecord:
        record = self._records.get(job_id)
        if record is not None:
            return record
        with self._cursor() as db:
            record = self._by_id(db, job_id)
        if record is None:
            raise JobNotFound(f"no job {job_id!r}")
        return record

    def list_jobs(self, state: str | None = None, limit: int = 100, offset: int = 0) -> list[JobRecord]:
        """Jobs, newest first."""
        where, params = ("WHERE state = ?", [state]) if state else ("", [])
        with self._cursor() as db:
            rows = db.execute(
                f"SELECT {_COLUMNS} FROM jobs {where} ORDER BY created_at DESC, id LIMIT ? OFFSET ?",
                [*params, limit, offset],
            ).fetchall()
        return [_record(r) for r in rows]

    def unfinished(self) -> list[JobRecord]:
        """Queued, running and cancelling jobs, oldest first: what a starting service resumes."""
        with self._cursor() as db:
            rows = db.execute(
                f"SELECT {_COLUMNS} FROM jobs WHERE state IN ('queued', 'running', 'cancelling') ORDER BY created_at"
            ).fetchall()
        return [_record(r) for r in rows]

    def counts_by_state(self) -> dict[str, int]:
        with self._cursor() as db:
            rows = db.execute("SELECT state, count(*) FROM jobs GROUP BY state").fetchall()
        return {str(state): int(n) for state, n in rows}

    def update(
        self,
        job_id: str,
        *,
        state: JobState | None = None,
        progress: JobProgress | None = None,
        cancel_requested: bool | None = None,
        started: bool = False,
        finished: bool = False,
        event: tuple[str, str] | None = None,
    ) -> JobRecord:
        """Set the given columns (and log ``event`` = (kind, message)) in one transaction."""
        sets, params = ["updated_at = ?"], [cast(Any, _now())]
        if state is not None:
            sets.append("state = ?")
            params.append(state)
        if progress is not None:
            sets.append("progress = ?")
            params.append(progress.model_dump_json())
        if cancel_requested is not None:
            sets.append("cancel_requested = ?")
            params.append(cancel_requested)
        if started:
            sets += ["started_at = coalesce(started_at, ?)", "attempts = attempts + 1"]
            params.append(_now())
        if finished:
            sets.append("finished_at = ?")
            params.append(_now())
        with self._cursor() as db:
            db.execute("BEGIN TRANSACTION")
            try:
                db.execute(f"UPDATE jobs SET {', '.join(sets)} WHERE id = ?", [*params, job_id])
                if event is not None:
                    self._event(db, job_id, *event)
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise
            record = self._by_id(db, job_id)
        if record is None:
            raise JobNotFound(f"no job {job_id!r}")
        return record

    def recent_errors(self, job_id: str) -> list[JobEvent]:
        """The latest ``RECENT_ERRORS`` error events of a job (shard failures, driver warnings), oldest first."""
        found = self._errors.get(job_id)
        if found is None:
            with self._cursor() as db:
                rows = db.execute(
                    "SELECT seq, job_id, event_at, kind, message FROM job_events WHERE job_id = ? AND kind IN "
                    f"({', '.join('?' for _ in ERROR_EVENT_KINDS)}) ORDER BY seq DESC LIMIT ?",
                    [job_id, *ERROR_EVENT_KINDS, RECENT_ERRORS],
                ).fetchall()
                found = self._errors.setdefault(
                    job_id,
                    deque(
                        (JobEvent(int(q), str(j), _utc(a) or a, str(k), str(m)) for q, j, a, k, m in reversed(rows)),
                        maxlen=RECENT_ERRORS,
                    ),
                )
        return list(found)

    def add_event(self, job_id: str, kind: str, message: str) -> None:
        with self._cursor() as db:
            self._event(db, job_id, kind, message)

    def events(self, job_id: str, after: int = 0, limit: int = 1000) -> list[JobEvent]:
        with self._cursor() as db:
            rows = db.execute(
                "SELECT seq, job_id, event_at, kind, message FROM job_events WHERE job_id = ? AND seq > ? "
                "ORDER BY seq LIMIT ?",
                [job_id, after, limit],
            ).fetchall()
        return [JobEvent(int(s), str(j), _utc(at) or at, str(k), str(m)) for s, j, at, k, m in rows]

    def _event(self, db: duckdb.DuckDBPyConnection, job_id: str, kind: str, message: str) -> None:
        at = _now()
        row = db.execute(
            "INSERT INTO job_events (job_id, event_at, kind, message) VALUES (?, ?, ?, ?) RETURNING seq",
            [job_id, at, kind, message],
        ).fetchone()
        if kind in ERROR_EVENT_KINDS and job_id in self._errors and row is not None:
            self._errors[job_id].append(JobEvent(int(row[0]), job_id, _utc(at) or at, kind, message))

    def _by_id(self, db: duckdb.DuckDBPyConnection, job_id: str) -> JobRecord | None:
        """The row from the table (and into the mirror); every write path ends with this call."""
        row = db.execute(f"SELECT {_COLUMNS} FROM jobs WHERE id = ?", [job_id]).fetchone()
        if row is None:
            return None
        record = self._records[job_id] = _record(row)
        return record

    def _by_key(self, db: duckdb.DuckDBPyConnection, key: str) -> JobRecord | None:
        row = db.execute(f"SELECT {_COLUMNS} FROM jobs WHERE idempotency_key = ?", [key]).fetchone()
        if row is None:
            return None
        record = self._records[row[0]] = _record(row)
        return record


def _record(row: tuple[Any, ...]) -> JobRecord:
    job_id, key, spec, state, progress, cancel, attempts, created, updated, started, finished = row
    return JobRecord(
        id=job_id,
        idempotency_key=key,
        spec=JobSpec.model_validate_json(spec),
        state=state,
        progress=JobProgress.model_validate_json(progress),
        cancel_requested=bool(cancel),
        attempts=int(attempts),
        created_at=_utc(created) or created,
        updated_at=_utc(updated) or updated,
        started_at=_utc(started),
        finished_at=_utc(finished),
    )
