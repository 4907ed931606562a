"""The object-IO layer on a local folder and on the test S3 server (moto over HTTP), and its errors."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from pipeline import objstore
from tests import s3_server


@pytest.fixture(params=["local", "s3"])
def root(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "local":
        return str(tmp_path)
    return f"s3://{request.getfixturevalue('s3_bucket')}/prefix"


def test_write_read_list_delete(root: str) -> None:
    a, b = objstore.join(root, "x", "a.bin"), objstore.join(root, "x", "sub", "b.bin")
    objstore.write_bytes(a, b"first")
    objstore.write_bytes(a, b"second")  # replaces whole
    objstore.write_bytes(b, b"b")
    assert objstore.read_bytes(a) == b"second"
    assert objstore.exists(a) and not objstore.exists(objstore.join(root, "x"))
    assert objstore.is_dir(objstore.join(root, "x")) and not objstore.is_dir(objstore.join(root, "y"))
    assert objstore.list_dir(objstore.join(root, "x")) == (["a.bin"], ["sub"])
    assert objstore.list_files(objstore.join(root, "x")) == ["a.bin", "sub/b.bin"]  # no temporaries left
    assert objstore.list_files(objstore.join(root, "nothing")) == []
    objstore.delete(a)
    objstore.delete(a)  # absent: no error
    assert not objstore.exists(a)
    with pytest.raises(FileNotFoundError, match=r"a\.bin"):
        objstore.read_bytes(a)
    with pytest.raises(FileNotFoundError):
        objstore.list_dir(objstore.join(root, "nothing"))


def test_create_is_first_writer_wins(root: str) -> None:
    key = objstore.join(root, "commits", "shard=1.json")
    assert objstore.create(key, b"winner")
    assert not objstore.create(key, b"loser")
    assert objstore.read_bytes(key) == b"winner"
    assert objstore.create(key, b"winner")  # a retried create finding its own bytes: it had won


def test_many_racing_creators_have_one_winner(tmp_path: Path) -> None:
    # locally only: moto checks If-None-Match and stores the object in two steps without a lock, so truly
    # simultaneous creates can both win there (S3 itself decides atomically); sequential races are tested above
    key = objstore.join(str(tmp_path), "race.json")
    wins: list[bool] = []
    threads = [threading.Thread(target=lambda i=i: wins.append(objstore.create(key, b"w%d" % i))) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert wins.count(True) == 1
    assert objstore.read_bytes(key) in {b"w%d" % i for i in range(8)}


def test_uris(tmp_path: Path) -> None:
    assert objstore.is_remote("s3://b/k") and not objstore.is_remote("/data/x") and not objstore.is_remote("file:///x")
    assert objstore.normalize("file:///data/x") == "/data/x" and objstore.normalize("s3://b/p/") == "s3://b/p"
    assert objstore.join("s3://b/p/", "q", "r.bin") == "s3://b/p/q/r.bin"
    assert objstore.parent("s3://b/p/q.bin") == "s3://b/p" and objstore.name("s3://b/p/q.bin") == "q.bin"
    with pytest.raises(objstore.ObjectIOError, match="unsupported URI scheme 'ftp'"):
        objstore.normalize("ftp://host/x")


def test_a_missing_bucket_is_named(s3_endpoint: str) -> None:
    with pytest.raises(objstore.ObjectIOError, match=r"s3://no-such-bucket-here/k: read failed .*bucket does not"):
        objstore.read_bytes("s3://no-such-bucket-here/k")
    with pytest.raises(objstore.ObjectIOError, match="no-such-bucket-here"):
        objstore.write_bytes("s3://no-such-bucket-here/k", b"x")


def test_an_unreachable_endpoint_fails_at_the_retry_deadline(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(objstore.DEADLINE_ENV, "1.5")
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{s3_server.free_port()}")  # nothing listens
    start = time.monotonic()
    with pytest.raises(objstore.ObjectStoreUnavailableError, match=r"s3://b/k: read failed \d+ times over") as caught:
        objstore.read_bytes("s3://b/k")
    assert time.monotonic() - start >= 1.5  # retried until the deadline, not for a count of tries
    assert "retry deadline 1.5 s" in str(caught.value) and objstore.DEADLINE_ENV in str(caught.value)
    assert int(str(caught.value).split(" failed ")[1].split()[0]) >= 3  # backed off and tried again in between
    assert not isinstance(objstore.ObjectStoreUnavailableError("x"), OSError | ValueError)


def test_a_zero_deadline_tries_once(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(objstore.DEADLINE_ENV, "0")
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{s3_server.free_port()}")
    with pytest.raises(objstore.ObjectStoreUnavailableError, match=r"read failed 1 times"):
        objstore.read_bytes("s3://b/k")
    monkeypatch.setenv(objstore.DEADLINE_ENV, "soon")
    with pytest.raises(objstore.ObjectIOError, match=f"{objstore.DEADLINE_ENV}='soon': not a number of seconds"):
        objstore.read_bytes("s3://b/k")


def test_slow_failing_tries_still_get_the_whole_deadline(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tries that each take long (a loaded machine) are retried for as long as quick ones: the budget is time."""
    monkeypatch.setenv(objstore.DEADLINE_ENV, "5")  # 4 tries of 0.6 s and 3 backoffs (at most 1.4 s) fit
    calls: list[float] = []

    def slow_refusal() -> bytes:
        calls.append(time.monotonic())
        time.sleep(0.6)
        if len(calls) < 4:
            raise ConnectionRefusedError("endpoint away")
        return b"back"

    assert objstore.retry("s3://b/k", "read", slow_refusal) == b"back"  # a count of 3 tries would have given up
    assert len(calls) == 4


