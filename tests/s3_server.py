"""A real S3-protocol HTTP server for the tests: moto's server mode on 127.0.0.1, reached as S3 is.

``configure_environment()`` (called when tests/conftest.py is imported, before any Ray starts, so that Ray
workers inherit it) picks a free port and sets ``AWS_ENDPOINT_URL`` and dummy credentials; the session fixture
``s3_server`` then starts ``python -m moto.server`` on that port. ``EndpointProxy`` is a TCP forwarder in front of
a server that a fault test stops and starts: clients see the endpoint go away and come back with the same data.
"""

from __future__ import annotations

import os
import selectors
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

PORT_ENV = "CAESAR_TEST_S3_PORT"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def configure_environment() -> None:
    """Point every S3 client of the test session (and its subprocesses) at the test server."""
    port = os.environ.setdefault(PORT_ENV, str(free_port()))
    os.environ["AWS_ENDPOINT_URL"] = f"http://127.0.0.1:{port}"
    os.environ["AWS_ACCESS_KEY_ID"] = "testing"
    os.environ["AWS_SECRET_ACCESS_KEY"] = "testing"
    os.environ["AWS_DEFAULT_REGION"] = "us-east-1"
    os.environ.pop("AWS_PROFILE", None)


def start_moto(port: int, log: Path) -> subprocess.Popen[bytes]:
    """``python -m moto.server`` on 127.0.0.1:port, returned once it answers HTTP."""
    out = open(log, "wb")  # the server writes to it for its lifetime
    process = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)], stdout=out, stderr=out
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"moto server exited with {process.returncode}: {log.read_text()[-2000:]}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return process
        except OSError:
            time.sleep(0.2)
    process.kill()
    raise RuntimeError(f"moto server did not listen on port {port} within 60 s")


def stop(process: subprocess.Popen[bytes]) -> None:
    process.terminate()
    try:
        process.wait(timeout=10)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def s3_client() -> Any:
    import boto3

    return boto3.client("s3")


def new_bucket(prefix: str = "caesar") -> str:
    """A fresh bucket on the test server; its name is unique to the call."""
    name = f"{prefix}-{uuid.uuid4().hex[:12]}"
    s3_client().create_bucket(Bucket=name)
    return name


def upload_tree(local: Path, bucket: str, prefix: str) -> str:
    """Copy a local folder into ``s3://bucket/prefix/`` (symlinks followed); returns the URI."""
    client = s3_client()
    for path in sorted(local.rglob("*")):
        if path.is_file():
            client.upload_file(str(path), bucket, f"{prefix}/{path.relative_to(local).as_posix()}")
    return f"s3://{bucket}/{prefix}"


class EndpointProxy:
    """127.0.0.1:``port`` forwarded to 127.0.0.1:``target``; ``stop()`` refuses and drops connections.

    ``cut_after(marker)`` takes the endpoint away at a point of the protocol rather than of time: right after
    the server's answer to the next PUT whose request line holds ``marker`` has been passed back.
    """

    def __init__(self, port: int, target: int) -> None:
        self.port, self.target = port, target
        self._listener: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self.connections = 0
        self._cut_marker: bytes | None = None
        self._cut_upstream: socket.socket | None = None  # the connection whose next answer ends the service
        self._gone = threading.Event()

    def start(self) -> None:
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen(64)
        self._listener = listener
        self._running.set()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Close the listener and every open connection: the endpoint is gone (connection refused)."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._thread = None

    def cut_after(self, marker: bytes) -> threading.Event:
        """Arm a cut (see the class); the event is set once the endpoint is gone. ``start()`` brings it back."""
        self._cut_marker, self._cut_upstream = marker, None
        self._gone = threading.Event()
        return self._gone

    def disarm(self) -> None:
        """Forget an armed cut (one that happened, or whose job wrote no marked request)."""
        self._cut_marker = self._cut_upstream = None

    def _serve(self) -> None:
        assert self._listener is not None
        selector = selectors.DefaultSelector()
        self._listener.setblocking(False)
        selector.register(self._listener, selectors.EVENT_READ)
        peers: dict[socket.socket, socket.socket] = {}
        cut = False
        while self._running.is_set() and not cut:
            for key, _ in selector.select(timeout=0.1):
                sock = key.fileobj
                assert isinstance(sock, socket.socket)
                if sock is self._listener:
                    self._accept(selector, peers)
                    continue
                try:
                    data = sock.recv(65536)
                except OSError:
                    data = b""
                if data:
                    try:
                        peers[sock].sendall(data)
                    except OSError:
                        self._close_pair(selector, peers, sock)
                        continue
                    cut = self._cut_now(sock, peers[sock], data)
                    if cut:
                        break
                    continue
                self._close_pair(selector, peers, sock)
        for sock in list(peers):
            self._close_pair(selector, peers, sock)
        selector.unregister(self._listener)
        self._listener.close()
        self._listener = None
        selector.close()
        if cut:
            self._running.clear()
            self._gone.set()

    def _cut_now(self, sender: socket.socket, receiver: socket.socket, data: bytes) -> bool:
        """Whether ``data`` was the answer to the marked request; on the marked request, watch its connection."""
        if self._cut_marker is None:
            return False
        if sender is self._cut_upstream and not data.startswith(b"HTTP/1.1 100"):  # not an interim "Continue"
            self.disarm()  # the cut happens now, once
            return True
        if data.startswith(b"PUT ") and self._cut_marker in data.split(b"\r\n", 1)[0]:
            self._cut_upstream = receiver
        return False

    def _accept(self, selector: selectors.BaseSelector, peers: dict[socket.socket, socket.socket]) -> None:
        assert self._listener is not None
        client, _ = self._listener.accept()
        try:
            upstream = socket.create_connection(("127.0.0.1", self.target), timeout=5)
        except OSError:
            client.close()
            return
        self.connections += 1
        for sock in (client, upstream):
            sock.setblocking(True)
            selector.register(sock, selectors.EVENT_READ)
        peers[client], peers[upstream] = upstream, client

    @staticmethod
    def _close_pair(
        selector: selectors.BaseSelector, peers: dict[socket.socket, socket.socket], sock: socket.socket
    ) -> None:
        other = peers.pop(sock, None)
        for s in (sock, other):
            if s is None:
                continue
            peers.pop(s, None)
            try:
                selector.unregister(s)
            except (KeyError, ValueError):
                pass
            s.close()
