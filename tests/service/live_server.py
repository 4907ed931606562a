"""Real HTTP servers for the service tests: the app on uvicorn in a thread, or ``caesar serve`` as a process."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]


def free_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    return sock


def free_port() -> int:
    sock = free_socket()
    port = int(sock.getsockname()[1])
    sock.close()
    return port


def service_env(data_root: Path, store_root: Path, job_db: Path, token: str, **settings: str) -> dict[str, str]:
    """This process's environment without CAESAR_* and RAY_ADDRESS, plus a service's settings (``num_workers=``
    becomes CAESAR_NUM_WORKERS)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("CAESAR_", "RAY_ADDRESS"))}
    paths = {"CAESAR_DATA_ROOTS": data_root, "CAESAR_STORE_ROOTS": store_root, "CAESAR_JOB_DB": job_db}
    return (
        env
        | {name: str(path) for name, path in paths.items()}
        | {"CAESAR_TOKEN": token, "PYTHONPATH": str(ROOT)}
        | {f"CAESAR_{name.upper()}": value for name, value in settings.items()}
    )


@contextmanager
def serving(app: Any) -> Iterator[str]:
    """``app`` served until the block ends; yields its base URL."""
    import uvicorn

    sock = free_socket()
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(60)
        sock.close()


def start_service(env: dict[str, str], port: int, log: Path) -> subprocess.Popen[bytes]:
    """``caesar serve`` in its own process group (so SIGKILL takes its local Ray along)."""
    code = "import sys; from service.cli import app; sys.argv = ['caesar', *sys.argv[1:]]; app()"
    with log.open("ab") as out:
        return subprocess.Popen(
            [sys.executable, "-c", code, "serve", "--port", str(port), "--log-level", "warning"],
            cwd=ROOT,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )


def wait_healthy(url: str, proc: subprocess.Popen[bytes], log: Path, timeout_s: float = 90.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"the service exited ({proc.returncode}): {log.read_text()[-3000:]}"
        try:
            if httpx.get(f"{url}/healthz", timeout=2.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    pytest.fail(f"the service did not come up: {log.read_text()[-3000:]}")


def stop_group(proc: subprocess.Popen[bytes], sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        return
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
