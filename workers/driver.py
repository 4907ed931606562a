"""The job driver: plan shards, run them on a fixed pool of labeler actors, retry, commit, publish the epoch.

``run_job(spec, job_id)`` runs on an already-connected Ray (``workers.cluster.connect``) and returns the final
``JobProgress``. In order:

1. plan: open the archive, select the pairs, cut them into shards with stable ids (``workers.shards``);
2. check that the scan cache root (``spec.cache``) takes writes, then claim the store epoch for this teacher and
   plan (a second job with another teacher is refused);
3. resume: shards with a commit record are done (from any earlier run of the job) and are not relabeled;
4. label: a fixed pool of actors, at most ``IN_FLIGHT_PER_ACTOR`` shards queued per actor (backpressure);
   a lost actor / node / worker is replaced and its shards retried with exponential backoff and jitter until
   ``spec.retry_deadline_s`` has passed since a shard's first failure (and at least ``spec.max_retries`` times): a
   deadline in time, so a loaded machine whose retries fail slowly does not give up sooner than a quick one; a
   per-pair failure is already a failed row and needs nothing here;
5. publish: when every shard is committed or failed, write the epoch manifest (and drop unlisted files); an
   object store unreachable through its per-request retries is retried here like a shard, so an outage of
   seconds at the end of a job does not fail a job whose shards are all committed.

Cancellation (``should_cancel()`` turning true) stops new shards, lets running ones finish, and publishes
nothing. Run it as a process too: ``python -m workers.driver --spec job.json --job-id J --address auto``
(the entrypoint for Ray Jobs; SIGTERM cancels).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pipeline.archives import Archive, open_archive
from pipeline.labeler.base import labeler_config
from pipeline.objstore import ObjectStoreUnavailableError, backoff_s
from pipeline.scan_cache import CacheCounters, check_writable
from schemas.jobs import JobProgress, JobSpec, JobState, ShardCounts
from schemas.label_store import CommitRecord
from workers.actors import ShardResult, ShardTask, labeler_actor_class
from workers.shards import JobPlan, plan_job
from workers.store import LabelStore, open_store

log = logging.getLogger(__name__)

IN_FLIGHT_PER_ACTOR = 2  # shards queued on one actor: one running, one ready to start
BACKOFF_BASE_S = 0.5  # first retry of a shard after about this long, then doubling (with jitter)
BACKOFF_MAX_S = 30.0
ACTOR_START_TIMEOUT_S = 600.0  # no actor ready for this long (nothing schedulable) fails the job
POLL_S = 0.5  # how often the driver checks cancellation while waiting
MAX_ERROR_CHARS = 2000


@dataclass
class JobReport:
    """The final progress plus what the driver saw (tests and benchmarks read it)."""

    progress: JobProgress
    workers: int = 0
    in_flight_bound: int = 0
    max_in_flight: int = 0
    resumed_shards: int = 0  # committed before this run started
    attempts: dict[int, int] = field(default_factory=dict)  # labeling calls sent this run, per shard
    replaced_actors: int = 0
    actor_seconds: float = 0.0  # time inside actors over the shards of this run
    wall_seconds: float = 0.0
    actor_names: list[str] = field(default_factory=list)
    # where the wall time goes: seconds from the job's start to the end of each phase, and each actor's start-up
    # (from its creation to ``ready()``: process, imports, models)
    phase_seconds: dict[str, float] = field(default_factory=dict)  # "planned", "first_dispatch", "labeled", "published"
    actor_ready_seconds: list[float] = field(default_factory=list)
    shard_seconds: dict[int, float] = field(default_factory=dict)  # time inside the actor, per shard labeled


def run_job(
    spec: JobSpec,
    job_id: str,
    on_progress: Callable[[JobProgress], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    num_workers: int | None = None,
) -> JobProgress:
    """Run a labeling job to the end (succeeded / failed / cancelled) and return its final progress."""
    return execute_job(spec, job_id, on_progress, should_cancel, num_workers).progress


def execute_job(
    spec: JobSpec,
    job_id: str,
    on_progress: Callable[[JobProgress], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    num_workers: int | None = None,
    actor_class: type | None = None,
) -> JobReport:
    """``run_job`` with the driver's report (pool size, in-flight maximum, attempts, time inside actors).

    ``actor_class``: a ``workers.actors.ShardLabeler`` subclass to run as the labeler actors (benchmarks)."""
    import ray

    if not ray.is_initialized():
        raise RuntimeError("Ray is not connected: call workers.cluster.connect(...) before running a job")
    run = _JobRun(spec, job_id, on_progress, should_cancel or (lambda: False), num_workers, actor_class)
    try:
        return run.execute()
    finally:
        run.stop_actors()


# ---- internals ---------------------------------------------------------------------------------------------


@dataclass
class _Slot:
    """One place in the actor pool; a replaced actor keeps the slot with the next generation."""

    index: int
    generation: int
    name: str
    handle: Any
    ready_ref: Any  # ObjectRef of handle.ready(), None once ready
    created: float = field(default_factory=time.monotonic)
    inflight: set[int] = field(default_factory=set)  # shard ids queued on this actor

    @property
    def ready(self) -> bool:
        return self.ready_ref is None


@dataclass(frozen=True)
class _Call:
    shard: int
    attempt: int
    slot: int
    generation: int


class _FatalJobError(Exception):
    """The job cannot go on (actors cannot start or keep dying); its actors are stopped, nothing is published."""


class _JobRun:
    def __init__(
        self,
        spec: JobSpec,
        job_id: str,
        on_progress: Callable[[JobProgress], None] | None,
        should_cancel: Callable[[], bool],
        num_workers: int | None,
        actor_class: type | None = None,
    ) -> None:
        self.spec, self.job_id, self.on_progress, self.should_cancel = spec, job_id, on_progress, should_cancel
        self.num_workers_requested, self.actor_class = num_workers, actor_class
        self.run_token = uuid.uuid4().hex[:8]
        self.slots: list[_Slot] = []
        self.calls: dict[Any, _Call] = {}  # ObjectRef -> call
        self.committed: dict[int, tuple[int, int]] = {}  # shard -> (rows, failed rows) of its commit record
        self.failed: dict[int, str] = {}
        # running sums over ``committed`` and ``failed``, so a progress update costs the same at any job size
        self.rows_done = self.rows_failed = self.pairs_lost = 0
        self.retries: dict[int, int] = {}
        self.replaced_since_commit = 0  # actor replacements since a shard last committed
        self.first_failure: dict[int, float] = {}  # shard -> monotonic time of its first transient failure
        self.next_attempt: dict[int, int] = {}
        self.queue: deque[int] = deque()
        self.waiting: dict[int, float] = {}  # shard -> monotonic time its retry may start
        self.report = JobReport(JobProgress(state="running"))
        self.pairs_this_run = 0
        self.cache = CacheCounters()  # scan-cache lookups of the shards labeled this run
        self.below_confidence: int | None = None  # counted when the epoch is published
        self.first_dispatch: float | None = None
        self.cancelling = False
        self.plan: JobPlan | None = None
        self.archive: Archive | None = None
        self.archive_ref: Any = None  # the planned archive in Ray's object store, shared by the actors

    # the job, top to bottom

    def execute(self) -> JobReport:
        start = time.monotonic()
        phases = self.report.phase_seconds
        try:
            store, plan = self.prepare()
            phases["planned"] = time.monotonic() - start
            if self.queue:
                self.start_actors()
                self.label(store, plan)
            phases["labeled"] = time.monotonic() - start
            if self.first_dispatch is not None:
                phases["first_dispatch"] = self.first_dispatch - start
            self.finish(store, plan)
            phases["published"] = time.monotonic() - start
        except Exception as error:  # a job-level failure: planning, the store, actors that cannot start
            if isinstance(error, _FatalJobError):
                log.error("job %s failed: %s", self.job_id, error)
            else:
                log.exception("job %s failed", self.job_id)
            self.report.progress = self.progress(state="failed", error=_short(f"{type(error).__name__}: {error}"))
            self.emit()
        self.report.wall_seconds = time.monotonic() - start
        return self.report

    def prepare(self) -> tuple[LabelStore, JobPlan]:
        """Plan the shards, claim the epoch, and find what earlier runs of the job committed."""
        spec = self.spec
        labeler_config(spec.labeler, spec.labeler_options)  # bad options fail here, before any actor starts
        self.archive = open_archive(spec.dataset, spec.archive_root, **spec.archive_options.given())
        self.plan = plan = plan_job(spec, self.archive)  # builds the index of every sequence once, for the job
        if spec.cache is not None:
            check_writable(spec.cache)  # an unusable cache root fails the job here, naming the root
        store = open_store(spec.store, create=True)
        store.claim_epoch(spec.epoch, spec.teacher.version, plan.fingerprint, self.job_id)
        for shard, record in store.commit_records(spec.epoch).items():
            if shard < len(plan.shards):
                self.commit(shard, record)
        self.report.resumed_shards = len(self.committed)
        for shard, attempts in store.attempts(spec.epoch).items():
            self.next_attempt[shard] = max(attempts) + 1
        self.queue.extend(s.shard_id for s in plan.shards if s.shard_id not in self.committed)
        self.emit()
        return store, plan

    def label(self, store: LabelStore, plan: JobPlan) -> None:
        """Dispatch shards to ready actors, collect results, retry failures, until nothing is left."""
        import ray

        last_ready = time.monotonic()
        while True:
            if not self.cancelling and self.should_cancel():
                self.cancelling = True
                self.emit()
            if not self.cancelling:
                self.dispatch(plan)
            if not self.calls and (self.cancelling or not (self.queue or self.waiting)):
                return
            if any(slot.ready for slot in self.slots):
                last_ready = time.monotonic()
            elif time.monotonic() - last_ready > ACTOR_START_TIMEOUT_S:
                raise _FatalJobError(
                    f"no labeler actor could start within {ACTOR_START_TIMEOUT_S:.0f} s; the cluster has "
                    f"{ray.cluster_resources()} and each actor needs {self.actor_resources()}"
                )
            refs = list(self.calls) + [slot.ready_ref for slot in self.slots if not slot.ready]
            if not refs:
                time.sleep(min(POLL_S, max(0.0, min(self.waiting.values(), default=0.0) - time.monotonic())))
                continue
            done, _ = ray.wait(refs, num_returns=1, timeout=self.wait_timeout())
            for ref in done:
                if ref in self.calls:
                    self.collect(ref)
                else:
                    self.actor_started(ref)

    def finish(self, store: LabelStore, plan: JobPlan) -> None:
        """Publish the epoch (unless cancelled) and set the final state."""
        if self.cancelling:
            self.report.progress = self.progress(state="cancelled")
            self.emit()
            return
        self.stop_actors()
        self.publish(store, plan)
        if self.failed:
            listed = "; ".join(f"shard {s}: {reason}" for s, reason in sorted(self.failed.items()))
            error = f"{len(self.failed)} of {len(plan.shards)} shards failed ({sorted(self.failed)}): {listed}"
            self.report.progress = self.progress(state="failed", error=_short(error))
        else:
            self.report.progress = self.progress(state="succeeded")
        self.emit()

    def publish(self, store: LabelStore, plan: JobPlan) -> None:
        """Write the manifest, drop unlisted files, count the rows below the confidence bar; retried like a shard
        (until ``spec.retry_deadline_s`` and ``spec.max_retries`` are both used up) while the object store stays
        unavailable through its own per-request retries. Every step is idempotent."""
        spec = self.spec
        first_failure: float | None = None
        retries = 0
        while True:
            try:
                manifest = store.write_manifest(spec.epoch, len(plan.shards), self.failed, spec.model_dump(mode="json"))
                if manifest.complete:
                    store.collect_garbage(spec.epoch)
                if spec.min_confidence > 0:
                    self.below_confidence = pairs_below_confidence(store, spec.epoch, spec.min_confidence)
                return
            except ObjectStoreUnavailableError as error:
                first_failure = first_failure or time.monotonic()
                if self.out_of_retries(retries, first_failure):
                    raise
                retries += 1
                delay = backoff_s(retries, BACKOFF_BASE_S, BACKOFF_MAX_S)
                log.warning("job %s: publishing retry %d in %.1f s (%s)", self.job_id, retries, delay, error)
                time.sleep(delay)

    def out_of_retries(self, retries: int, first_failure: float) -> bool:
        """Whether a shard or the publish step that failed ``retries`` times already gives up: both its retry
        deadline (from its first failure) and its ``max_retries`` are used up."""
        elapsed = time.monotonic() - first_failure
        return retries >= self.spec.max_retries and elapsed >= self.spec.retry_deadline_s

    # the actor pool

    def actor_resources(self) -> dict[str, int]:
        return {"GPU": 1, "CPU": 1} if self.spec.device.startswith("cuda") else {"CPU": 1}

    def start_actors(self) -> None:
        import ray

        n = self.num_workers_requested
        if n is None:
            resources = ray.cluster_resources()
            key = "GPU" if self.spec.device.startswith("cuda") else "CPU"
            n = int(resources.get(key, 0))
            if n < 1:
                raise _FatalJobError(f"the cluster has no {key} for labeler actors: {resources}")
        n = max(1, min(n, len(self.queue)))
        self.report.workers = n
        self.report.in_flight_bound = n * IN_FLIGHT_PER_ACTOR
        self.slots = [self.new_slot(i, 0) for i in range(n)]

    def new_slot(self, index: int, generation: int) -> _Slot:
        import ray

        name = f"caesar-labeler-{self.job_id}-{self.run_token}-{index}-{generation}"
        if self.archive_ref is None:
            self.archive_ref = ray.put(self.archive)  # the planned archive, indices included, for every actor
        actor = labeler_actor_class(self.spec, name=name, actor_class=self.actor_class)
        handle = actor.remote(self.spec, archive=self.archive_ref)
        self.report.actor_names.append(name)
        return _Slot(index, generation, name, handle, handle.ready.remote())

    def replace(self, index: int, generation: int, reason: str) -> None:
        """Swap a dead actor for a new one (once per death); its queued shards fail and are retried. Actors that keep
        dying with no shard committed in between fail the job; deaths spread over a long job's progress do not."""
        import ray

        slot = self.slots[index]
        if slot.generation != generation:
            return  # replaced already
        self.report.replaced_actors += 1
        self.replaced_since_commit += 1
        limit = len(self.slots) * (self.spec.max_retries + 2)
        if self.replaced_since_commit > limit:
            raise _FatalJobError(
                f"labeler actors keep dying ({self.replaced_since_commit} replaced since a shard last committed, "
                f"{self.report.replaced_actors} in all): {reason}"
            )
        log.warning("job %s: replacing labeler actor %s: %s", self.job_id, slot.name, _short(reason, 300))
        try:
            ray.kill(slot.handle, no_restart=True)
        except Exception:  # already gone with its node
            pass
        self.slots[index] = self.new_slot(index, generation + 1)

    def actor_started(self, ref: Any) -> None:
        import ray
        from ray.exceptions import RayActorError

        slot = next((s for s in self.slots if s.ready_ref is not None and s.ready_ref == ref), None)
        if slot is None:  # its slot was replaced meanwhile
            return
        try:
            ray.get(ref)
            slot.ready_ref = None
            self.report.actor_ready_seconds.append(time.monotonic() - slot.created)
        except RayActorError as error:
            if error.actor_init_failed:  # the models cannot load (bad checkpoint, options): not transient
                raise _FatalJobError(f"labeler actor failed to start: {_short(str(error))}") from None
            self.replace(slot.index, slot.generation, str(error))
        except Exception as error:
            self.replace(slot.index, slot.generation, f"{type(error).__name__}: {error}")

    def stop_actors(self) -> None:
        import ray

        for slot in self.slots:
            try:
                ray.kill(slot.handle, no_restart=True)
            except Exception:
                pass
        self.slots = []

    # shards

    def dispatch(self, plan: JobPlan) -> None:
        now = time.monotonic()
        for shard in [s for s, at in self.waiting.items() if at <= now]:
            del self.waiting[shard]
            self.queue.appendleft(shard)
        for slot in sorted((s for s in self.slots if s.ready), key=lambda s: len(s.inflight)):
            while self.queue and len(slot.inflight) < IN_FLIGHT_PER_ACTOR:
                shard = self.queue.popleft()
                attempt = self.next_attempt.get(shard, 0)
                self.next_attempt[shard] = attempt + 1
                task = ShardTask(self.job_id, shard, attempt, plan.shard(shard).pairs)
                self.calls[slot.handle.label_shard.remote(task)] = _Call(shard, attempt, slot.index, slot.generation)
                slot.inflight.add(shard)
                self.report.attempts[shard] = self.report.attempts.get(shard, 0) + 1
                self.first_dispatch = self.first_dispatch or time.monotonic()
        self.report.max_in_flight = max(self.report.max_in_flight, len(self.calls))

    def collect(self, ref: Any) -> None:
        import ray

        call = self.calls.pop(ref)
        slot = self.slots[call.slot]
        if slot.generation == call.generation:
            slot.inflight.discard(call.shard)
        try:
            result: ShardResult = ray.get(ref)
        except Exception as error:
            self.shard_failed(call, error)
            return
        self.commit(call.shard, result.record)
        if result.labeled:
            self.pairs_this_run += len(self.plan_pairs(call.shard))
            self.report.actor_seconds += result.seconds
            self.report.shard_seconds[call.shard] = result.seconds
            self.cache.hits += result.cache.hits
            self.cache.misses += result.cache.misses
            self.cache.replaced += result.cache.replaced
        self.emit()

    def shard_failed(self, call: _Call, error: Exception) -> None:
        kind = _classify(error)
        reason = f"{type(error).__name__}: {error}"
        if kind == "actor":
            self.replace(call.slot, call.generation, reason)
        if kind == "deterministic":
            self.fail(call.shard, _short(reason, 500))
            self.emit()
            return
        first_failure = self.first_failure.setdefault(call.shard, time.monotonic())
        retries = self.retries.get(call.shard, 0)
        if self.out_of_retries(retries, first_failure):
            elapsed = time.monotonic() - first_failure
            self.fail(call.shard, _short(f"gave up after {retries + 1} attempts over {elapsed:.0f} s: {reason}", 500))
            self.emit()
            return
        retries += 1
        self.retries[call.shard] = retries
        delay = backoff_s(retries, BACKOFF_BASE_S, BACKOFF_MAX_S)
        log.warning("job %s: shard %d retry %d in %.1f s (%s)", self.job_id, call.shard, retries, delay, reason[:200])
        self.waiting[call.shard] = time.monotonic() + delay

    def commit(self, shard: int, record: CommitRecord) -> None:
        previous = self.committed.get(shard)
        if previous is not None:
            self.rows_done -= previous[0]
            self.rows_failed -= previous[1]
        self.committed[shard] = (record.rows, record.n_failed)  # not the record: the driver's memory stays small
        self.replaced_since_commit = 0
        self.rows_done += record.rows
        self.rows_failed += record.n_failed

    def fail(self, shard: int, reason: str) -> None:
        if shard not in self.failed:
            self.pairs_lost += len(self.plan_pairs(shard))
        self.failed[shard] = reason

    def plan_pairs(self, shard: int) -> tuple[Any, ...]:
        assert self.plan is not None
        return self.plan.shard(shard).pairs

    def wait_timeout(self) -> float:
        timeout = POLL_S
        if self.waiting:
            timeout = min(timeout, max(0.0, min(self.waiting.values()) - time.monotonic()))
        return timeout

    # progress

    def progress(self, state: JobState | None = None, error: str = "") -> JobProgress:
        plan_shards = len(self.plan.shards) if self.plan else 0
        running = len({c.shard for c in self.calls.values()})  # bounded by the in-flight limit
        counts = ShardCounts(
            pending=max(0, plan_shards - len(self.committed) - len(self.failed) - running),
            running=running,
            committed=len(self.committed),
            failed=len(self.failed),
        )
        total = self.plan.num_pairs if self.plan else 0
        done, failed_rows = self.rows_done, self.rows_failed
        elapsed = time.monotonic() - self.first_dispatch if self.first_dispatch else 0.0
        rate = self.pairs_this_run / elapsed if elapsed > 0 else 0.0
        remaining = max(0, total - done - self.pairs_lost)
        if state is None:
            state = "cancelling" if self.cancelling else "running"
        return JobProgress(
            state=state,
            shards=counts,
            pairs_total=total,
            pairs_done=done,
            pairs_failed=failed_rows,
            pairs_per_second=rate,
            eta_seconds=(remaining / rate if rate > 0 else None) if remaining else 0.0,
            cache_hits=self.cache.hits,
            cache_misses=self.cache.misses,
            cache_replaced=self.cache.replaced,
            pairs_below_confidence=self.below_confidence,
            error=error,
        )

    def emit(self) -> None:
        if self.report.progress.state not in ("succeeded", "failed", "cancelled"):
            self.report.progress = self.progress()
        if self.on_progress is not None:
            try:
                self.on_progress(self.report.progress)
            except Exception:  # a broken progress sink must not stop the job
                log.exception("job %s: on_progress failed", self.job_id)


