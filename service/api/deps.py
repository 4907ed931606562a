"""What every route depends on: the service's context (settings, job table, runner, metrics) and the token check.

Auth is attached per router when the app is assembled (``guarded``), so the OpenAPI document declares the
bearer scheme and its 401 / 403 on exactly the routes that enforce it.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.api.metrics import ServiceMetrics
from service.job_runner import JobRunner
from service.jobs import JobTable
from service.settings import Settings


@dataclass
class ServiceContext:
    settings: Settings
    table: JobTable
    runner: JobRunner
    metrics: ServiceMetrics


def get_context(request: Request) -> ServiceContext:
    context: ServiceContext = request.app.state.caesar
    return context


Context = Annotated[ServiceContext, Depends(get_context)]
_bearer = HTTPBearer(auto_error=False, description="the service token (CAESAR_TOKEN)")
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


def require_token(context: Context, credentials: Credentials) -> None:
    """401 without a bearer token, 403 with a wrong one."""
    expected = context.settings.token
    if expected is None:  # guarded() attaches this only when a token is configured
        return
    if credentials is None or credentials.scheme.lower() != "bearer":
        raise HTTPException(401, "missing bearer token", headers={"WWW-Authenticate": "Bearer"})
    if not secrets.compare_digest(credentials.credentials.encode(), expected.encode()):
        raise HTTPException(403, "invalid bearer token")


def guarded(enabled: bool) -> dict[str, Any]:
    """``include_router`` arguments: the token check and its documented answers when ``enabled``, else none."""
    if not enabled:
        return {}
    return {
        "dependencies": [Depends(require_token)],
        "responses": {401: {"description": "missing bearer token"}, 403: {"description": "wrong bearer token"}},
    }
