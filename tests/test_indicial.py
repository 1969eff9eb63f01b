"""Indicial unsteady models: discretisation, identification, JSON, xarray, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from test_indicial_support import HELD_OUT, LV, TERMS, TRAIN, TRUTH, clean_response, dataset

from tunnelsid import BadInput
from tunnelsid.model import indicial_lag as eng
from tunnelsid.model.indicial import IndicialModel, Part, dynamic_runs, simulate
from tunnelsid.model.indicial_identify import identify, quasi_steady
from tunnelsid.terms import parse_terms

SIGMA = 0.004


def truth_model() -> IndicialModel:
    parts = {
        p: Part(parse_terms(TRUTH[p]["terms"]), np.array(TRUTH[p]["coefficients"])) for p in TRUTH
    }
    return IndicialModel("CL", 0.25, 10.0, parts["static"], parts["q"], parts["a"], parts["b"])


def test_simulate_matches_an_adaptive_ode_solution_of_the_state():
    # 200 Hz samples of a 12 rad/s oscillation: first-order hold on a*alpha_dot and b at the
    # interval's mid alpha are O(h^2) accurate, (omega h)^2 / 8 = 7e-4 of the lag amplitude.
    t = np.arange(0, 3, 0.005)
    om = 12.0
    al, ad = 10 + 5 * np.sin(om * t), 5 * om * np.cos(om * t)
    m = truth_model()

    def rhs(tt, x):
        a_ = 10 + 5 * np.sin(om * tt)
        return [-(9 - 0.2 * a_) * x[0] + (0.012 + 0.0006 * a_) * 5 * om * np.cos(om * tt)]

    x = solve_ivp(rhs, (0, t[-1]), [0.0], t_eval=t, rtol=1e-11, atol=1e-13).y[0]
    static = 0.1 + 0.09 * al - 0.002 * al**2 + LV * 0.09 * ad
    C = simulate(m, al, ad, ad, t)
    amplitude = np.max(np.abs(x))
    assert np.max(np.abs(C - (static - x))) < 1e-3 * amplitude


def test_state_scan_equals_the_sample_by_sample_recursion_even_over_long_decays():
    # 50,000 samples with b h up to 5: the blocked cumulative sums must not overflow
    rng = np.random.default_rng(3)
    z = rng.uniform(0.0, 5.0, 50_000)
    w = rng.standard_normal((2, z.size))
    x = eng.state_scan(z, w)
    ref = np.zeros_like(x)
    phi = np.exp(-z)
    for k in range(z.size):
        ref[:, k + 1] = phi[k] * ref[:, k] + w[:, k]
    assert np.all(np.isfinite(x))
    assert np.max(np.abs(x - ref)) < 1e-11


def test_discretisation_derivatives_match_finite_differences():
    h = np.full(5, 0.01)
    for b in (1e-6, 0.5, 30.0, 800.0):
        d, dp, dm = (eng.discretise(h, b + e) for e in (0.0, 1e-6 * max(b, 1), -1e-6 * max(b, 1)))
        step = 2e-6 * max(b, 1)
        for name in ("phi", "g_now", "g_next"):
            numeric = (getattr(dp, name) - getattr(dm, name)) / step
            assert np.allclose(getattr(d, f"d{name}_db"), numeric, rtol=1e-5, atol=1e-12)


def test_identify_recovers_the_truth_structure_and_coefficients():
    m = identify(dataset(seed=11), "CL")
    for part in ("static", "q", "a", "b"):
        assert [str(t) for t in m.part(part).terms] == TERMS[part]
        se = m.std_errors(part)
        err = np.abs(m.part(part).coefficients - TRUTH[part]["coefficients"])
        assert np.all(err < 4 * se), (part, err / se)
    # the ML noise estimate is the injected sigma within its sampling error (~1 %)
    assert m.noise_sigma == pytest.approx(SIGMA, rel=0.05)
    assert m.info["converged"]


def test_held_out_predictions_are_at_the_noise_floor_and_quasi_steady_is_far_worse():
    train = dataset(seed=2)
    m = identify(train, "CL")
    qs = quasi_steady(train, "CL")
    held = dataset(HELD_OUT, seed=3)
    measured = [held["CL"].isel(run=i).values[: p.size] for i, p in enumerate(m.predict(held))]
    rms = np.sqrt(
        np.mean(
            np.concatenate([p - y for p, y in zip(m.predict(held), measured, strict=True)]) ** 2
        )
    )
    rms_qs = np.sqrt(
        np.mean(
            np.concatenate([p - y for p, y in zip(qs.predict(held), measured, strict=True)]) ** 2
        )
    )
    # against measurements the floor is the noise itself; 1.5x is the acceptance margin
    assert rms < 1.5 * SIGMA
    assert rms_qs > 3 * rms
    assert not qs.has_lag and qs.b.terms == []


def test_given_terms_are_used_as_given_and_a_fixed_static_model_is_not_reidentified():
    static = {"terms": TERMS["static"], "coefficients": TRUTH["static"]["coefficients"]}
    m = identify(dataset(seed=4), "CL", static=static, a_terms=["1"], b_terms="1", cq_terms=["1"])
    assert m.static_fixed and m.std_errors("static") is None
    assert [str(t) for t in m.a.terms] == ["1"] and [str(t) for t in m.b.terms] == ["1"]
    assert m.parameters == ["q:1", "a:1", "b:1"]


def test_json_round_trip_keeps_the_conventions_shape_and_predictions():
    m = identify(dataset(seed=5), "CL")
    obj = json.loads(json.dumps(m.to_json()))
    for key in ("response", "l", "V", "static", "a", "b", "q", "rms_fit", "std_errors"):
        assert key in obj
    assert obj["a"]["terms"] == TERMS["a"] and len(obj["std_errors"]["b"]) == 2
    back = IndicialModel.from_json(json.dumps(obj))
    held = dataset(HELD_OUT[:2], seed=0)
    for p, q in zip(m.predict(held), back.predict(held), strict=True):
        assert np.allclose(p, q, rtol=0, atol=1e-12)
    assert np.allclose(back.covariance, m.covariance)


def test_to_xarray_gives_a_b_cq_on_the_grid_with_standard_errors():
    m = identify(dataset(seed=6), "CL")
    grid = np.arange(0.0, 22.0, 2.0)
    ds = m.to_xarray(grid)
    assert np.allclose(
        ds["CL_a"].values, 0.012 + 0.0006 * grid, atol=5 * ds["CL_a_std"].values.max()
    )
    assert np.allclose(ds["CL_b"].values, 9 - 0.2 * grid, atol=5 * ds["CL_b_std"].values.max())
    assert ds["CL_b"].attrs["units"] == "1/s" and ds["CL_a"].attrs["units"] == "1/deg"
    assert np.all(ds["CL_q_std"].values > 0)
    assert IndicialModel.from_json(ds.attrs["indicial_json"]).response == "CL"


def test_csv_rows_with_a_run_column_load_as_runs(tmp_path):
    ds = dataset(TRAIN[:2], seed=0)
    runs = dynamic_runs(ds)
    rows = []
    for r in runs:
        for k in range(r.n):
            rows.append(
                {
                    "run": r.run,
                    "time": 100.0 + r.time[k],
                    "alpha": r["alpha"][k],
                    "q": r["q"][k],
                    "alpha_dot": r["alpha_dot"][k],
                    "CL": r["CL"][k],
                    "V": 10.0,
                }
            )
    import pandas as pd

    path = tmp_path / "dyn.csv"
    pd.DataFrame(rows).to_csv(path, index=False)
    back = dynamic_runs(path, ["CL"], l=0.25)
    assert [r.n for r in back] == [r.n for r in runs]
    assert back[0].V == 10.0 and back[0].time[0] == 0.0
    assert np.allclose(back[1]["CL"], runs[1]["CL"])


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda ds: ds.drop_vars("CL"), "no variable 'CL'"),
        (lambda ds: ds.drop_attrs(), "no l"),
        (lambda ds: ds.drop_vars("alpha"), "no variable 'alpha'"),
    ],
)
def test_bad_dynamic_data_is_a_one_line_bad_input(change, message):
    ds = change(dataset(TRAIN[:2], seed=0))
    with pytest.raises(BadInput, match=message):
        identify(ds, "CL")


def test_nan_inside_a_run_is_refused_while_trailing_padding_is_accepted():
    ds = dataset(TRAIN[:2], seed=0)  # run 1 is shorter: padded with NaN at its end
    assert np.isnan(ds["CL"].values[1, -1]) or np.isnan(ds["CL"].values[0, -1])
    bad = ds.copy(deep=True)
    bad["CL"][0, 50] = np.nan
    with pytest.raises(BadInput, match="NaN inside the run"):
        identify(bad, "CL")


def test_clean_truth_is_reproduced_by_the_truth_model():
    # the independent ODE truth and tunnelsid's discretisation agree far below the noise
    held = dataset(HELD_OUT, sigma=0.0)
    for p, c in zip(truth_model().predict(held), clean_response(HELD_OUT), strict=True):
        assert np.max(np.abs(p - c)) < 0.05 * SIGMA
