"""The top-level Python API of CONVENTIONS: ts.design, ts.fit, ts.diagnose, ts.load."""

import importlib

import numpy as np
import pandas as pd

import tunnelsid as ts


def test_design_and_diagnose_stay_callable_after_their_stage_packages_are_imported():
    importlib.import_module("tunnelsid.design")
    importlib.import_module("tunnelsid.diagnose")
    spec = {
        "factors": {"alpha": {"range": [-4.0, 20.0]}},
        "design": {"kind": "full-factorial", "model": "linear"},
    }
    assert ts.design(spec).figures["n_runs"] == 2
    rng = np.random.default_rng(0)
    alpha = np.repeat(np.linspace(-4.0, 20.0, 7), 3)
    data = pd.DataFrame({"alpha": alpha, "CL": 0.1 + 0.08 * alpha + rng.normal(0, 1e-3, 21)})
    model = ts.fit(data, response="CL", terms="1,alpha")
    d = ts.diagnose(data, model)
    assert d.at_noise_floor, d.summary()
    assert d.to_json()["response"] == "CL"
    assert ts.load(data).sizes["point"] == 21


def test_fit_refuses_an_unknown_option_by_name_and_takes_the_fitters_own():
    import pytest

    from tunnelsid.errors import BadInput

    alpha = np.linspace(-4.0, 20.0, 13)
    data = pd.DataFrame({"alpha": alpha, "CL": 0.1 + 0.08 * alpha + 1e-3 * np.sin(7 * alpha)})
    with pytest.raises(BadInput, match=r"unknown option 'max_term' for MOF selection") as exc:
        ts.fit(data, response="CL", factors=["alpha"], max_term=3)
    assert "max_terms" in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(BadInput, match=r"unknown option 'prune' for least squares on terms"):
        ts.fit(data, response="CL", terms="1,alpha", prune=False)  # a MOF option, not LS
    assert len(ts.fit(data, response="CL", factors=["alpha"], max_terms=2).terms) <= 2
    assert ts.fit(data, response="CL", terms="1,alpha", method="ls").info["method"] == "ls"
    for extra in ({}, {"exclude_outliers": True}):  # the fitters' internal row map is no option
        with pytest.raises(BadInput, match=r"unknown option 'data_rows'"):
            ts.fit(data, response="CL", terms="1,alpha", data_rows=np.arange(13) + 5, **extra)
    assert "data_rows" not in str(exc.value)
