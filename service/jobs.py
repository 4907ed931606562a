"""The job table (a DuckDB file the service owns) and the runner threads that drive jobs through Ray.

The table is the source of truth: a job's spec, state, latest progress and event log live there, so a service
that dies (SIGKILL, OOM, a lost node) resumes its unfinished jobs when it starts again: ``running`` and
``queued`` jobs are queued again and the driver skips the shards whose commit records exist; ``cancelling``
jobs become ``cancelled``. This process is the table's only writer (DuckDB holds a file lock), which is why
``uvicorn --workers N`` is refused: the second worker cannot open the table, and N workers would be N drivers.
"""

from __future__ import annotations

import logging
import queue
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Protocol, cast

import duckdb

from schemas.jobs import TERMINAL_STATES, JobProgress, JobSpec, JobState

log = logging.getLogger(__name__)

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


class RunJob(Protocol):
    """``workers.driver.run_job``'s signature: blocking, returns the final progress."""

    def __call__(
        self,
        spec: JobSpec,
        job_id: str,
        on_progress: Callable[[JobProgress], None] | None = None,
        should_cancel: Callable[[], bool] | None = None,
        num_workers: int | None = None,
    ) -> JobProgress: ...


class JobNotFound(LookupError):
    """No job has this id."""


class JobFinished(RuntimeError):
    """The job already reached a terminal state (cancel of a finished job)."""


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


class _DriverLogCapture(logging.Handler):
    """Turns INFO+ records of the ``workers`` loggers (shard retries, replaced actors), emitted on a runner
    thread, into events of that thread's job."""

    def __init__(self, table: JobTable) -> None:
        super().__init__(level=logging.INFO)
        self.table = table
        self.jobs_by_thread: dict[int, str] = {}

    def emit(self, record: logging.LogRecord) -> None:
        job_id = self.jobs_by_thread.get(record.thread or 0)
        if job_id is None:
            return
        try:
            self.table.add_event(job_id, "driver", f"{record.levelname.lower()}: {record.getMessage()}"[:4000])
        except Exception:  # never let event logging break the driver
            self.handleError(record)


