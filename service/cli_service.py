"""The service's commands: ``caesar serve``, ``caesar label``, ``caesar jobs`` and ``caesar store stats``.

``label`` submits a job to a running service (``--url``, ``--token``) and follows it with a progress bar, or
runs it in this process with ``--local`` (a local Ray, no service). Heavy imports stay inside the commands.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from service.cli_common import (
    EXIT_FAILED_ROWS,
    EXIT_JOB_FAILED,
    DatasetOpt,
    DeviceOpt,
    LabelerOpt,
    SeedOpt,
    SmallOpt,
    bad_input,
    folder_reader_options,
    parse_options,
    refused_as,
)

if TYPE_CHECKING:
    import httpx

    from schemas.jobs import JobProgress, JobSpec

DEFAULT_URL = "http://127.0.0.1:8000"
FIRST_REASONS = 3  # failed rows a finished job's summary names
UrlOpt = Annotated[str, typer.Option(envvar="CAESAR_URL", help="base URL of the service")]
TokenOpt = Annotated[
    str | None, typer.Option(envvar="CAESAR_TOKEN", help="bearer token of the service (env CAESAR_TOKEN)")
]

store_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None, help="label stores: statistics")


def register(app: typer.Typer) -> None:
    """Add the service's commands to the ``caesar`` app."""
    app.command()(serve)
    app.command()(folder_reader_options(label))
    app.command()(jobs)
    app.add_typer(store_app, name="store", help="label stores: statistics of a committed epoch")


def serve(
    host: Annotated[str, typer.Option(help="interface to bind")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=1, max=65535, help="TCP port to listen on")] = 8000,
    log_level: Annotated[str, typer.Option(help="uvicorn log level")] = "info",
) -> None:
    """Run the REST service (one process: it owns the job table and drives the jobs; settings from CAESAR_*)."""
    import uvicorn

    from service.app import create_app
    from service.settings import Settings, SettingsError

    try:
        settings = Settings.from_env()
    except SettingsError as error:
        bad_input(error, "CAESAR_* environment")
    # one worker on purpose: a second would be a second driver and a second writer of the job table
    uvicorn.run(create_app(settings), host=host, port=port, log_level=log_level, workers=1)


