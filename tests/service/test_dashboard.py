"""The dashboard at /ui in a real headless Chromium (Debian's, through its chromedriver) against a real
``caesar serve`` (its own local Ray) over the synthetic archive.

One service and one browser per module. Screenshots of each page go to runs/dashboard/. Selenium is pointed at
/usr/bin/chromedriver and told it is offline, so nothing is downloaded; without Debian's chromium and
chromium-driver the module is skipped (``make test`` installs them).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.service.live_server import ROOT, free_port, service_env, start_service, stop_group, wait_healthy
from tests.service.training_runs import write_training_run

CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None or CHROMEDRIVER is None,
    reason="Debian's chromium and chromium-driver are not installed (make test installs them with apt-get)",
)
TOKEN = "dashboard-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
STORE = "<img src=x onerror=\"document.title='pwned'\"><script>"  # rendered as text, or the page is broken
SHOTS = ROOT / "runs" / "dashboard"
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1280,900",
)


def job_body(store: str, max_pairs: int, **overrides: Any) -> dict[str, Any]:
    body = {
        "dataset": "kitti",
        "archive_root": "kitti",
        "pairs": {"protocol": "eval", "sampler": "dense", "split": "test", "max_pairs": max_pairs},
        "teacher": {"version": "t0", "small": True},
        "labeler": "nn",
        "store": store,
        "shard_size": 2,
    }
    return body | overrides


@pytest.fixture(scope="module")
def service(synthetic_archive: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    base = tmp_path_factory.mktemp("dashboard")
    (base / "stores").mkdir()
    write_training_run(base / "stores" / "runs" / "demo")
    env = service_env(
        synthetic_archive, base / "stores", base / "jobs.duckdb", TOKEN,
        ray_num_cpus="2", num_workers="1", progress_interval_s="0.2",
    )  # fmt: skip
    port = free_port()
    url, log = f"http://127.0.0.1:{port}", base / "service.log"
    proc = start_service(env, port, log)
    try:
        wait_healthy(url, proc, log)
        yield url
    finally:
        stop_group(proc, signal.SIGTERM)


@pytest.fixture(scope="module")
def api(service: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=service, headers=AUTH, timeout=30.0) as client:
        yield client


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    os.environ["SE_OFFLINE"] = "true"  # Selenium Manager must not look for a browser or driver online
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    profile = tempfile.mkdtemp(prefix="caesar-chromium-")
    for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={profile}"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=options)
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def wait_until(check: Callable[[], Any], what: str, timeout_s: float = 180.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            value = check()
        except Exception:  # the page is between two renders (a stale element)
            value = None
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


def text(browser: Any, css: str) -> str:
    from selenium.webdriver.common.by import By

    return str(browser.find_element(By.CSS_SELECTOR, css).text)


def texts(browser: Any, css: str) -> list[str]:
    from selenium.webdriver.common.by import By

    return [str(e.text) for e in browser.find_elements(By.CSS_SELECTOR, css)]


def use_token(browser: Any, value: str) -> None:
    from selenium.webdriver.common.by import By

    browser.find_element(By.ID, "token").send_keys(value)
    browser.find_element(By.ID, "token-save").click()


def shot(browser: Any, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    browser.save_screenshot(str(SHOTS / f"{name}.png"))


def go(browser: Any, service: str, hash_: str, page: str) -> None:
    browser.get(f"{service}/ui{hash_}")
    wait_until(lambda: browser.execute_script("return document.body.dataset.page") == page, f"the {page} page")


def wait_job(api: httpx.Client, job_id: str, states: set[str]) -> dict[str, Any]:
    return wait_until(lambda: (job := api.get(f"/jobs/{job_id}").json())["state"] in states and job, f"job {states}")


@pytest.fixture(scope="module")
def labeled(service: str, api: httpx.Client, browser: Any) -> dict[str, Any]:
    """A job into the store with the hostile name, followed on the jobs page from submission to success."""
    browser.get(f"{service}/ui")
    use_token(browser, TOKEN)
    wait_until(lambda: "No jobs yet" in text(browser, "#page"), "the empty jobs page")
    job = api.post("/jobs", json=job_body(STORE, max_pairs=6)).json()
    seen: list[str] = []

    def state_on_page() -> bool:
        states = texts(browser, f'tr[data-job="{job["id"]}"] .state')
        if states and (not seen or seen[-1] != states[0]):
            seen.append(states[0])
        return bool(states) and states[0] == "succeeded"

    wait_until(state_on_page, "the job to succeed on the jobs page")
    assert seen[0] in ("queued", "running") and seen[-1] == "succeeded", seen
    row = texts(browser, f'tr[data-job="{job["id"]}"] td')
    assert "6 / 6" in row[2] and row[6] == "nn", row
    shot(browser, "jobs")
    return api.get(f"/jobs/{job['id']}").json()


def test_a_wrong_token_is_refused_and_the_right_one_kept(service: str, browser: Any) -> None:
    browser.get(f"{service}/ui")
    browser.execute_script("sessionStorage.clear()")
    browser.get(f"{service}/ui#/stores")
    wait_until(lambda: "needs a token" in text(browser, "#auth-status"), "the missing-token message")
    use_token(browser, "not-the-token")
    wait_until(lambda: "wrong token" in text(browser, "#auth-status"), "the wrong-token message")
    assert "wrong token" in text(browser, "#page-error")
    shot(browser, "wrong-token")
    use_token(browser, TOKEN)
    wait_until(lambda: "accepted" in text(browser, "#auth-status"), "the token accepted")
    browser.get(f"{service}/ui#/runs")  # a new page load: the token is kept for the session
    wait_until(lambda: texts(browser, "tr[data-run] td"), "the runs table")
    assert "accepted" in text(browser, "#auth-status")


def test_the_jobs_page_follows_a_job_to_success_and_the_job_page_shows_it(
    service: str, browser: Any, labeled: dict[str, Any]
) -> None:
    go(browser, service, f"#/jobs/{labeled['id']}", "job")
    wait_until(lambda: texts(browser, "#events tr"), "the events")
    assert text(browser, "#job-pairs") == "6 / 6" and "3 committed" in text(browser, "#shards")
    assert json.loads(text(browser, "#spec"))["store"] == labeled["spec"]["store"]
    kinds = texts(browser, "#events td:nth-child(3)")
    assert kinds[0] == "created" and "succeeded" in texts(browser, "#events td:nth-child(4)"), kinds
    assert browser.find_element("id", "cancel").get_attribute("disabled") is not None  # finished: nothing to cancel
    wait_until(lambda: texts(browser, "#failed-pairs"), "the failed pairs")
    shot(browser, "job")


def test_the_store_page_shows_the_stats_route_numbers_and_the_name_as_text(
    service: str, api: httpx.Client, browser: Any, labeled: dict[str, Any]
) -> None:
    from urllib.parse import quote

    stats = api.get(f"/stores/{quote(STORE, safe='')}/epochs/0/stats").json()
    go(browser, service, "#/stores", "stores")
    wait_until(lambda: texts(browser, "td.store-name"), "the stores table")
    assert STORE in texts(browser, "td.store-name")
    go(browser, service, f"#/store/0/{quote(STORE, safe='')}", "store")
    wait_until(lambda: texts(browser, "#by-distance tr[data-bin]"), "the distance table")
    assert text(browser, "#store-name") == STORE and browser.title == "caesar-labels"
    assert int(text(browser, "#stat-pairs")) == stats["pairs"] == 6
    assert int(text(browser, "#stat-failed")) == stats["failed_total"]
    assert text(browser, "#stat-bytes") == f"{stats['bytes'] / 1e6:.2f} MB"
    assert text(browser, "#stat-teachers") == ", ".join(stats["teacher_versions"])
    for status, n in stats["by_status"].items():
        assert texts(browser, f'#by-status tr[data-status="{status}"] td')[1] == str(n)
    for row in stats["by_distance"]:
        cells = texts(browser, f'#by-distance tr[data-bin="{row["bin"]}"] td')
        assert cells[1:4] == [
            str(row["total"]),
            str(row["by_status"].get("ok", 0)),
            str(row["total"] - row["by_status"].get("ok", 0)),
        ]
    for column, values in stats["quantiles"].items():
        cells = texts(browser, f'#quantiles tr[data-column="{column}"] td')[1:]
        assert cells == (["-"] * len(stats["quantile_levels"]) if values is None else [f"{v:.3f}" for v in values])
    assert not browser.execute_script("return document.querySelectorAll('main img:not(.plot), main script').length")
    shot(browser, "store")


def test_cancel_from_the_page_stops_a_running_job(service: str, api: httpx.Client, browser: Any) -> None:
    job = api.post("/jobs", json=job_body("cancel-me", max_pairs=40)).json()
    go(browser, service, f"#/jobs/{job['id']}", "job")
    wait_until(lambda: texts(browser, '.state[data-state="running"]'), "the job running", timeout_s=120)
    browser.find_element("id", "cancel").click()
    wait_until(lambda: "cancel requested" in text(browser, "#cancel-result"), "the cancel answer")
    final = wait_job(api, job["id"], {"cancelled", "succeeded", "failed"})
    assert final["state"] == "cancelled" and final["cancel_requested"], final
    wait_until(lambda: texts(browser, 'h1 .state[data-state="cancelled"]'), "the page showing cancelled")
    assert final["pairs_done"] < 40


def test_the_training_run_page_shows_the_epochs_and_the_plots(service: str, browser: Any) -> None:
    go(browser, service, "#/runs", "runs")
    wait_until(lambda: texts(browser, "tr[data-run] td"), "the runs table")
    assert texts(browser, 'tr[data-run="runs/demo"] td')[1] == "3"
    shot(browser, "runs")
    go(browser, service, "#/runs/runs%2Fdemo", "run")
    wait_until(lambda: len(texts(browser, "#epochs tr[data-epoch]")) == 3, "the epochs table")
    first = texts(browser, '#epochs tr[data-epoch="0"] td')
    assert first[5] == "21.0 %" and first[6] == "2.99 -> 2.99" and first[8] == "n/a"
    loaded = "return [...document.querySelectorAll('img.plot')].map(i => i.complete && i.naturalWidth > 0)"
    assert wait_until(lambda: browser.execute_script(loaded) == [True, True], "the loop's two plots")
    shot(browser, "run")
