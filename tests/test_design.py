"""The experiment-design stage: test matrices and their figures of merit."""

from __future__ import annotations

import numpy as np
import pytest

import tunnelsid as ts
from tunnelsid.design import design
from tunnelsid.errors import BadInput


def spec(kind: str, factors: dict | None = None, **design_keys) -> dict:
    factors = factors or {
        "alpha": {"range": [-4.0, 20.0], "units": "deg"},
        "beta": {"range": [-10.0, 10.0], "units": "deg"},
        "de": {"range": [-10.0, 10.0], "units": "deg"},
    }
    return {"factors": factors, "design": {"kind": kind, "seed": 3, **design_keys}}


def test_two_level_factorial_is_d_and_g_optimal_for_the_linear_model():
    # X'X = N I for the 2^k factorial; the continuous optimum has M* = I (equivalence
    # theorem: f'f = p at every vertex), so both efficiencies are exactly 1.
    d = design(spec("full-factorial", model="linear"))
    f = d.figures
    assert f["n_runs"] == 8
    assert f["d_efficiency"] == pytest.approx(1.0, abs=1e-9)
    assert f["g_efficiency"] == pytest.approx(1.0, abs=1e-9)
    assert f["max_vif"] == pytest.approx(1.0, abs=1e-12)
    assert f["condition_number"] == pytest.approx(1.0, abs=1e-12)
    # average variance over the cube: trace((X'X)^-1 M_R) = (1 + 3 * 1/3) / 8
    assert f["i_criterion"] == pytest.approx(2.0 / 8.0, rel=1e-12)


def test_package_function_and_module_both_build_designs():
    d = ts.design(spec("full-factorial", model="linear"))
    assert len(d.matrix) == 8