def label(
    archive_root: Annotated[str, typer.Option(help="archive root (under one of the service's data roots)")],
    store: Annotated[str, typer.Option(help="label store: a name under the store roots, or a path")],
    teacher_version: Annotated[str, typer.Option(help="name of the teacher (stored in every row)")],
    dataset: DatasetOpt = "kitti",
    epoch: Annotated[int, typer.Option(min=0, help="store epoch the rows are published as")] = 0,
    teacher_checkpoint: Annotated[str | None, typer.Option(help="FCGF checkpoint; default: random init")] = None,
    small: SmallOpt = False,
    labeler: LabelerOpt = "caesar",
    option: Annotated[
        list[str] | None, typer.Option("--option", "-o", help="labeler option KEY=VALUE (value parsed as JSON)")
    ] = None,
    segmenter: Annotated[str | None, typer.Option(help="segmenter name (F_sem), e.g. unet")] = None,
    segmenter_checkpoint: Annotated[str | None, typer.Option(help="segmenter checkpoint")] = None,
    pairs_file: Annotated[
        Path | None,
        typer.Option(
            "--pairs",
            exists=True,
            dir_okay=False,
            help="CSV with sequence,source,target (frame ids): label exactly these pairs (--split, --sequences, "
            "--i-max and --stride then do not apply)",
        ),
    ] = None,
    split: Annotated[
        str | None, typer.Option(help="archive split of the pairs (default: train; folder archives have none)")
    ] = None,
    sequences: Annotated[str | None, typer.Option(help="comma-separated sequences (overrides --split)")] = None,
    i_max: Annotated[int, typer.Option(min=1, help="largest frame interval of training pairs")] = 1,
    stride: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="a training pair starts every this many frames (default: EYOC's 11 on KITTI and folders, 8 key "
            "frames on nuScenes)",
        ),
    ] = None,
    max_pairs: Annotated[int | None, typer.Option(min=1, help="label only the first N pairs")] = None,
    shard_size: Annotated[int, typer.Option(min=1, help="pairs per shard (one Ray task, one SATR batch)")] = 8,
    device: DeviceOpt = "cpu",
    seed: SeedOpt = 0,
    min_confidence: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="report the pairs whose label confidence is below this")
    ] = 0.0,
    url: UrlOpt = DEFAULT_URL,
    token: TokenOpt = None,
    idempotency_key: Annotated[str | None, typer.Option(help="same key, same job (default: the spec's hash)")] = None,
    local: Annotated[bool, typer.Option(help="run in this process on a local Ray instead of a service")] = False,
    workers: Annotated[int | None, typer.Option(min=1, help="labeler actors (--local)")] = None,
    wait: Annotated[bool, typer.Option(help="follow the job until it ends")] = True,
    folder: dict[str, Any] | None = None,
) -> None:
    """Label the pairs of an archive into a store epoch: through the service, or here with --local.

    Exit codes: 0 every pair ok, 3 the job finished with failed rows, 1 the job failed, 2 bad input.
    """
    if split is not None and dataset == "folder":
        bad_input("folder archives have no splits; choose with --sequences or --pairs", "--split")
    selection: dict[str, Any] = {"max_pairs": max_pairs}
    if pairs_file is not None:
        selection["listed"] = _listed_pairs(pairs_file)
    else:
        selection |= {"sequences": _csv(sequences), "i_max": i_max, "stride": stride, "seed": seed}
        selection["split"] = None if dataset == "folder" else (split or "train")
    spec = _spec(
        dataset=dataset,
        archive_root=archive_root,
        archive_options=folder or {},
        pairs=selection,
        teacher={"version": teacher_version, "checkpoint": teacher_checkpoint, "small": small},
        segmenter=None if segmenter is None else {"name": segmenter, "checkpoint": segmenter_checkpoint},
        labeler=labeler,
        labeler_options=parse_options(option, "--option"),
        store=store,
        epoch=epoch,
        shard_size=shard_size,
        device=device,
        min_confidence=min_confidence,
    )
    local_or_remote = (
        _label_locally(spec, workers) if local else _label_remotely(spec, url, token, idempotency_key, wait)
    )
    final, reasons = local_or_remote
    if final is None:
        return
    if max_pairs is not None and final.pairs_total < max_pairs:
        typer.echo(f"the selection gave {final.pairs_total} pairs, fewer than --max-pairs {max_pairs}")
    if final.state != "succeeded":
        raise typer.Exit(EXIT_JOB_FAILED)
    if final.pairs_failed:
        typer.echo(
            f"{final.pairs_failed} of {final.pairs_total} pairs failed" + ("; first reasons:" if reasons else "")
        )
        for reason in reasons:
            typer.echo(f"  {reason}")
        if not reasons:
            typer.echo(f"  their reasons: caesar store stats {spec.store} --epoch {spec.epoch}")
        raise typer.Exit(EXIT_FAILED_ROWS)


def _listed_pairs(path: Path) -> list[dict[str, Any]]:
    """``--pairs``: the CSV's pairs as the job spec lists them; a bad file is bad input naming its line."""
    from pipeline.pairs import PairSelectionError, read_pairs_csv

    with refused_as("--pairs", PairSelectionError, UnicodeDecodeError):
        listed = read_pairs_csv(path)
    if not listed:
        bad_input(f"{path}: no pairs listed", "--pairs")
    return [{"sequence": p.sequence, "source": p.source, "target": p.target} for p in listed]


def jobs(
    url: UrlOpt = DEFAULT_URL,
    token: TokenOpt = None,
    state: Annotated[str | None, typer.Option(help="only jobs in this state")] = None,
    limit: Annotated[int, typer.Option(min=1, max=1000, help="list at most this many jobs")] = 50,
) -> None:
    """List the service's jobs, newest first."""
    params: dict[str, Any] = {"limit": limit} | ({"state": state} if state else {})
    with _client(url, token) as client:
        found = _checked(client.get("/jobs", params=params))["jobs"]
    typer.echo(f"{'id':<16}  {'state':<10}  {'pairs':>11}  {'failed':>6}  {'store':<28}  created")
    for job in found:
        pairs = f"{job['pairs_done']}/{job['pairs_total']}"
        typer.echo(
            f"{job['id']:<16}  {job['state']:<10}  {pairs:>11}  {job['pairs_failed']:>6}  "
            f"{_tail(job['spec']['store'], 28):<28}  {job['created_at'][:19]}"
        )


