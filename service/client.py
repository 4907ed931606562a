"""A small HTTP client of the labeling service, and the loop's ``label_epoch`` that goes through it."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import httpx

from schemas.jobs import TERMINAL_STATES, JobSpec


class ServiceError(RuntimeError):
    """The service refused a request or could not be reached; the message carries its answer."""


class ServiceClient:
    def __init__(self, url: str, token: str | None, timeout_s: float = 30.0) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.url = url.rstrip("/")
        self.http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout_s)

    def close(self) -> None:
        self.http.close()

    def _json(self, response: httpx.Response) -> dict[str, Any]:
        if not response.is_success:
            raise ServiceError(
                f"{response.request.method} {response.request.url}: {response.status_code} {response.text}"
            )
        body: dict[str, Any] = response.json()
        return body

    def submit(self, spec: JobSpec, idempotency_key: str | None = None) -> dict[str, Any]:
        """The job (new, or the existing one for the same key)."""
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        try:
            return self._json(self.http.post("/jobs", json=spec.model_dump(mode="json"), headers=headers))
        except httpx.HTTPError as error:
            raise ServiceError(f"cannot reach the service at {self.url}: {error}") from error

    def job(self, job_id: str) -> dict[str, Any]:
        try:
            return self._json(self.http.get(f"/jobs/{job_id}"))
        except httpx.HTTPError as error:
            raise ServiceError(f"cannot reach the service at {self.url}: {error}") from error

    def wait(
        self, job_id: str, poll_s: float = 1.0, on_update: Callable[[dict[str, Any]], None] | None = None
    ) -> dict[str, Any]:
        """Poll until the job is succeeded, failed or cancelled; returns its last state."""
        while True:
            job = self.job(job_id)
            if on_update is not None:
                on_update(job)
            if job["state"] in TERMINAL_STATES:
                return job
            time.sleep(poll_s)


def service_labeling(base: JobSpec, url: str, token: str | None) -> Callable[..., Any]:
    """A ``label_epoch`` for the loop that submits each epoch's job to the service and waits for it."""
    from workers.training import epoch_job, epoch_job_id, epoch_labels

    client = ServiceClient(url, token)

    def label_epoch(request: Any) -> Any:
        start = time.perf_counter()
        job = client.submit(epoch_job(base, request), idempotency_key=epoch_job_id(request))
        final = client.wait(job["id"])
        if final["state"] != "succeeded":
            raise ServiceError(f"labeling epoch {request.epoch} ended {final['state']}: {final.get('error', '')}")
        return epoch_labels(base.store, request.epoch, time.perf_counter() - start)

    return label_epoch
