"""Diagnosis acceptance: each kind of missing effect is found, named and fixed; noise is not.

Every case simulates a tunnel test (seeded): a designed matrix with replicates and
randomised run order (or up/down sweeps, or dynamic oscillation runs), a truth holding one
effect that the starting model lacks, and Gaussian noise of known sigma. The acceptance rule
of issue 7: the starting model's rms is more than 2 sigma, the top suggestion involves the
right variables, and after adding it the rms residual is within 20 % of sigma.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tunnelsid.diagnose import diagnose
from tunnelsid.model import fit_terms

ALPHA = np.arange(-4.0, 20.1, 2.0)
BETA = np.array([-10.0, -5.0, 0.0, 5.0, 10.0])


def static_matrix(seed: int, reps: int = 2) -> tuple[pd.DataFrame, np.random.Generator]:
    """alpha x beta grid, a third of the points replicated ``reps`` more times, shuffled.

    Recorded alongside: run order, time (30 s per point), a measured qbar and a balance
    temperature (covariates that play no part unless a case says so), four blocks in time.
    """
    rng = np.random.default_rng(seed)
    A, B = np.meshgrid(ALPHA, BETA, indexing="ij")
    grid = pd.DataFrame({"alpha": A.ravel(), "beta": B.ravel()})
    rep = grid.sample(n=len(grid) // 3, random_state=seed)
    df = pd.concat([grid] + [rep] * reps, ignore_index=True)
    df = df.sample(frac=1.0, random_state=seed + 1).reset_index(drop=True)
    n = len(df)
    df["run_order"] = np.arange(n)
    df["time"] = 30.0 * df["run_order"]
    df["block"] = 1 + (df["run_order"] * 4) // n
    df["qbar"] = 2000.0 + rng.normal(0.0, 15.0, n)
    df["T_balance"] = 20.0 + rng.normal(0.0, 0.5, n)
    return df, rng


def check_found_and_fixed(df, response, start_terms, sigma, expected_vars, **kw):
    """The acceptance rule; returns the diagnosis and the improved model for more checks.

    Derived states are reported by their data column (``alpha_dot_lag125ms`` as
    ``alpha_dot``).
    """
    start = fit_terms(df, response, start_terms)
    assert start.rms_fit > 2.0 * sigma, "the case must start more than 2x above the noise"
    d = diagnose(df, start, **kw)
    top = d.suggestions[0]
    assert top.significant, d.summary()

    def matches(v, e):
        return v == e

    for e in expected_vars:
        assert any(matches(v, e) for v in top.variables), d.summary()
    for v in top.variables:
        assert v in start.variables or any(matches(v, e) for e in expected_vars), d.summary()
    better = d.add(top.id)
    # rms_fit of the right model is sigma * sqrt((N - p) / N) < sigma; 20 % is the rule
    assert better.rms_fit < 1.2 * sigma, d.summary()
    assert top.rms_after == pytest.approx(better.rms_fit, rel=1e-9)
    return d, better


def test_interaction_sideslip_alpha_coupling_is_found_and_named():
    df, rng = static_matrix(11)
    sigma = 2e-4
    a, b = df["alpha"], df["beta"]
    df["Cl"] = 5e-4 - 1.2e-3 * b - 5e-5 * a * b + rng.normal(0, sigma, len(df))
    d, better = check_found_and_fixed(df, "Cl", ["1", "alpha", "beta"], sigma, {"alpha", "beta"})
    top = d.suggestions[0]
    assert top.effect == "sideslip/alpha coupling"
    assert "alpha*beta" in [str(t) for t in top.terms]
    # replicates give the noise: SS_pe / sigma^2 ~ chi2(df_pe); 4 sd of chi2 is about
    # 4 * sqrt(2 / df_pe) in relative variance, halved for sigma
    df_pe = d.lack_of_fit["df_pe"]
    assert d.noise_sigma == pytest.approx(sigma, rel=2.0 * np.sqrt(2.0 / df_pe))
    assert d.lack_of_fit["p"] < 1e-6
    # the worst regions sit at the corners where alpha*beta is largest
    assert d.worst and {"alpha", "beta"} & set(d.worst[0]["where"])


def test_stall_break_is_found_near_its_angle():
    df, rng = static_matrix(12)
    sigma = 2e-3
    a = df["alpha"]
    df["CL"] = (
        0.2
        + 0.085 * a
        - 4e-4 * a**2
        - 0.02 * np.maximum(a - 14.0, 0) ** 2
        + rng.normal(0, sigma, len(df))
    )
    d, better = check_found_and_fixed(df, "CL", ["1", "alpha", "alpha^2"], sigma, {"alpha"})
    top = d.suggestions[0]
    assert top.kind == "break"
    assert top.effect.startswith("stall break near alpha =")
    # data every 2 deg: the knot is located to better than one spacing
    assert abs(top.knot - 14.0) < 2.0
    assert "break" in d.statement or "stall" in d.statement


def test_omitted_dynamic_pressure_is_found():
    df, rng = static_matrix(13)
    sigma = 2e-3
    n = len(df)
    df["qbar"] = np.where(rng.random(n) < 0.5, 1200.0, 2800.0) + rng.normal(0, 10.0, n)
    a = df["alpha"]
    base = 0.2 + 0.085 * a - 1.5e-3 * a**2
    df["CL"] = base * (1.0 + 1.2e-4 * (df["qbar"] - 2000.0)) + rng.normal(0, sigma, n)
    d, _ = check_found_and_fixed(df, "CL", ["1", "alpha", "alpha^2"], sigma, {"qbar"})
    assert d.suggestions[0].effect == "dynamic-pressure dependence"


def test_omitted_balance_temperature_is_found():
    df, rng = static_matrix(14)
    sigma = 5e-4
    n = len(df)
    df["T_balance"] = 15.0 + 10.0 * rng.random(n)
    a = df["alpha"]
    df["Cm"] = 0.02 - 0.01 * a + 4e-4 * (df["T_balance"] - 20.0) + rng.normal(0, sigma, n)
    d, _ = check_found_and_fixed(df, "Cm", ["1", "alpha"], sigma, {"T_balance"})
    assert d.suggestions[0].effect == "temperature dependence"


def test_drift_with_time_under_randomised_order_is_found():
    df, rng = static_matrix(15)
    sigma = 1e-3
    a, b = df["alpha"], df["beta"]
    df["Cm"] = (
        0.02 - 0.01 * a - 2e-4 * a**2 + 1e-4 * b + 3e-6 * df["time"] + rng.normal(0, sigma, len(df))
    )
    terms = ["1", "alpha", "alpha^2", "beta"]
    d, better = check_found_and_fixed(df, "Cm", terms, sigma, {"time"}, exclude=["T_balance"])
    assert d.suggestions[0].effect == "drift with time"
    # with the drift in the model, the noise from replicates drops to the true sigma
    assert better.noise_sigma < 1.3 * sigma
    assert d.noise_sigma > better.noise_sigma


def sweep_runs(seed: int, cycles: int = 2) -> tuple[pd.DataFrame, np.random.Generator]:
    """Alpha swept up then down in 1-deg steps, ``cycles`` times, beta 0."""
    rng = np.random.default_rng(seed)
    up = np.arange(-4.0, 20.1, 1.0)
    rows = []
    for c in range(cycles):
        for direction, values in ((1, up), (-1, up[::-1])):
            for v in values:
                rows.append({"alpha": v, "sweep": direction, "run": 2 * c + (direction < 0) + 1})
    df = pd.DataFrame(rows)
    df["time"] = 20.0 * np.arange(len(df))
    return df, rng


def test_sweep_direction_hysteresis_is_found():
    df, rng = sweep_runs(16)
    sigma = 2e-3
    a, s = df["alpha"], df["sweep"]
    loop = np.clip(a - 12.0, 0.0, 3.0)  # the loop opens at 12 deg and is full above 15 deg
    df["CL"] = 0.2 + 0.085 * a - 2.5e-3 * a**2 + 0.012 * s * loop + rng.normal(0, sigma, len(df))
    d, _ = check_found_and_fixed(df, "CL", ["1", "alpha", "alpha^2"], sigma, {"sweep"})
    assert d.suggestions[0].effect == "sweep-direction hysteresis"


def test_block_offset_is_found():
    df, rng = static_matrix(17)
    sigma = 1e-3
    a = df["alpha"]
    offsets = {1: 0.0, 2: 4e-3, 3: -3e-3, 4: 5e-3}
    df["Cm"] = (
        0.02 - 0.01 * a - 2e-4 * a**2 + df["block"].map(offsets) + rng.normal(0, sigma, len(df))
    )
    d, better = check_found_and_fixed(df, "Cm", ["1", "alpha", "alpha^2"], sigma, {"block"})
    top = d.suggestions[0]
    assert top.effect.startswith("block offset")
    assert len(top.terms) == 3  # four levels: three offsets relative to the constant
    # the fitted offsets at the block levels recover the truth within a few sigma/sqrt(n_b)
    levels = pd.DataFrame({"alpha": 0.0, "block": [1.0, 2.0, 3.0, 4.0]})
    shift = better.predict(levels) - better.predict(levels.iloc[[0] * 4])
    n_b = len(df) / 4
    assert shift == pytest.approx([0, 4e-3, -3e-3, 5e-3], abs=5 * sigma * np.sqrt(2 / n_b))


def oscillation_runs(seed: int, sigma: float) -> tuple[pd.DataFrame, float]:
    """Forced pitch oscillations with a first-order unsteady lag (exact discretisation).

    C = C_static(alpha) - x,  x_dot = -b x + a alpha_dot  (a in 1/deg, alpha_dot deg/s);
    alpha = alpha0 - A cos(omega t) so alpha_dot(0) = 0 and the start transient is small.
    """
    rng = np.random.default_rng(seed)
    b, a_lag, dt = 8.0, 0.012, 0.02
    frames = []
    run = 0
    for alpha0 in (4.0, 10.0):
        for omega in (1.0, 2.0, 3.0):
            run += 1
            t = np.arange(0.0, 6.0, dt)
            amp = 5.0
            alpha = alpha0 - amp * np.cos(omega * t)
            alpha_dot = amp * omega * np.sin(omega * t)
            x = np.zeros_like(t)
            phi = np.exp(-b * dt)
            for k in range(1, t.size):  # alpha_dot held over each step (zero-order hold)
                x[k] = phi * x[k - 1] + a_lag * (1 - phi) / b * alpha_dot[k - 1]
            cl = 0.2 + 0.085 * alpha - 1e-3 * alpha**2 - x
            frames.append(
                pd.DataFrame(
                    {
                        "run": run,
                        "time": t,
                        "alpha": alpha + rng.normal(0, 0.01, t.size),
                        "alpha_dot": alpha_dot + rng.normal(0, 0.05, t.size),
                        "CL": cl + rng.normal(0, sigma, t.size),
                    }
                )
            )
    return pd.concat(frames, ignore_index=True), a_lag / b


@pytest.mark.parametrize("rate_recorded", [True, False])
def test_unsteady_lag_on_dynamic_runs_is_found(rate_recorded):
    """With alpha_dot recorded, or derived from alpha(t) when the data lacks it."""
    sigma = 2e-3
    df, gain = oscillation_runs(18, sigma)
    source = "alpha_dot" if rate_recorded else "alpha"
    if not rate_recorded:
        df = df.drop(columns="alpha_dot")
    d, better = check_found_and_fixed(df, "CL", ["1", "alpha", "alpha^2"], sigma, {source})
    top = d.suggestions[0]
    assert top.effect.startswith("unsteady lag")
    assert top.variables == [source]  # the data column the lag state is built from
    # the lag state z = alpha_dot / (1 + tau s) with tau = 1/b = 125 ms gives C = -(a/b) z
    # exactly; the scan of tau is log-spaced in steps of about 16 %, then refined
    (lag,) = [str(t) for t in top.terms if str(t).startswith("alpha_dot_lag")]
    tau_ms = int(lag.removeprefix("alpha_dot_lag").removesuffix("ms"))
    assert tau_ms == pytest.approx(125, rel=0.16)
    j = [str(t) for t in better.terms].index(lag)
    assert better.coefficients[j] == pytest.approx(-gain, rel=0.15)


@pytest.mark.parametrize("seed", [21, 22, 23, 24, 25, 26])
def test_noise_only_flags_nothing(seed):
    df, rng = static_matrix(seed)
    df["sweep"] = np.where(df["run_order"] % 2 == 0, 1, -1)
    sigma = 1e-3
    a, b = df["alpha"], df["beta"]
    df["CL"] = 0.2 + 0.085 * a - 1.5e-3 * a**2 + 2e-4 * b**2 + rng.normal(0, sigma, len(df))
    model = fit_terms(df, "CL", ["1", "alpha", "alpha^2", "beta^2"])
    d = diagnose(df, model)
    assert d.n_candidates > 100  # every family was searched
    assert not any(s.significant for s in d.suggestions), d.summary()
    assert d.at_noise_floor and "noise floor" in d.statement
    assert d.worst == []
    assert d.to_json()["suggestions"] == [] or not d.to_json()["suggestions"][0]["significant"]


def test_unsteady_lag_time_constant_is_identified_from_schroeder_sweeps():
    """Broadband runs (Schroeder sweeps 0.2-3 Hz, beyond b = 5 1/s) given as the dynamic
    (run, time) Dataset: the rate alone cannot fit, the lag state with tau = 1/b does."""
    xr = pytest.importorskip("xarray")
    from tunnelsid.design.dynamic import schroeder_sweep

    rng = np.random.default_rng(19)
    b, a_lag, sigma = 5.0, 0.01, 2e-3
    runs = []
    for alpha0 in (4.0, 8.0, 12.0):
        ds = schroeder_sweep(alpha0, 4.0, 0.2, 3.0, 10.0, rate=50.0)
        t, alpha, alpha_dot = ds.time.values, ds.alpha.values, ds.alpha_dot.values
        x = np.zeros_like(t)
        phi = np.exp(-b * np.diff(t))
        for k in range(1, t.size):
            x[k] = phi[k - 1] * x[k - 1] + (1 - phi[k - 1]) / b * a_lag * alpha_dot[k - 1]
        cl = 0.2 + 0.085 * alpha - 1e-3 * alpha**2 - x + rng.normal(0, sigma, t.size)
        runs.append((alpha + rng.normal(0, 0.01, t.size), alpha_dot, ds.q.values, cl))
    names = ["alpha", "alpha_dot", "q", "CL"]
    data = xr.Dataset(
        {k: (("run", "time"), np.array([r[i] for r in runs])) for i, k in enumerate(names)},
        coords={"run": [1, 2, 3], "time": t},
        attrs={"l": 0.5, "V": 30.0},
    )
    from tunnelsid.diagnose import as_frame

    rows = as_frame(data)
    assert len(rows) == 3 * t.size and {"run", "time"} <= set(rows.columns)
    start = fit_terms(rows, "CL", ["1", "alpha", "alpha^2"])
    assert start.rms_fit > 2 * sigma
    d = diagnose(data, start)
    top = d.suggestions[0]
    assert top.effect.startswith("unsteady lag") and top.significant
    rate_only = [s for s in d.suggestions if [str(t) for t in s.terms] == ["alpha_dot"]]
    assert not rate_only or rate_only[0].rms_after > 1.5 * top.rms_after
    assert top.variables == ["alpha_dot"], d.summary()
    assert len(top.terms) == 1, d.summary()
    lag = str(top.terms[0])
    # the fine scan moves in steps of about 4 % around the coarse grid
    assert int(lag.removeprefix("alpha_dot_lag").removesuffix("ms")) == pytest.approx(200, rel=0.05)
    better = d.add("s1")
    assert better.rms_fit < 1.2 * sigma
    assert better.coefficients[-1] == pytest.approx(-a_lag / b, rel=0.05)


@pytest.mark.parametrize("seed", [31, 32, 33])
def test_coloured_noise_on_dynamic_runs_flags_nothing(seed):
    """AR(1) noise (rho = 0.9, the turbulence of a dynamic test) under white noise: a lag
    state or a run offset fits slow noise, so the tests divide F by the residuals'
    long-run variance ratio (about 16 here) and nothing is flagged."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(seed)
    frames = []
    for run, (alpha0, omega) in enumerate([(4.0, 1.0), (4.0, 2.0), (10.0, 1.0), (10.0, 3.0)]):
        t = np.arange(0.0, 6.0, 0.02)
        alpha = alpha0 - 5.0 * np.cos(omega * t)
        slow = lfilter([1.0], [1.0, -0.9], rng.normal(0, 1, t.size))
        noise = 2e-3 * slow / slow.std() + rng.normal(0, 8e-4, t.size)
        frames.append(
            pd.DataFrame(
                {
                    "run": run + 1,
                    "time": t,
                    "alpha": alpha,
                    "alpha_dot": 5.0 * omega * np.sin(omega * t),
                    "CL": 0.2 + 0.085 * alpha - 1e-3 * alpha**2 + noise,
                }
            )
        )
    df = pd.concat(frames, ignore_index=True)
    d = diagnose(df, fit_terms(df, "CL", ["1", "alpha", "alpha^2"]))
    assert d.at_noise_floor, d.summary()


