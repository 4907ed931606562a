"""``/ui``: the dashboard, a static page and its script and style from ``service/ui`` (no build step, no CDN).

The page holds no data: its script reads the REST API with the token the user enters (kept in the browser's
session storage), so the dashboard has exactly the API's auth. A strict Content-Security-Policy allows only
this origin's script and style.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse, RedirectResponse

UI_DIR = Path(__file__).resolve().parents[2] / "ui"
ASSETS = {"index.html": "text/html", "app.js": "text/javascript", "style.css": "text/css"}
CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; img-src 'self' blob:; "
    "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)

router = APIRouter(include_in_schema=False)


def _asset(name: str) -> FileResponse:
    return FileResponse(UI_DIR / name, media_type=ASSETS[name], headers={"Content-Security-Policy": CSP})


@router.get("/")
def root() -> RedirectResponse:
    return RedirectResponse("/ui")


@router.get("/ui")
def page() -> FileResponse:
    return _asset("index.html")


@router.get("/ui/{name}")
def asset(name: str) -> FileResponse:
    if name not in ASSETS:
        raise HTTPException(404, f"no dashboard file {name!r}")
    return _asset(name)
