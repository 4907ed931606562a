"""The service's Prometheus metrics: jobs by state (read at scrape time), pairs labeled, request latency."""

from __future__ import annotations

import time
from collections.abc import Iterator

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.jobs import JobTable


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


class LatencyMiddleware:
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