def test_elevator_saturation_is_found_as_a_control_break():
    """Cm linear in de up to +-15 deg and flat beyond: two breaks in de."""
    rng = np.random.default_rng(41)
    A, D = np.meshgrid(np.arange(-4.0, 20.1, 4.0), np.arange(-25.0, 25.1, 5.0), indexing="ij")
    grid = pd.DataFrame({"alpha": A.ravel(), "de": D.ravel()})
    df = pd.concat([grid, grid.iloc[::4]], ignore_index=True)
    sigma = 1e-3
    df["Cm"] = (
        0.02 - 0.01 * df.alpha - 0.015 * np.clip(df.de, -15, 15) + rng.normal(0, sigma, len(df))
    )
    d, _ = check_found_and_fixed(df, "Cm", ["1", "alpha", "de"], sigma, {"de"})
    top = d.suggestions[0]
    assert top.effect.startswith("control break near de =")
    knots = sorted(f.knot for t in top.terms for f in t.factors if f.is_hinge)
    assert knots == pytest.approx([-15, 15], abs=2.5)  # de spacing is 5 deg


def test_dihedral_change_past_stall_is_a_coupling_break():
    df, rng = static_matrix(42)
    sigma = 1e-3
    a, b = df["alpha"], df["beta"]
    df["CY"] = -0.02 * b + 1e-3 * b * np.maximum(a - 10.0, 0) + rng.normal(0, sigma, len(df))
    d, _ = check_found_and_fixed(df, "CY", ["1", "alpha", "beta"], sigma, {"alpha", "beta"})
    assert d.suggestions[0].kind == "break_coupling"
    assert abs(d.suggestions[0].knot - 10.0) < 2.0


