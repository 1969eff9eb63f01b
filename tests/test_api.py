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
