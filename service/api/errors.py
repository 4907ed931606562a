"""A 405 whose ``Allow`` lists every method of the path (Starlette names only the route that matched first)."""

from __future__ import annotations

from collections.abc import Sequence

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from starlette.routing import BaseRoute, Match


class MethodNotAllowed:
    """The app's 405 handler, over the routes of its routers."""

    def __init__(self, routers: Sequence[APIRouter]) -> None:
        self.routes: list[BaseRoute] = [route for router in routers for route in router.routes]

    def __call__(self, request: Request, _: Exception) -> JSONResponse:
        methods: set[str] = set()
        for route in self.routes:
            if route.matches(request.scope)[0] != Match.NONE:
                methods |= getattr(route, "methods", None) or set()
        allow = ", ".join(sorted(methods))
        return JSONResponse({"detail": "Method Not Allowed"}, status_code=405, headers={"Allow": allow})
