"""Shared fixtures. Tests that read ../shared/data skip with a reason where it is absent."""

from __future__ import annotations

import contextlib
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture
def shared_data() -> Path:
    """The folder of real NASA data files beside the repo (skips when absent)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real NASA data not present at {SHARED_DATA} (as in a fresh clone)")
    return SHARED_DATA


@pytest.fixture
def f16_dml(shared_data: Path) -> Path:
    path = shared_data / "F16_aero.dml"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    return path


@pytest.fixture
def gtm_mat(shared_data: Path) -> Path:
    path = shared_data / "GTM_T2_aerodatabase.mat"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    return path


SIM_RIG = REPO / "rigs" / "sim.toml"

#: (section, key) -> value: fast servos and fan on a virtual clock, so tests do not wait
FAST = {
    ("flow", "rate"): "20000.0",
    ("flow", "tau"): "0.05",
    ("axes", "rate"): "200.0",
    ("axes", "wn"): "40.0",
    ("sim", "speed"): "0.0",
}


def fast_rig_text(extra_faults: str = "") -> str:
    """rigs/sim.toml with the FAST values (same balance, model and envelope)."""
    out, section = [], ""
    for line in SIM_RIG.read_text(encoding="utf-8").splitlines():
        head = re.match(r"^\s*\[+\s*([\w.]+)\s*\]+", line)
        if head:
            section = head.group(1).split(".")[0]
        key = re.match(r"^\s*(\w+)\s*=", line)
        if key and (section, key.group(1)) in FAST:
            line = f"{key.group(1)} = {FAST[(section, key.group(1))]}"
        out.append(line)
        if head and section == "faults" and extra_faults:
            out.append(extra_faults)
    return "\n".join(out) + "\n"


CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")


@dataclass
class RenderedPage:
    """What headless Chromium made of a page: plotly figures, those with an SVG, errors."""

    n_plots: int
    n_rendered: int
    n_scatter_points: int
    errors: list


@contextlib.contextmanager
def chromium(profile: Path):
    """A headless Debian Chromium driven by selenium (chromedriver), closed on exit.
    Skips the test where chromium or chromedriver is not installed."""
    if not (CHROMIUM.exists() and (CHROMEDRIVER.exists() or shutil.which("chromedriver"))):
        pytest.skip("Debian chromium and chromium-driver are not installed")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        f"--user-data-dir={profile}",
    ):
        opts.add_argument(arg)
    opts.binary_location = str(CHROMIUM)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver_path = str(CHROMEDRIVER) if CHROMEDRIVER.exists() else shutil.which("chromedriver")
    driver = webdriver.Chrome(service=Service(driver_path), options=opts)
    try:
        driver.set_page_load_timeout(60)
        yield driver
    finally:
        driver.quit()


def render_in_chromium(path: Path, profile: Path, n_figures: int) -> RenderedPage:
    """Open ``path`` in Debian's headless Chromium (selenium + chromedriver), wait until
    ``n_figures`` plotly figures have drawn, and collect the SEVERE console messages.
    Skips the test where chromium or chromedriver is not installed."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    with chromium(profile) as driver:
        driver.get(Path(path).resolve().as_uri())
        WebDriverWait(driver, 60).until(
            lambda drv: (
                len(drv.find_elements(By.CSS_SELECTOR, ".js-plotly-plot .main-svg")) >= n_figures
            )
        )
        plots = driver.find_elements(By.CSS_SELECTOR, ".js-plotly-plot")
        rendered = [p for p in plots if p.find_elements(By.CSS_SELECTOR, "svg.main-svg")]
        points = driver.find_elements(By.CSS_SELECTOR, ".scatterlayer .point")
        logs = driver.get_log("browser")
    errors = [e for e in logs if e.get("level") == "SEVERE"]
    return RenderedPage(len(plots), len(rendered), len(points), errors)