def test_engineers_loop_on_the_gtm_table_finds_its_stall_break():
    """Another aircraft: the NASA GTM T-2 normal-force table (packaged, interpolated) breaks
    near alpha 14-16 deg. From a cubic MOF model, the loop diagnose -> add s1 -> ... names
    the stall break first and ends at the noise floor."""
    from tunnelsid import fit
    from tunnelsid.rig.truth import load_truth

    rng = np.random.default_rng(43)
    A, B = np.meshgrid(np.arange(-4.0, 24.1, 1.0), [-8.0, -4.0, 0.0, 4.0, 8.0], indexing="ij")
    df = pd.DataFrame({"alpha": A.ravel(), "beta": B.ravel()})
    df = pd.concat([df, df.iloc[::3]], ignore_index=True)
    sigma = 2e-3
    truth = load_truth({"kind": "gtm"})
    df["CZ"] = truth({"alpha": df.alpha.to_numpy(), "beta": df.beta.to_numpy()})["CZ"]
    df["CZ"] += rng.normal(0, sigma, len(df))
    model = fit(df, "CZ", factors=["alpha", "beta"], max_order=3)
    assert model.rms_fit > 5 * sigma
    d = diagnose(df, model)
    top = d.suggestions[0]
    assert top.kind == "break" and 13.0 <= top.knot <= 17.0, d.summary()
    assert d.add("s1").rms_fit < model.rms_fit / 5
    for _ in range(5):
        if d.at_noise_floor:
            break
        d = diagnose(df, d.add("s1"))
    assert d.at_noise_floor, d.summary()
    # the table is piecewise linear between 1-5 deg breakpoints: a few hinges leave a
    # little interpolation misfit, well under the factor 2 a missing effect would show
    assert d.rms_residual < 1.5 * sigma
    assert len(d.history) >= 3