class JobRunner:
    """Drives queued jobs with ``run_job``, ``max_concurrent`` at a time, and keeps the table up to date."""

    def __init__(
        self,
        table: JobTable,
        run_job: RunJob,
        *,
        max_concurrent: int = 1,
        num_workers: int | None = None,
        progress_interval_s: float = 1.0,
        on_pairs: Callable[[int, int], None] | None = None,
    ) -> None:
        self.table, self.run_job = table, run_job
        self.max_concurrent, self.num_workers = max_concurrent, num_workers
        self.progress_interval_s = progress_interval_s
        self.on_pairs = on_pairs  # (newly done pairs, newly failed pairs): the metrics' counters
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._cancel: set[str] = set()
        self._live: dict[str, JobProgress] = {}
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._capture = _DriverLogCapture(table)
        self._state_lock = threading.Lock()  # orders cancel() against the runner's own state writes

    # -- lifecycle ---------------------------------------------------------------------------------------------
    def start(self) -> None:
        """Resume the table's unfinished jobs, then start the runner threads."""
        for record in self.table.unfinished():
            if record.state == "cancelling":
                self.table.update(
                    record.id, state="cancelled", finished=True, event=("state", "cancelled (service restarted)")
                )
            elif record.state == "running":
                self.table.update(
                    record.id, state="queued", event=("resumed", "service restarted: resuming from commit records")
                )
                self._queue.put(record.id)
            else:
                self._queue.put(record.id)
        workers_log = logging.getLogger("workers")
        if workers_log.level == logging.NOTSET:
            workers_log.setLevel(logging.INFO)  # the driver logs shard retries at INFO
        workers_log.addHandler(self._capture)
        for i in range(self.max_concurrent):
            thread = threading.Thread(target=self._loop, name=f"caesar-job-runner-{i}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def stop(self, timeout_s: float = 30.0) -> None:
        """Ask running jobs to stop scheduling shards; they stay unfinished in the table and resume on restart."""
        self._stopping.set()
        for _ in self._threads:
            self._queue.put(None)
        deadline = time.monotonic() + timeout_s
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        logging.getLogger("workers").removeHandler(self._capture)
        self._threads.clear()

    def alive_threads(self) -> int:
        return sum(t.is_alive() for t in self._threads)

    # -- requests ----------------------------------------------------------------------------------------------
    def submit(self, job_id: str) -> None:
        self._queue.put(job_id)

    def cancel(self, job_id: str) -> JobRecord:
        """Queued -> cancelled at once; running -> cancelling (the driver stops scheduling); finished -> JobFinished."""
        with self._state_lock:
            record = self.table.get(job_id)
            if record.state in TERMINAL_STATES:
                raise JobFinished(f"job {job_id} already {record.state}")
            if record.state == "cancelling":
                return record
            self._cancel.add(job_id)
            if record.state == "queued":
                return self.table.update(
                    job_id, state="cancelled", cancel_requested=True, finished=True, event=("state", "cancelled")
                )
            return self.table.update(
                job_id, state="cancelling", cancel_requested=True, event=("state", "cancelling: no new shards")
            )

    def live_progress(self, job_id: str) -> JobProgress | None:
        """The latest progress of a running job (fresher than the table's throttled copy)."""
        return self._live.get(job_id)

    # -- the runner threads ------------------------------------------------------------------------------------
    def _loop(self) -> None:
        while True:
            job_id = self._queue.get()
            if job_id is None or self._stopping.is_set():
                return
            try:
                self._drive(job_id)
            except Exception:  # the table itself failed: log it, keep the thread for the next job
                log.exception("job %s: the runner failed", job_id)

    def _drive(self, job_id: str) -> None:
        with self._state_lock:
            record = self.table.get(job_id)
            if record.state != "queued":
                return  # cancelled while queued, or a duplicate queue entry
            record = self.table.update(job_id, state="running", started=True, event=("state", "running"))
        tracker = _ProgressTracker(self, job_id, record.progress)
        self._capture.jobs_by_thread[threading.get_ident()] = job_id
        try:
            final = self.run_job(
                record.spec,
                job_id,
                on_progress=tracker,
                should_cancel=lambda: self._stopping.is_set() or job_id in self._cancel,
                num_workers=self.num_workers,
            )
        except Exception as error:
            self._finish_after_error(job_id, tracker, error)
            return
        finally:
            self._capture.jobs_by_thread.pop(threading.get_ident(), None)
            self._live.pop(job_id, None)
        tracker(final, force=True)
        self._finish(job_id, final)

    def _finish(self, job_id: str, final: JobProgress) -> None:
        with self._state_lock:
            cancel_requested = job_id in self._cancel
            if self._stopping.is_set() and not cancel_requested and final.state not in ("succeeded", "failed"):
                self.table.update(
                    job_id,
                    state="queued",
                    progress=final,
                    event=("state", "interrupted by service shutdown: resumes on restart"),
                )
                return
            state: JobState = final.state if final.state in TERMINAL_STATES else "failed"
            message = state if not final.error else f"{state}: {final.error}"
            if final.state not in TERMINAL_STATES:
                message = f"failed: the driver returned the unfinished state {final.state!r}"
            self.table.update(job_id, state=state, progress=final, finished=True, event=("state", message))
            self._cancel.discard(job_id)

    def _finish_after_error(self, job_id: str, tracker: _ProgressTracker, error: Exception) -> None:
        log.exception("job %s: the driver raised", job_id)
        with self._state_lock:
            if self._stopping.is_set() and job_id not in self._cancel:
                self.table.update(
                    job_id, state="queued", event=("error", f"interrupted by shutdown ({error}); resumes on restart")
                )
                return
            final = tracker.last.model_copy(update={"state": "failed", "error": f"{type(error).__name__}: {error}"})
            state: JobState = "cancelled" if job_id in self._cancel else "failed"
            self.table.update(
                job_id,
                state=state,
                progress=final.model_copy(update={"state": state}),
                finished=True,
                event=("error", f"{state}: the driver raised {type(error).__name__}: {error}"),
            )
            self._cancel.discard(job_id)


class _ProgressTracker:
    """The ``on_progress`` callback of one run: live copy, throttled table writes, events, metric deltas."""

    def __init__(self, runner: JobRunner, job_id: str, start: JobProgress) -> None:
        self.runner, self.job_id = runner, job_id
        self.last = start
        self._written_at = 0.0
        # the counters count pairs this service labeled; a resumed job's earlier pairs were counted before
        self._done, self._failed = start.pairs_done, start.pairs_failed
        self._failed_shards = start.shards.failed

    def __call__(self, progress: JobProgress, force: bool = False) -> None:
        runner = self.runner
        if progress.state not in TERMINAL_STATES:
            runner._live[self.job_id] = progress
        if runner.on_pairs is not None and (progress.pairs_done > self._done or progress.pairs_failed > self._failed):
            runner.on_pairs(max(0, progress.pairs_done - self._done), max(0, progress.pairs_failed - self._failed))
        self._done, self._failed = max(self._done, progress.pairs_done), max(self._failed, progress.pairs_failed)
        if progress.shards.failed > self._failed_shards:
            runner.table.add_event(
                self.job_id,
                "shard_failed",
                f"{progress.shards.failed - self._failed_shards} shard(s) failed after retries "
                f"({progress.shards.failed} of {progress.shards.total} failed)",
            )
            self._failed_shards = progress.shards.failed
        if progress.pairs_failed > self.last.pairs_failed:
            runner.table.add_event(
                self.job_id, "pairs_failed", f"{progress.pairs_failed} pair(s) failed so far (rows with the error)"
            )
        self.last = progress
        now = time.monotonic()
        if force or now - self._written_at >= runner.progress_interval_s:
            self._written_at = now
            # the table's state column is the runner's; the progress blob keeps the driver's view
            with runner._state_lock:
                runner.table.update(self.job_id, progress=progress)
