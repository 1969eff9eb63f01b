"""Shared fixtures. Tests that read ../shared/data skip with a reason where it is absent."""

from __future__ import annotations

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
