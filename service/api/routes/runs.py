"""``/runs``: the training runs (``caesar train`` output folders, found by their ``loop.json``) under the store
roots: each run's epochs table, and the PNG plots the loop writes."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Literal, get_args

from fastapi import APIRouter, HTTPException
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict

from service.api.deps import Context
from service.stores import PathNotAllowed, resolve_under, store_name

LOOP_STATE = "loop.json"  # pipeline.student.loop.LOOP_STATE (not imported: it pulls in torch)
Plot = Literal["rr_per_bin.png", "average_rank.png", "label_inlier_ratio.png", "validation_recall.png"]
PLOTS: tuple[str, ...] = get_args(Plot)
_RUN_DEPTH = 3  # how deep under a store root a run folder may lie (0: the root itself)
Value = str | int | float | bool | None


class RunSummary(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    path: str
    epochs: int  # finished epochs
    updated_at: float  # loop.json's modification time (Unix seconds)


class RunList(BaseModel):
    model_config = ConfigDict(extra="forbid")
    runs: list[RunSummary]


class RunEpochs(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    records: list[dict[str, Value]]  # one per finished epoch (pipeline.student.loop.EpochRecord); NaN -> null
    plots: list[str]  # the PNGs present (the loop writes them after its evaluation)


def _records(path: Path) -> list[dict[str, Value]] | None:
    """The run's finished epochs; None when its loop.json cannot be read (half-written, or not the loop's)."""
    try:
        rows = json.loads((path / LOOP_STATE).read_text())["records"]
        return [{k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in r.items()} for r in rows]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def _run(roots: tuple[Path, ...], name: str) -> Path:
    try:
        path = resolve_under(roots, name, must_exist=True, what="run")
    except PathNotAllowed as error:
        raise HTTPException(404, str(error)) from None
    if not (path / LOOP_STATE).is_file():
        raise HTTPException(404, f"{name!r} is not a training run (no {LOOP_STATE})")
    return path


router = APIRouter(prefix="/runs", tags=["runs"])
RunName = Annotated[str, PathParam(min_length=1, max_length=1024, description="run name (GET /runs)")]
EPOCHS_LINK = {"GetRunEpochs": {"operationId": "run_epochs", "parameters": {"name": "$response.body#/runs/0/name"}}}


@router.get("", response_model=RunList, responses={200: {"description": "the runs", "links": EPOCHS_LINK}})
def list_runs(context: Context) -> RunList:
    """Training runs under the store roots, most recently updated first."""
    roots = context.settings.store_roots
    found: dict[Path, RunSummary] = {}
    for root in roots:
        for depth in range(_RUN_DEPTH + 1):
            for state in sorted(root.glob("/".join(["*"] * depth + [LOOP_STATE]))):
                folder = state.parent.resolve()
                if folder in found or not any(folder.is_relative_to(r) for r in roots):
                    continue
                records = _records(folder)
                if records is not None:
                    found[folder] = RunSummary(
                        name=store_name(roots, folder), path=str(folder), epochs=len(records),
                        updated_at=state.stat().st_mtime,
                    )  # fmt: skip
    return RunList(runs=sorted(found.values(), key=lambda r: -r.updated_at))


@router.get("/{name:path}/epochs", response_model=RunEpochs, responses={404: {"description": "no such run"}})
def run_epochs(name: RunName, context: Context) -> RunEpochs:
    """The run's epochs table (what ``loop.json`` holds) and which of its plots exist."""
    path = _run(context.settings.store_roots, name)
    records = _records(path)
    if records is None:
        raise HTTPException(404, f"run {name!r}: its {LOOP_STATE} cannot be read")
    return RunEpochs(name=name, records=records, plots=[p for p in PLOTS if (path / p).is_file()])


@router.get(
    "/{name:path}/plots/{plot}",
    response_class=FileResponse,
    responses={200: {"content": {"image/png": {}}, "description": "the PNG"}, 404: {"description": "no such plot"}},
)
def run_plot(name: RunName, plot: Plot, context: Context) -> FileResponse:
    """One of the run's plots: RR per distance bin, AR before / after SATR, tIR over epochs."""
    path = _run(context.settings.store_roots, name) / plot
    if not path.is_file():
        raise HTTPException(404, f"run {name!r} has no {plot} yet (written after the loop's evaluation)")
    return FileResponse(path, media_type="image/png")
