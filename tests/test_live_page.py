"""The live campaign page (issue 14): a read-only view of the campaign folder, pushed to the
browser by Server-Sent Events, checked in headless Chromium against the journal during a real
campaign on the simulated tunnel, across a fault and a resume on the same port."""

from __future__ import annotations

import contextlib
import json
import sqlite3
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import chromium
from scipy import stats
from test_campaign import fast_rig, write_augmenting_campaign, write_campaign

from tunnelsid.campaign import run_campaign
from tunnelsid.campaign.watch import (
    CampaignView,
    LivePage,
    check_standard_chart,
    start_live_page,
)
from tunnelsid.errors import BadInput, RigFault

#: 9 design points; three check standards at alpha 6, beta 0 spread over the run
MATRIX = pd.DataFrame(
    {
        "alpha": [6.0, 0.0, 12.0, -2.0, 6.0, 16.0, 4.0, 10.0, 6.0],
        "beta": [0.0, 2.0, -4.0, 4.0, 0.0, 0.0, -2.0, 3.0, 0.0],
        "run_order": list(range(1, 10)),
        "point": [0, 1, 2, 3, 0, 4, 5, 6, 0],
        "replicate": [0, 0, 0, 0, 1, 0, 0, 0, 2],
        "check_standard": [1, 0, 0, 0, 1, 0, 0, 0, 1],
    }
)
LIVE = 'every = 1\nresponses = ["CL", "Cm"]\nmodel = ["1", "alpha", "beta"]'


def journal_rows(out: Path) -> tuple[list[dict], dict[str, dict[str, int]]]:
    """The reduced data rows (step order) and the step counts per kind and state, read
    straight from the journal with sqlite3 (independently of tunnelsid)."""
    uri = f"file:{out / 'journal.sqlite'}?mode=ro"
    with contextlib.closing(sqlite3.connect(uri, uri=True)) as db:
        rows = [
            json.loads(r[0])
            for r in db.execute(
                "SELECT reduced FROM steps WHERE kind='data' AND state='reduced' ORDER BY id"
            )
        ]
        counts: dict[str, dict[str, int]] = {}
        for kind, state, n in db.execute("SELECT kind, state, COUNT(*) FROM steps GROUP BY 1, 2"):
            counts.setdefault(kind, {})[state] = n
    return rows, counts


class GatedRig:
    """The simulated tunnel, but every step's acquisition waits for the test's permit
    (settling is the rig's own status and acquires nothing through here); after
    ``fail_after`` of them it raises a rig fault (a link lost mid-campaign)."""

    def __init__(self, rig, fail_after: int | None = None) -> None:
        self.rig = rig
        self.permits = threading.Semaphore(0)
        self.waiting = threading.Event()
        self.fail_after = fail_after
        self.n = 0

    def acquire(self, duration, rate=None, **kwargs):
        self.waiting.set()
        assert self.permits.acquire(timeout=120), "the test never let the acquisition go"
        self.waiting.clear()
        self.n += 1
        if self.fail_after is not None and self.n > self.fail_after:
            raise RigFault("simulated link fault: no answer from the balance conditioner")
        return self.rig.acquire(duration, rate, **kwargs)

    def __getattr__(self, name):
        return getattr(self.rig, name)


def step_until_blocked(rig: GatedRig, runner: threading.Thread, n: int = 1) -> None:
    """Let ``n`` acquisitions go, then wait until the runner waits at the next one (the
    journal is then still) or has ended."""
    for _ in range(n):
        rig.waiting.clear()
        rig.permits.release()
        _wait(rig, runner)
    if n == 0:
        _wait(rig, runner)


def _wait(rig: GatedRig, runner: threading.Thread) -> None:
    t0 = time.monotonic()
    while runner.is_alive() and not rig.waiting.is_set() and time.monotonic() - t0 < 60:
        time.sleep(0.01)


def page_state(driver, counts: dict, timeout: float = 30.0) -> dict:
    """The page's last snapshot once its step counts are ``counts`` (the push has arrived
    and has been drawn)."""
    t0 = time.monotonic()
    s = None
    while time.monotonic() - t0 < timeout:
        s = driver.execute_script("return window.tunnelsidState || null")
        if (
            s
            and s.get("journal", {}).get("steps") == counts
            and driver.execute_script("return document.getElementById('progress').textContent")
            == s["progress"]["text"]
        ):
            return s
        time.sleep(0.1)
    pytest.fail(
        f"the page did not reach the journal's {counts} in {timeout} s: {s and s.get('journal')}"
    )


def wait_for_state(driver, holds, timeout: float = 30.0) -> bool:
    """True once the page's last snapshot satisfies ``holds(state)`` (polled)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        s = driver.execute_script("return window.tunnelsidState || null")
        if s and holds(s):
            return True
        time.sleep(0.1)
    return False


def wait_for_text(driver, element_id: str, text: str, timeout: float = 30.0) -> bool:
    """True once the element's text contains ``text`` (polled: the browser notices a closed
    event stream on its own schedule, later on a loaded machine)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if text in driver.find_element("id", element_id).text:
            return True
        time.sleep(0.1)
    return False