@store_app.command("stats")
def store_stats(
    store: Annotated[str, typer.Argument(help="the store: a folder, or a bucket URI (s3://bucket/labels)")],
    epoch: Annotated[int, typer.Option(min=0, help="committed epoch")],
    as_json: Annotated[bool, typer.Option("--json", help="print the statistics as JSON")] = False,
    failed_limit: Annotated[int, typer.Option(min=0, help="failed pairs to list")] = 20,
) -> None:
    """Counts by status and distance bin, quantiles of inlier ratio, AR and label confidence, failed pairs."""
    from pipeline import objstore
    from service.stores import LOW_CONFIDENCE, StoreNotFound, epoch_stats

    if not objstore.is_remote(store) and not Path(store).is_dir():
        bad_input(f"{store}: no such folder", "STORE")
    try:
        stats = epoch_stats(objstore.normalize(store), store, epoch, failed_limit)
    except StoreNotFound as error:
        bad_input(error, "STORE/--epoch")
    if as_json:
        typer.echo(stats.model_dump_json(indent=1))
        return
    typer.echo(
        f"store {store}, epoch {epoch}, teacher {', '.join(stats.teacher_versions)}: {stats.pairs} pairs, "
        f"{stats.bytes / 1e6:.2f} MB on disk"
    )
    typer.echo("status: " + ", ".join(f"{k} {v}" for k, v in sorted(stats.by_status.items())))
    typer.echo(
        f"{'distance (m)':<14}{'pairs':>7}{'ok':>7}{'failed':>8}{'median inlier':>15}{'median conf':>13}"
        f"{f'conf < {LOW_CONFIDENCE}':>12}"
    )
    for row in stats.by_distance:
        median = "-" if row.gt_inlier_ratio_median is None else f"{row.gt_inlier_ratio_median:.3f}"
        confidence = "-" if row.confidence_median is None else f"{row.confidence_median:.3f}"
        failed = row.total - row.by_status.get("ok", 0)
        typer.echo(
            f"{row.bin:<14}{row.total:>7}{row.by_status.get('ok', 0):>7}{failed:>8}{median:>15}{confidence:>13}"
            f"{row.low_confidence:>12}"
        )
    levels = " ".join(f"q{round(q * 100):02d}" for q in stats.quantile_levels)
    typer.echo(f"{'quantiles':<16}{levels}")
    for column, values in stats.quantiles.items():
        typer.echo(f"{column:<16}" + ("-" if values is None else " ".join(f"{v:.3f}" for v in values)))
    for pair in stats.failed_pairs:
        typer.echo(f"failed {pair.pair_id} ({pair.sequence} {pair.source}->{pair.target}): {pair.error}")
    if stats.failed_total > len(stats.failed_pairs):
        typer.echo(f"... {stats.failed_total - len(stats.failed_pairs)} more failed pairs")


@store_app.command("compact")
def store_compact(
    store: Annotated[str, typer.Argument(help="the store: a folder, or a bucket URI (s3://bucket/labels)")],
    epoch: Annotated[int, typer.Option(min=0, help="committed, complete epoch")],
    max_file_mb: Annotated[float, typer.Option(min=1, help="largest compacted file, MB of Parquet")] = 256,
    grace_s: Annotated[
        float, typer.Option(min=0, help="keep the replaced shard files this long for readers that listed them")
    ] = 3600,
) -> None:
    """Rewrite an epoch's shard files into a few large files (fast statistics and reads); a second run after the
    grace period removes the replaced shard files."""
    from pipeline import objstore
    from workers.compaction import compact_epoch, remove_retired
    from workers.store import StoreError, open_store

    with refused_as("STORE/--epoch", StoreError):
        label_store = open_store(objstore.normalize(store))
        result = compact_epoch(label_store, epoch, max_file_bytes=int(max_file_mb * 2**20))
        removed = remove_retired(label_store, epoch, grace_s)
    typer.echo(
        f"store {store}, epoch {epoch}: {result.files_before} files -> {result.files_after} "
        f"({result.rows} rows, {result.bytes_after / 1e6:.1f} MB) in {result.seconds:.1f} s; "
        f"{len(removed)} replaced shard files removed"
    )


# -- helpers -----------------------------------------------------------------------------------------------------
def _spec(**fields: Any) -> JobSpec:
    from pydantic import ValidationError

    from schemas.jobs import JobSpec

    with refused_as(None, ValidationError):  # one line: each field of the job spec with its problem
        return JobSpec.model_validate(fields)


def _csv(value: str | None) -> tuple[str, ...]:
    return tuple(s.strip() for s in value.split(",") if s.strip()) if value else ()


def _tail(text: str, width: int) -> str:
    return text if len(text) <= width else "..." + text[-(width - 3) :]


def _client(url: str, token: str | None) -> httpx.Client:
    import httpx

    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.Client(base_url=url, headers=headers, timeout=30.0)


