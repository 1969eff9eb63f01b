"""Acceptance of the indicial identification (issue 8), seeded, on a truth simulated by an
independent adaptive ODE solver (tests/test_indicial_support.py)."""

from __future__ import annotations

import numpy as np
import pytest
from test_indicial_support import HELD_OUT, LV, MOMENT_TRUTH, TERMS, TRUTH, dataset

from tunnelsid.model.indicial import validate
from tunnelsid.model.indicial_frequency import (
    fit_transfer_function,
    oscillation_components,
    transfer_function,
)
from tunnelsid.model.indicial_identify import identify, quasi_steady
from tunnelsid.report.indicial import components_figure, loops_figure

SIGMA = 0.004
GIVEN = {
    "static": TERMS["static"],
    "a_terms": TERMS["a"],
    "b_terms": TERMS["b"],
    "cq_terms": TERMS["q"],
}


def _coverage(models) -> tuple[float, dict[str, float]]:
    """Fraction of (parameter, seed) pairs with |estimate - truth| < 2 standard errors."""
    hits: dict[str, list[bool]] = {}
    for m in models:
        for part in TRUTH:
            z = np.abs(m.part(part).coefficients - TRUTH[part]["coefficients"]) / m.std_errors(part)
            for t, zi in zip(TRUTH[part]["terms"], z, strict=True):
                hits.setdefault(f"{part}:{t}", []).append(bool(zi < 2.0))
    pooled = float(np.mean([h for v in hits.values() for h in v]))
    return pooled, {k: float(np.mean(v)) for k, v in hits.items()}


def test_parameters_lie_within_two_standard_errors_in_ninety_percent_of_seeds():
    # Honest bounds cover the truth at 2 s.e. in 95.4 % of seeds. Pooled over 8 parameters x
    # 20 seeds (160 pairs) the 5 % binomial quantile of that rate is about 0.92, so >= 0.90
    # pooled is the acceptance line; per parameter (20 seeds) 0.8 is below the 1 % quantile.
    models = [identify(dataset(seed=100 + s, sigma=SIGMA), "CL", **GIVEN) for s in range(20)]
    pooled, per = _coverage(models)
    assert pooled >= 0.90, per
    assert min(per.values()) >= 0.80, per


def test_coloured_noise_widens_the_bounds_and_they_stay_honest():
    # AR(1) noise with coefficient 0.8 at the sample rate: the variance of a mean grows by
    # (1 + 0.8) / (1 - 0.8) = 9, so coloured standard errors are about 3x the white ones.
    # The lag window and residuals (not the noise itself) put the coloured s.e. a few %
    # low: a true coverage near 0.93, whose 5 % binomial quantile over 160 pairs is about
    # 0.90; the pooled line is kept at 0.88.
    models = [
        identify(dataset(seed=200 + s, sigma=SIGMA, ar=0.8), "CL", **GIVEN) for s in range(20)
    ]
    ratio = np.median([m.std_errors("a") / m.std_errors("a", white=True) for m in models])
    assert 2.0 < ratio < 4.0
    pooled, per = _coverage(models)
    assert pooled >= 0.88, per
    white_hits = np.mean(
        [
            np.abs(m.a.coefficients - TRUTH["a"]["coefficients"])
            < 2 * m.std_errors("a", white=True)
            for m in models
        ]
    )
    assert white_hits < 0.8  # the white bounds would claim far more than the data hold


def test_stepwise_selects_the_true_structure_in_ninety_percent_of_seeds():
    right = 0
    for s in range(10):
        m = identify(dataset(seed=300 + s, sigma=SIGMA), "CL")
        right += all([str(t) for t in m.part(p).terms] == TERMS[p] for p in TRUTH)
    assert right >= 9


def test_stepwise_finds_a_moment_like_truth_with_quadratic_lag_terms():
    # cubic static part, C_q(alpha), negative a: a(alpha), b(alpha) quadratic, not linear;
    # the slow lag (b ~ 4-12 1/s) makes a alpha^2 nearly collinear with static alpha^3
    right = 0
    for s in range(10):
        m = identify(dataset(seed=400 + s, sigma=0.001, truth="moment"), "CL")
        right += all(
            sorted(str(t) for t in m.part(p).terms) == sorted(MOMENT_TRUTH[p]["terms"])
            for p in MOMENT_TRUTH
        )
    assert right >= 9


def test_held_out_loops_within_1_5_noise_and_quasi_steady_clearly_worse():
    train, held = dataset(seed=7, sigma=SIGMA), dataset(HELD_OUT, seed=8, sigma=SIGMA)
    m, qs = identify(train, "CL"), quasi_steady(train, "CL")
    val = validate(m, held, reference=qs)
    # measured held-out data carry the noise itself: the floor is sigma; 1.5 sigma accepts
    for run in val["per_run"]:
        assert run["rms"] < 1.5 * SIGMA, run
    assert val["rms_reference"] > 3 * val["rms"]
    fig = loops_figure(m, held, reference=qs)
    assert len(fig.data) == 3 * held.sizes["run"]
    assert {t.name for t in fig.data} == {"measured", "indicial model", "quasi-steady"}


def test_transfer_function_fit_maps_back_to_the_truth_at_alpha0():
    # small-amplitude oscillations about 10 deg at seven reduced frequencies
    specs = [("osc", (10.0, 1.0, k)) for k in (0.03, 0.06, 0.1, 0.15, 0.2, 0.3, 0.4)]
    ds = dataset(specs, seed=9, sigma=0.002)
    tf = fit_transfer_function(ds, "CL", alpha0=10.0)
    got = tf.indicial()
    al = 10.0
    truth = {
        "a": 0.012 + 0.0006 * al,
        "b": 9.0 - 0.2 * al,
        "C_alpha": 0.09 - 2 * 0.002 * al,
        "C_q": 0.09,
    }
    for k, v in truth.items():
        # 1 deg amplitude: the alpha-dependence of a, b adds a bias of order (A/alpha)^2
        assert abs(got[k] - v) < 4 * got[f"{k}_std"] + 0.02 * abs(v), (k, got[k], v)
    exact = transfer_function(identify(dataset(seed=10, sigma=SIGMA), "CL"), 10.0)
    assert np.allclose(exact.indicial()["b"], truth["b"], rtol=0.03)
    assert exact.p[3] == pytest.approx(exact.indicial()["b"])


def test_in_phase_and_out_of_phase_components_match_the_truth_frequency_response():
    specs = [("osc", (10.0, 1.0, k)) for k in (0.05, 0.2, 0.4)]
    comp = oscillation_components(dataset(specs, seed=11, sigma=0.002), "CL")
    assert list(comp["k"].round(3)) == [0.05, 0.2, 0.4]
    s = 1j * comp["omega"].to_numpy()
    a, b, c_alpha, c_q = 0.018, 7.0, 0.05, 0.09
    H = c_alpha + LV * c_q * s - a * s / (s + b)  # the truth linearised at 10 deg
    assert np.all(np.abs(comp["in_phase"] - H.real) < 4 * comp["in_phase_std"] + 5e-4)
    assert np.all(np.abs(comp["out_of_phase"] - H.imag) < 4 * comp["out_of_phase_std"] + 5e-4)
    # the damping column is (C_q + lag contribution) per deg of q l/V
    tol = (4 * comp["out_of_phase_std"] + 5e-4) / comp["k"]
    assert np.all(np.abs(comp["damping"] - H.imag / comp["k"]) < tol)
    fig = components_figure(comp, "CL")  # one alpha0: an in-phase and an out-of-phase trace
    assert len(fig.data) == 2 and list(fig.data[0].x) == list(comp["k"])