def assert_page_equals_journal(driver, out: Path) -> dict:
    rows, counts = journal_rows(out)
    s = page_state(driver, counts)
    planned = sum(v for k, v in counts["data"].items() if k != "skipped")
    assert driver.find_element("id", "progress").text == f"{len(rows)} / {planned} points"
    assert s["journal"]["steps"] == counts
    # every point on the residual chart is the journal's value
    for r in ("CL", "Cm"):
        shown = [p["y"] for p in s["responses"][r]["points"]]
        np.testing.assert_array_equal(shown, [row[r] for row in rows])
        cell = driver.find_element("id", f"model-{r}").text
        n_fit = sum(1 for row in rows if row.get("confirmation") != 1)
        assert cell.startswith(f"{r} = 1 + alpha + beta" if n_fit >= 3 else f"{r}: ")
    # the control chart: mean and 3-sigma limits of the journal's check standards
    checks = [row["CL"] for row in rows if row.get("check_standard")]
    chart = s["check_standards"]["CL"]
    assert chart["n"] == len(checks)
    if len(checks) >= 2:
        m, sd = np.mean(checks), np.std(checks, ddof=1)
        assert chart["mean"] == pytest.approx(m, rel=1e-12)
        assert chart["ucl"] == pytest.approx(m + 3 * sd, rel=1e-12)
    return s


@pytest.mark.slow
def test_live_page_follows_a_campaign_in_chromium_across_a_fault_and_a_resume(tmp_path):
    path = write_campaign(
        tmp_path, MATRIX, live=LIVE, zeros="every = 4", confirmation="points = 2\nseed = 1"
    )
    out = tmp_path / "out"
    page = start_live_page(out, responses=("CL", "Cm"), port=0, announce=False)
    port = page.port
    errors: list[BaseException] = []

    def run(rig, resume):
        try:
            run_campaign(path, out, rig=rig, resume=resume, progress=False)
        except BaseException as exc:  # noqa: BLE001 - the test looks at what ended it
            errors.append(exc)

    with chromium(tmp_path / "profile") as driver:
        # session 1: a link fault after 10 acquisitions (2 zeros, 3 tares, 5 data points)
        rig = GatedRig(fast_rig(), fail_after=10)
        runner = threading.Thread(target=run, args=(rig, False), daemon=True)
        runner.start()
        step_until_blocked(rig, runner, 0)
        driver.get(page.url)  # the page opens before the first point: "waiting"/0 points
        seen = []
        while runner.is_alive():
            step_until_blocked(rig, runner)
            if runner.is_alive():
                seen.append(assert_page_equals_journal(driver, out)["progress"]["done"])
        runner.join()
        assert isinstance(errors.pop(), RigFault)
        assert seen[-1] == 5 and seen == sorted(seen)
        assert_page_equals_journal(driver, out)
        # the fault event leaves the step counts as they were: wait for the push that has it
        assert wait_for_state(
            driver,
            lambda s: any("simulated link fault" in f["message"] for f in s["journal"]["faults"]),
        )
        page.close()  # the campaign process is gone: the page says so, and waits
        assert wait_for_text(driver, "status", "reconnecting")

        # session 2: resumed on the same port; the open page reconnects by itself
        page = LivePage(CampaignView(out, responses=("CL", "Cm")), port)
        rig = GatedRig(fast_rig())
        runner = threading.Thread(target=run, args=(rig, True), daemon=True)
        runner.start()
        step_until_blocked(rig, runner, 0)
        while runner.is_alive():
            step_until_blocked(rig, runner, 3)
        runner.join()
        assert not errors, errors
        s = assert_page_equals_journal(driver, out)
        assert s["progress"]["done"] == s["progress"]["planned"] == len(MATRIX) + 2
        assert s["journal"]["sessions"] == 2
        assert s["check_standards"]["CL"]["n"] == 3
        # the confirmation points: held out of the live model, its error on them shown
        rows, _ = journal_rows(out)
        held = [row for row in rows if row.get("confirmation") == 1]
        assert len(held) == 2
        conf = s["responses"]["CL"]["confirmation"]
        assert conf["n"] == 2 and s["responses"]["CL"]["model"]["n_points"] == len(MATRIX)
        assert "confirmation points: 2" in driver.find_element("id", "confirm-CL").text
        # every figure drew, and the browser logged no error
        figs = driver.find_elements("css selector", ".js-plotly-plot .main-svg")
        assert len(figs) >= 5
        severe = [e for e in driver.get_log("browser") if e.get("level") == "SEVERE"]
        assert not [e for e in severe if "/events" not in e.get("message", "")], severe
    page.close()