def pairs_below_confidence(store: LabelStore, epoch: int, threshold: float) -> int:
    """ok rows of the published epoch whose label confidence is below ``threshold`` (what the trainer would skip
    with --min-confidence); counted over the manifest's files, so a resumed job counts every shard."""
    query = "SELECT count(*) FROM pairs WHERE epoch = ? AND status = 'ok' AND confidence < ?"
    [(below,)] = store.connect().execute(query, [epoch, threshold]).fetchall()
    return int(below)


def _classify(error: Exception) -> str:
    """'actor' (its actor is gone: replace and retry), 'transient' (retry) or 'deterministic' (give up)."""
    from ray import exceptions as rx

    if isinstance(error, rx.RayTaskError):
        cause = error.cause if isinstance(error.cause, BaseException) else None
        if isinstance(cause, OSError | MemoryError | TimeoutError | ObjectStoreUnavailableError):
            return "transient"  # e.g. a network filesystem hiccup, or a bucket unreachable through its retries
        return "deterministic"
    if isinstance(error, rx.RayActorError | rx.WorkerCrashedError | rx.NodeDiedError | rx.OutOfMemoryError):
        return "actor"
    if isinstance(error, rx.LocalRayletDiedError):
        return "actor"
    if isinstance(error, rx.ObjectLostError | rx.ObjectStoreFullError | rx.OutOfDiskError | rx.RaySystemError):
        return "transient"
    return "deterministic"


