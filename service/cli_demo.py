"""``caesar demo``: the whole product on the embedded default, end to end on one machine.

A synthetic KITTI-like archive (train / val / test sequences), the built-in segmenter trained on its labels,
the labeling service started in the background (local Ray, DuckDB job table), a few epochs of the unsupervised
loop on the small FCGF with labeling jobs submitted over HTTP, then the test-split table and the plots.
"""

from __future__ import annotations

import os
import secrets
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer

DEMO_TOKEN_BYTES = 24
# CPU budget: SC2-PCR on at most 4000 proposals (the KITTI config's 8000 costs ~3x more per pair)
DEMO_CAESAR_OPTIONS = {"rls": {"sc2": {"max_correspondences": 4000}}}


def register(app: typer.Typer) -> None:
    app.command()(demo)


class Stages:
    """Prints each stage of the demo with the time since it began, so a person can see it is not stuck."""

    def __init__(self, total: int) -> None:
        self.total, self.done, self.start = total, 0, time.perf_counter()

    def elapsed(self) -> str:
        minutes, seconds = divmod(int(time.perf_counter() - self.start), 60)
        return f"{minutes:02d}:{seconds:02d}"

    def __call__(self, what: str) -> None:
        self.done += 1
        typer.echo(f"[{self.elapsed()}] stage {self.done}/{self.total}: {what}")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextmanager
def background_service(out: Path, data_root: Path, store_root: Path, token: str) -> Iterator[str]:
    """``caesar serve`` in a subprocess (its own local Ray); yields its URL and stops it on exit."""
    import httpx

    port = _free_port()
    env = os.environ | {
        "CAESAR_DATA_ROOTS": str(data_root),
        "CAESAR_STORE_ROOTS": str(store_root),
        "CAESAR_JOB_DB": str(out / "jobs.duckdb"),
        "CAESAR_TOKEN": token,
        "CAESAR_RAY_NUM_CPUS": str(os.cpu_count() or 2),
    }
    log = (out / "service.log").open("a")
    serve = ["serve", "--port", str(port), "--log-level", "warning"]
    command = [sys.executable, "-c", "from service.cli import app; app()", *serve]
    process = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 180
        while True:
            if process.poll() is not None:
                raise RuntimeError(f"the service exited with {process.returncode}; see {out / 'service.log'}")
            try:
                if httpx.get(f"{url}/healthz", timeout=2.0).is_success:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"the service did not answer within 180 s; see {out / 'service.log'}")
            time.sleep(0.5)
        yield url
    finally:
        process.terminate()
        try:
            process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            process.kill()
        log.close()