def test_the_page_serves_its_snapshot_on_loopback_and_never_writes_the_folder(tmp_path):
    path = write_campaign(tmp_path, MATRIX.head(5), live=LIVE, zeros="every = 0")
    out = tmp_path / "out"
    run_campaign(path, out, rig=fast_rig(), progress=False)

    def files():  # SQLite's own -wal/-shm index files aside (a reader maps them too)
        return {
            p: (p.stat().st_mtime_ns, p.read_bytes())
            for p in out.rglob("*")
            if p.is_file() and not p.name.endswith(("-wal", "-shm"))
        }

    before = files()
    with start_live_page(out, responses=("CL", "Cm"), port=0, announce=False) as page:
        assert page.url == f"http://127.0.0.1:{page.port}/"
        with urllib.request.urlopen(page.url + "state", timeout=30) as r:
            snap = json.loads(r.read())
        with urllib.request.urlopen(page.url, timeout=30) as r:
            html = r.read().decode()
        with urllib.request.urlopen(page.url + "plotly.min.js", timeout=30) as r:
            assert len(r.read()) > 1_000_000  # plotly.js itself: the page needs no network
    assert 'new EventSource("/events")' in html
    assert snap["progress"]["text"] == "5 / 5 points"
    assert snap["current"] is None
    assert files() == before


def test_live_port_in_use_is_bad_input(tmp_path):
    with start_live_page(tmp_path, port=0, announce=False) as page:
        with pytest.raises(BadInput, match=f"--live {page.port}"):
            LivePage(CampaignView(tmp_path), page.port)


def test_run_live_prints_the_pages_address_on_stderr(tmp_path, capsys):
    from tunnelsid.cli import main

    path = write_campaign(tmp_path, MATRIX.head(3), live=LIVE, zeros="every = 0")
    rig = tmp_path / "fast.toml"
    from conftest import fast_rig_text

    rig.write_text(fast_rig_text(), encoding="utf-8")
    code = main(["run", str(path), "--out", str(tmp_path / "out"), "--rig", str(rig), "--live"])
    assert code == 0
    err = capsys.readouterr().err
    import re

    assert re.search(r"http://127\.0\.0\.1:\d{2,5}/", err)


def test_control_chart_matches_a_direct_computation():
    rng = np.random.default_rng(4)
    t = np.sort(rng.uniform(0, 7200, 12))
    y = 0.5 + 1e-6 * t + rng.normal(0, 0.002, t.size)
    chart = check_standard_chart([{"time": a, "CL": b} for a, b in zip(t, y, strict=True)], "CL")
    fit = stats.linregress(t / 3600.0, y)
    assert chart["mean"] == pytest.approx(y.mean())
    assert chart["lcl"] == pytest.approx(y.mean() - 3 * y.std(ddof=1))
    assert chart["drift"]["per_hour"] == pytest.approx(fit.slope)
    assert chart["drift"]["std_error"] == pytest.approx(fit.stderr)
    assert chart["drift"]["p"] == pytest.approx(fit.pvalue)
    assert chart["drift"]["drifting"] == (fit.pvalue < 0.01)


def test_the_page_previews_the_augmentation_round_the_runner_then_adds(tmp_path):
    """A campaign whose PSE target is out of reach augments by D-optimality when its design
    is done: while the runner takes the design's last steps, the page shows the points the
    next round would add, and they are the ones the runner then journals."""
    from tunnelsid.campaign import load_campaign

    path = write_augmenting_campaign(tmp_path)
    cfg = load_campaign(path)
    out = tmp_path / "out"
    view = CampaignView(out, responses=["CD"], augment=(cfg.design["spec"], 3, "d"))
    rig = GatedRig(fast_rig())
    runner = threading.Thread(
        target=run_campaign, args=(path, out), kwargs={"rig": rig, "progress": False}
    )
    runner.start()
    preview = None
    try:
        step_until_blocked(rig, runner, 0)
        while runner.is_alive():
            rows, counts = journal_rows(out)
            snap = view.snapshot()
            planned = sum(counts["data"].values())
            if planned == 5 and len(rows) == 5:  # the design done, the round not added yet
                preview = snap["variance"]["next_augment"]
            step_until_blocked(rig, runner)
    finally:
        while runner.is_alive():
            rig.permits.release()
            runner.join(timeout=0.1)
    view.close()
    assert preview is not None and len(preview) == 3
    with contextlib.closing(sqlite3.connect(out / "journal.sqlite")) as db:
        added = [
            json.loads(r[0])
            for r in db.execute(
                "SELECT setpoints FROM steps WHERE origin = 'augment-1' AND kind = 'data'"
            )
        ]
    key = lambda p: (round(p["alpha"], 6), round(p["beta"], 6))  # noqa: E731
    assert sorted(map(key, added)) == sorted(map(key, preview))