def _checked(response: httpx.Response) -> dict[str, Any]:
    """The JSON body of a 2xx response; anything else is a usage error with the service's message."""
    if response.is_success:
        body: dict[str, Any] = response.json()
        return body
    try:
        detail = response.json().get("detail", response.text)
    except ValueError:
        detail = response.text
    if isinstance(detail, list):  # validation errors: name the fields
        detail = "; ".join(f"{'.'.join(str(p) for p in d.get('loc', []))}: {d.get('msg', '')}" for d in detail)
    bad_input(f"the service answered {response.status_code}: {detail}")


def _label_remotely(
    spec: JobSpec, url: str, token: str | None, key: str | None, wait: bool
) -> tuple[JobProgress | None, list[str]]:
    """Submit the job and follow it: its final progress (None without --wait) and the first failed rows."""
    import httpx

    from schemas.jobs import TERMINAL_STATES, JobProgress

    headers = {"Idempotency-Key": key} if key else {}
    try:
        with _client(url, token) as client:
            response = client.post("/jobs", json=spec.model_dump(mode="json"), headers=headers)
            job = _checked(response)
            verb = "submitted" if response.status_code == 201 else "already exists:"
            typer.echo(f"job {verb} {job['id']} ({url}/jobs/{job['id']})")
            if not wait:
                return None, []
            with _bar() as bar:
                while True:
                    _update_bar(bar, job["pairs_total"], job["pairs_done"], job["state"], job["pairs_failed"])
                    if job["state"] in TERMINAL_STATES:
                        break
                    time.sleep(1.0)
                    job = _checked(client.get(f"/jobs/{job['id']}"))
            reasons = []
            if job["pairs_failed"]:
                stats = client.get(f"/stores/{spec.store}/epochs/{spec.epoch}/stats")
                reasons = _first_reasons(stats.json()["failed_pairs"]) if stats.is_success else []
    except httpx.HTTPError as error:
        bad_input(f"cannot reach the service at {url}: {error}", "--url")
    fields = {k: job[k] for k in ("shards", "pairs_total", "pairs_done", "pairs_failed", "error")}
    final = JobProgress.model_validate(fields | {"state": job["state"]})
    _report(final, job["id"])
    return final, reasons


def _first_reasons(failed_pairs: list[dict[str, Any]]) -> list[str]:
    """The first failed rows of an epoch as ``pair_id: reason`` lines."""
    return [f"{p['pair_id']}: {p['error']}" for p in failed_pairs[:FIRST_REASONS]]


def _label_locally(spec: JobSpec, workers: int | None) -> tuple[JobProgress, list[str]]:
    """Run the job on a local Ray: its final progress and the first failed rows."""
    import uuid

    from pipeline.archives import ArchiveError, open_archive
    from pipeline.pairs import PairSelectionError
    from workers import cluster, driver
    from workers.shards import select_pairs

    with refused_as("--archive-root/--pairs", ArchiveError, PairSelectionError):  # before Ray starts
        select_pairs(spec, open_archive(spec.dataset, spec.archive_root, **spec.archive_options.given()))
    cpus = os.environ.get("CAESAR_RAY_NUM_CPUS")
    cluster.connect("local", num_cpus=int(cpus) if cpus else None)
    job_id = f"local-{spec.spec_hash()[:8]}-{uuid.uuid4().hex[:6]}"
    try:
        with _bar() as bar:

            def show(progress: JobProgress) -> None:
                _update_bar(bar, progress.pairs_total, progress.pairs_done, progress.state, progress.pairs_failed)

            final = driver.run_job(spec, job_id, on_progress=show, num_workers=workers)
            show(final)
    finally:
        cluster.shutdown()
    _report(final, job_id)
    reasons = []
    if final.pairs_failed:
        from pipeline import objstore
        from service.stores import epoch_stats

        stats = epoch_stats(objstore.normalize(spec.store), spec.store, spec.epoch, FIRST_REASONS)
        reasons = _first_reasons([p.model_dump() for p in stats.failed_pairs])
    return final, reasons


def _bar() -> Any:
    from tqdm import tqdm

    return tqdm(total=0, unit="pair", desc="queued", dynamic_ncols=True)


def _update_bar(bar: Any, total: int, done: int, state: str, failed: int) -> None:
    if total and bar.total != total:
        bar.total = total
    bar.set_description(state)
    bar.set_postfix(failed=failed, refresh=False)
    bar.update(max(0, done - bar.n))


def _report(final: JobProgress, job_id: str) -> None:
    typer.echo(
        f"job {job_id}: {final.state}, {final.pairs_done}/{final.pairs_total} pairs "
        f"({final.pairs_failed} failed rows, {final.shards.failed} failed shards)"
        + ("" if final.pairs_below_confidence is None else f", {final.pairs_below_confidence} below confidence")
        + (f": {final.error}" if final.error else "")
    )