def demo(
    out: Annotated[Path, typer.Option(help="folder for the archive, the segmenter, the service and the run")] = Path(
        "runs/demo"
    ),
    train_frames: Annotated[int, typer.Option(min=30, help="10 Hz frames of the training sequence")] = 240,
    val_frames: Annotated[int, typer.Option(min=30, help="frames of the validation sequence")] = 80,
    test_frames: Annotated[int, typer.Option(min=60, help="frames of the test sequence")] = 160,
    seg_scans: Annotated[int, typer.Option(min=2, help="labelled training scans the segmenter learns from")] = 40,
    epochs: Annotated[int, typer.Option(min=1, help="teacher-student epochs")] = 4,
    i_end: Annotated[int, typer.Option(min=1, help="I_max at the last epoch")] = 4,
    pairs_per_epoch: Annotated[int, typer.Option(min=1, help="training pairs labeled per epoch")] = 16,
    passes: Annotated[int, typer.Option(min=1, help="student passes over each labeled epoch")] = 3,
    max_yaw_deg: Annotated[float, typer.Option(min=0.0, max=180.0, help="the student's source yaw (degrees)")] = 0.4,
    labeler: Annotated[str, typer.Option(help="caesar, eyoc or nn")] = "caesar",
    eval_pairs_per_bin: Annotated[int, typer.Option(min=1, help="test pairs per distance bin")] = 8,
    max_iterations: Annotated[
        int, typer.Option(min=1, help="RANSAC iterations (the protocol's: 4,000,000; 200k fits the demo's budget)")
    ] = 200_000,
    ransac_confidence: Annotated[
        float,
        typer.Option(
            min=0.0, max=1.0, help="RANSAC's early stop (the protocol's 1.0 runs every iteration; 0.999 fits the demo)"
        ),
    ] = 0.999,
    seed: Annotated[int, typer.Option(help="seed of the synthetic world, the segmenter and the student")] = 0,
) -> None:
    """The main job end to end: synthetic archive, segmenter, service, unsupervised loop, evaluation, plots."""
    from pipeline.archives import open_archive
    from pipeline.fcgf import SMALL_FCGF
    from pipeline.segmentation.unet import TrainConfig, UNetConfig, scan_keys, train_unet
    from pipeline.student.loop import LoopConfig
    from pipeline.student.trainer import StudentConfig
    from pipeline.supervised import AugmentConfig
    from pipeline.synth.archive import KITTI_DIR, SynthConfig, SynthSequence
    from schemas.jobs import JobSpec, PairSelection, SegmenterSpec, TeacherSpec
    from service.cli_synth import synthesize_archive
    from service.cli_train import EvalProtocol, TrainingRun, evaluate_run, run_training

    stage = Stages(5)
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    archive_root = out / "archive" / KITTI_DIR
    stage(f"the synthetic archive ({archive_root})")
    if not archive_root.is_dir():
        sequences = (
            SynthSequence(name="00", split="train", frames=train_frames),
            SynthSequence(name="06", split="val", frames=val_frames),
            SynthSequence(name="08", split="test", frames=test_frames),
        )
        synthesize_archive(out / "archive", SynthConfig(seed=seed, sequences=sequences, layouts=("kitti",)))
    archive = open_archive("kitti", archive_root)

    seg_checkpoint = out / "segmenter" / "unet.pt"
    stage(f"the built-in segmenter ({seg_checkpoint})")
    if not seg_checkpoint.exists():
        typer.echo(f"training the built-in segmenter on {seg_scans} synthetic labelled scans")
        seg_checkpoint.parent.mkdir(parents=True, exist_ok=True)
        keys = scan_keys(archive, archive.sequences("train"), seg_scans)
        train_unet(archive, keys, UNetConfig(), TrainConfig(epochs=1, seed=seed), seg_checkpoint)

    run = out / "run"
    run.mkdir(exist_ok=True)
    spec = JobSpec(
        archive_root=str(archive_root),
        pairs=PairSelection(protocol="train", split="train", max_pairs=pairs_per_epoch),
        teacher=TeacherSpec(version="set-per-epoch"),
        segmenter=SegmenterSpec(name="unet", checkpoint=str(seg_checkpoint)),
        labeler=labeler,
        labeler_options=DEMO_CAESAR_OPTIONS if labeler == "caesar" else {},
        store=str(run / "store"),
        cache=str(run / "cache"),  # F_sem and saliency per scan: every epoch's job and the student's SPD share it
        shard_size=4,
    )
    # CPU budget: labeling costs more than a student pass, so each labeled epoch is trained several times, and the
    # yaw augmentation is FCGF's KITTI one (EYOC's 180 deg made the small FCGF learn ~2.5x slower here)
    config = LoopConfig(
        epochs=epochs,
        i_end=i_end,
        student=StudentConfig(fcgf=SMALL_FCGF, augment=AugmentConfig(max_yaw_deg=max_yaw_deg), seed=seed),
        val_pairs_per_bin=2,
        passes=passes,
        run_name=f"demo-{labeler}",
    )
    token = secrets.token_hex(DEMO_TOKEN_BYTES)
    stage("the labeling service (caesar serve in the background, a local Ray)")
    with background_service(out, out, run, token) as url:
        typer.echo(f"labeling service at {url} (dashboard: {url}/ui, docs: {url}/docs; log: {out / 'service.log'})")
        stage(f"{epochs} epochs of the loop: label over HTTP, train the student, update the teacher")
        records = run_training(TrainingRun(spec, run, config, url=url, token=token), elapsed=stage.elapsed)
    stage("the test-split evaluation (student, random init, FPFH) and the plots")
    baselines = {"random init": str(run / "teachers" / "teacher-e000.pt"), "FPFH": "fpfh"}
    # the demo's test sequence is too short for EYOC's sampler (a few pairs per bin): the dense one, said in the table
    protocol = EvalProtocol("dense", max_iterations, ransac_confidence)
    evaluate_run(spec, run, records, eval_pairs_per_bin, protocol, "cpu", seed, baselines=baselines)
    typer.echo(
        f'\nquery the store with DuckDB:\n  python -c "from workers.store import open_store; '
        f"print(open_store('{spec.store}').connect().sql('SELECT epoch, status, count(*), "
        f"avg(gt_inlier_ratio) FROM pairs GROUP BY ALL ORDER BY ALL'))\"\n"
        f"  caesar store stats {spec.store} --epoch {epochs - 1}"
    )
    typer.echo(f"[{stage.elapsed()}] demo finished")