def test_backoff_doubles_with_jitter() -> None:
    waits = [[objstore.backoff_s(n, 0.2, 5.0) for n in range(1, 8)] for _ in range(50)]
    for n, column in enumerate(zip(*waits, strict=True), start=1):
        bound = min(5.0, 0.2 * 2 ** (n - 1))
        assert all(bound / 2 <= w <= bound for w in column)
        assert len(set(column)) > 1  # jittered, not lockstep


def test_an_endpoint_that_comes_back_is_retried_through(monkeypatch: pytest.MonkeyPatch, s3_bucket: str) -> None:
    key = f"s3://{s3_bucket}/k.bin"
    objstore.write_bytes(key, b"payload")
    proxy = s3_server.EndpointProxy(s3_server.free_port(), int(os.environ[s3_server.PORT_ENV]))
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{proxy.port}")
    restart = threading.Timer(1.0, proxy.start)  # the endpoint is down for the first second
    restart.start()
    try:
        assert objstore.read_bytes(key) == b"payload"
    finally:
        restart.join()
        proxy.stop()
    assert proxy.connections >= 1


@pytest.fixture(scope="module")
def denying_endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A second moto server with authentication on: the test credentials are unknown there, every call is denied."""
    port = s3_server.free_port()
    os.environ["INITIAL_NO_AUTH_ACTION_COUNT"] = "0"
    try:
        process = s3_server.start_moto(port, tmp_path_factory.mktemp("moto-auth") / "moto.log")
    finally:
        del os.environ["INITIAL_NO_AUTH_ACTION_COUNT"]
    yield f"http://127.0.0.1:{port}"
    s3_server.stop(process)


def test_a_denied_request_is_named_and_not_retried(monkeypatch: pytest.MonkeyPatch, denying_endpoint: str) -> None:
    monkeypatch.setenv("AWS_ENDPOINT_URL", denying_endpoint)
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "AKIDUNKNOWNKEY")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "never-in-a-message")
    start = time.monotonic()
    with pytest.raises(
        objstore.ObjectIOError, match=r"s3://bkt/x: write denied \(PermissionError: .*Access Key"
    ) as write:
        objstore.write_bytes("s3://bkt/x", b"1")
    with pytest.raises(objstore.ObjectIOError, match=r"s3://bkt/p: list denied") as listing:
        objstore.list_dir("s3://bkt/p")
    assert time.monotonic() - start < 5  # not retried
    assert "never-in-a-message" not in str(write.value) + str(listing.value)


def test_arrow_filesystem_reads_what_objstore_wrote(root: str) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    buffer = pa.BufferOutputStream()
    pq.write_table(pa.table({"x": [1, 2, 3]}), buffer)
    objstore.write_bytes(objstore.join(root, "t.parquet"), buffer.getvalue().to_pybytes())
    fs, path = objstore.arrow_filesystem(objstore.join(root, "t.parquet"))
    assert pq.read_table(path, filesystem=fs).column("x").to_pylist() == [1, 2, 3]


@pytest.mark.parametrize(
    ("status", "code", "transient"),
    [(503, "SlowDown", True), (500, "InternalError", True), (429, "TooManyRequests", True), (400, "BadDigest", False)],
)
def test_throttling_and_5xx_are_retried_other_errors_are_not(
    status: int, code: str, transient: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The errors as s3fs raises them: botocore's ClientError translated to an OSError that keeps it as cause."""
    monkeypatch.setenv(objstore.DEADLINE_ENV, "0.5")
    from botocore.exceptions import ClientError
    from s3fs.errors import translate_boto_error

    calls: list[int] = []

    def failing() -> None:
        calls.append(1)
        response = {"Error": {"Code": code, "Message": "try later"}, "ResponseMetadata": {"HTTPStatusCode": status}}
        raise translate_boto_error(ClientError(response, "GetObject"))

    expected = objstore.ObjectStoreUnavailableError if transient else objstore.ObjectIOError
    with pytest.raises(expected, match="s3://b/k: read"):
        objstore.retry("s3://b/k", "read", failing)
    assert len(calls) > 1 if transient else len(calls) == 1
