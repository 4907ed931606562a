"""The job runner: threads that drive queued jobs through ``run_job`` (the Ray driver) and keep the job table
(``service.jobs``) up to date, resuming what a stopped service left unfinished."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Protocol

from schemas.jobs import TERMINAL_STATES, JobProgress, JobSpec, JobState
from service.jobs import JobRecord, JobTable

log = logging.getLogger(__name__)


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


class JobFinished(RuntimeError):
    """The job already reached a terminal state (cancel of a finished job)."""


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
        tracker = _ProgressTracker(self.table, job_id, record.progress, self.progress_interval_s, self.on_pairs,
                                   self._show_live, self._write_progress)  # fmt: skip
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

    def _show_live(self, job_id: str, progress: JobProgress) -> None:
        self._live[job_id] = progress

    def _write_progress(self, job_id: str, progress: JobProgress) -> None:
        """The progress blob into the table; the state column stays the runner's, the blob keeps the driver's view."""
        with self._state_lock:
            self.table.update(job_id, progress=progress)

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

    def __init__(
        self,
        table: JobTable,
        job_id: str,
        start: JobProgress,
        interval_s: float,
        on_pairs: Callable[[int, int], None] | None,
        show_live: Callable[[str, JobProgress], None],
        write: Callable[[str, JobProgress], None],
    ) -> None:
        self.table, self.job_id, self.interval_s = table, job_id, interval_s
        self.on_pairs, self.show_live, self.write = on_pairs, show_live, write
        self.last = start
        self._written_at = 0.0
        # the counters count pairs this service labeled; a resumed job's earlier pairs were counted before
        self._done, self._failed = start.pairs_done, start.pairs_failed
        self._failed_shards = start.shards.failed

    def __call__(self, progress: JobProgress, force: bool = False) -> None:
        if progress.state not in TERMINAL_STATES:
            self.show_live(self.job_id, progress)
        if self.on_pairs is not None and (progress.pairs_done > self._done or progress.pairs_failed > self._failed):
            self.on_pairs(max(0, progress.pairs_done - self._done), max(0, progress.pairs_failed - self._failed))
        self._done, self._failed = max(self._done, progress.pairs_done), max(self._failed, progress.pairs_failed)
        if progress.shards.failed > self._failed_shards:
            self.table.add_event(
                self.job_id,
                "shard_failed",
                f"{progress.shards.failed - self._failed_shards} shard(s) failed after retries "
                f"({progress.shards.failed} of {progress.shards.total} failed)",
            )
            self._failed_shards = progress.shards.failed
        if progress.pairs_failed > self.last.pairs_failed:
            self.table.add_event(
                self.job_id, "pairs_failed", f"{progress.pairs_failed} pair(s) failed so far (rows with the error)"
            )
        self.last = progress
        now = time.monotonic()
        if force or now - self._written_at >= self.interval_s:
            self._written_at = now
            self.write(self.job_id, progress)
