"""Refusals of every route that resolves a caller's path name what the caller sent and why, never the server's
resolved paths or its allowed roots (those go to the service's log)."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from tests.service.test_app import AUTH, FakeDriver, job_body, make_settings, roots  # noqa: F401 (fixture)


@pytest.fixture
def client(roots: dict[str, Path]) -> Iterator[TestClient]:  # noqa: F811
    driver = FakeDriver()
    with TestClient(create_app(make_settings(roots), run_job=driver), headers=AUTH) as test_client:
        yield test_client
    driver.release.set()


def server_paths(folders: dict[str, Path]) -> list[str]:
    """Every path of the server's that a refusal could leak: its roots and test folders, also resolved."""
    paths = {str(p) for p in folders.values()} | {str(p.resolve()) for p in folders.values()}
    return sorted(paths, key=len, reverse=True)


def assert_public(text: str, sent: str, folders: dict[str, Path]) -> None:
    assert sent in text, (sent, text)
    leaked = [p for p in server_paths(folders) if p in text]
    assert not leaked, (leaked, text)


# (case, spec change, the field's value as sent)
PATH_SPECS: list[tuple[str, dict[str, Any], str]] = [
    ("missing archive", {"archive_root": "no-such-archive"}, "no-such-archive"),
    ("dot-dot escape", {"archive_root": "kitti/../../../../etc"}, "kitti/../../../../etc"),
    ("absolute outside", {"archive_root": "/etc"}, "/etc"),
    ("symlink escape", {"archive_root": "escape"}, "escape"),
    ("not an archive", {"archive_root": "empty"}, "empty"),
    ("store outside", {"store": "../elsewhere"}, "../elsewhere"),
    ("store symlink escape", {"store": "escape/s"}, "escape/s"),
    ("store root itself", {"store": "."}, "'.'"),
    ("store in no such user's home", {"store": "~no-such-user-caesar/s"}, "~no-such-user-caesar/s"),
    ("cache outside", {"cache": "../elsewhere"}, "../elsewhere"),
    ("teacher checkpoint outside", {"teacher": {"version": "t0", "checkpoint": "/etc/passwd"}}, "/etc/passwd"),
    ("teacher checkpoint missing", {"teacher": {"version": "t0", "checkpoint": "kitti/none.pt"}}, "kitti/none.pt"),
    (
        "segmenter checkpoint escape",
        {"labeler": "caesar", "segmenter": {"name": "unet", "checkpoint": "escape/seg.pt"}},
        "escape/seg.pt",
    ),
]


@pytest.mark.parametrize("case, change, sent", PATH_SPECS, ids=[c[0] for c in PATH_SPECS])
def test_job_refusals_name_the_value_sent_not_the_servers_paths(
    client: TestClient,
    roots: dict[str, Path],  # noqa: F811
    case: str,
    change: dict[str, Any],
    sent: str,
    caplog: pytest.LogCaptureFixture,
) -> None:
    with caplog.at_level(logging.INFO, logger="service"):
        response = client.post("/jobs", json=job_body(**change))
    assert response.status_code == 422, response.text
    assert_public(response.text, sent, roots)


def test_the_log_keeps_what_the_refusal_leaves_out(
    client: TestClient,
    roots: dict[str, Path],  # noqa: F811
    caplog: pytest.LogCaptureFixture,
) -> None:
    with caplog.at_level(logging.INFO, logger="service"):
        response = client.post("/jobs", json=job_body(archive_root="escape"))
    assert response.status_code == 422
    assert str(roots["outside"].resolve()) in caplog.text  # where "escape" leads, for the operator


READ_ROUTES: list[tuple[str, str]] = [
    ("/stores/escape/epochs/0/stats", "escape"),
    ("/stores/no-such-store/epochs/0/stats", "no-such-store"),
    ("/stores/~no-such-user-caesar/s/epochs/0/stats", "~no-such-user-caesar/s"),
    ("/stores/plain-folder/epochs/0/stats", "plain-folder"),
    ("/stores/broken-store/epochs/0/stats", "broken-store"),
    ("/runs/escape/elsewhere/epochs", "escape/elsewhere"),
    ("/runs/no-such-run/epochs", "no-such-run"),
    ("/runs/~no-such-user-caesar/plots/average_rank.png", "~no-such-user-caesar"),
    ("/runs/escape/elsewhere/plots/average_rank.png", "escape/elsewhere"),
]


@pytest.mark.parametrize("route, sent", READ_ROUTES, ids=[r for r, _ in READ_ROUTES])
def test_read_refusals_name_the_value_sent_not_the_servers_paths(
    client: TestClient,
    roots: dict[str, Path],  # noqa: F811
    route: str,
    sent: str,
) -> None:
    (roots["stores"] / "plain-folder").mkdir(exist_ok=True)
    (roots["stores"] / "broken-store").mkdir(exist_ok=True)
    (roots["stores"] / "broken-store" / "_store.json").write_text("{not json")
    (roots["outside"] / "elsewhere").mkdir(exist_ok=True)
    response = client.get(route)
    assert response.status_code == 404, response.text
    assert_public(response.text, sent, roots)