def _short(text: str, limit: int = MAX_ERROR_CHARS) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def main(argv: list[str] | None = None) -> int:
    """``python -m workers.driver --spec job.json --job-id J [--address auto] [--num-workers N]``.

    Prints one JSON progress line per update; exit code 0 succeeded, 1 failed, 2 cancelled (SIGTERM cancels).
    """
    from workers.cluster import connect

    parser = argparse.ArgumentParser(prog="python -m workers.driver", description=main.__doc__)
    parser.add_argument("--spec", required=True, help="JSON file of a JobSpec")
    parser.add_argument("--job-id", required=True)
    parser.add_argument("--address", default="auto", help="'local', 'auto', '<head>:6379' or 'ray://<head>:10001'")
    parser.add_argument("--num-workers", type=int, default=None)
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of a local Ray (--address local)")
    args = parser.parse_args(argv)
    with open(args.spec) as f:
        spec = JobSpec.model_validate_json(f.read())
    cancel = {"requested": False}

    def on_term(signum: int, frame: Any) -> None:
        cancel["requested"] = True

    signal.signal(signal.SIGTERM, on_term)
    if args.address == "local":
        connect("local", num_cpus=args.num_cpus)
    else:
        connect(args.address)

    def show(progress: JobProgress) -> None:
        print(json.dumps(progress.model_dump(mode="json")), flush=True)

    final = run_job(spec, args.job_id, show, lambda: cancel["requested"], args.num_workers)
    return {"succeeded": 0, "cancelled": 2}.get(final.state, 1)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(main())
