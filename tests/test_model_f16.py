"""Acceptance on the F-16 Cm(alpha, de) table (NASA TP-1538 via F16_aero.dml, packaged as
``tunnelsid/resources/f16_aero.json``): MOF from a designed, noisy sample against the best
polynomial of the same order fitted to the table itself and against the form of Morelli's
1998 global F-16 model."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.stats import qmc

from tunnelsid.model import fit_mof, fit_terms
from tunnelsid.rig.f16 import load_tables
from tunnelsid.tables import lookup
from tunnelsid.terms import polynomial_terms

MORELLI_1998 = ["1", "alpha", "de", "alpha*de", "de^2", "alpha^2*de", "de^3", "alpha*de^2"]
SIGMA = 0.005  # balance noise on Cm, about 2 % of the table's spread (+-0.25)
ORDER = 5


def _cm_table():
    axes, bps, values = load_tables().tables["Cm0"]
    assert axes == ("de", "alpha")

    def cm(alpha, de):
        return lookup(bps, values, [np.asarray(de, float), np.asarray(alpha, float)])

    A, D = np.meshgrid(bps[1], bps[0])
    grid = pd.DataFrame({"alpha": A.ravel(), "de": D.ravel()})
    grid["Cm"] = cm(grid.alpha, grid.de)
    return cm, grid


def _designed_sample(cm, seed: int) -> pd.DataFrame:
    """128-point scrambled Sobol matrix over alpha [-10, 45], de [-24, 24] deg, with 8 points
    repeated twice more (replicates for pure error), Gaussian noise SIGMA on Cm."""
    rng = np.random.default_rng(seed)
    u = qmc.Sobol(2, scramble=True, seed=seed).random(128)
    pts = pd.DataFrame({"alpha": -10 + 55 * u[:, 0], "de": -24 + 48 * u[:, 1]})
    pts = pd.concat([pts, pts.iloc[:8], pts.iloc[:8]], ignore_index=True)
    pts["Cm"] = cm(pts.alpha, pts.de) + rng.normal(0, SIGMA, len(pts))
    return pts


def _rms(model, grid: pd.DataFrame) -> float:
    return float(np.sqrt(np.mean((model.predict(grid) - grid.Cm) ** 2)))


def test_f16_cm_mof_beats_morellis_form_and_nears_the_best_same_order_polynomial(capsys):
    cm, grid = _cm_table()
    # the best order-5 polynomial fitted to the 60 table values themselves (de has 5 levels
    # in the table, so its own power stops at 4): the floor for any order-5 model
    best = fit_terms(grid, "Cm", polynomial_terms(["alpha", "de"], ORDER, {"de": 4}))
    e_best = _rms(best, grid)
    rows = []
    for seed in range(5):
        pts = _designed_sample(cm, seed)
        mof = fit_mof(pts, "Cm", ["alpha", "de"], max_order=ORDER)
        morelli = fit_terms(pts, "Cm", MORELLI_1998)
        assert mof.info["selection"]["noise_bound"]["source"] == "replicates"
        rows.append((seed, len(mof.terms), _rms(mof, grid), _rms(morelli, grid), mof.noise_sigma))
    with capsys.disabled():
        print(f"\nF-16 Cm(alpha, de) rms error over the {len(grid)}-point table grid")
        print(f"  best order-{ORDER} polynomial fitted to the table itself: {e_best:.4f}")
        for seed, p, e_mof, e_mor, s in rows:
            print(
                f"  seed {seed}: MOF {p} terms {e_mof:.4f} ({e_mof / e_best:.2f} x best),"
                f" Morelli 1998 form {e_mor:.4f}; sigma from replicates {s:.4f}"
            )
    e_mof = np.array([r[2] for r in rows])
    e_mor = np.array([r[3] for r in rows])
    # MOF's selection from 144 noisy points beats the fixed 8-term form on every sample ...
    assert np.all(e_mof < e_mor)
    # ... and stays within 1.7x of the order's floor (the floor uses the noise-free table;
    # the gap is the noise and the terms PSE could not afford)
    assert np.median(e_mof) < 1.7 * e_best
    # the sampled table is no polynomial: its model error, not the noise, dominates
    assert e_best > 1.5 * SIGMA


@pytest.mark.parametrize("seed", [0])
def test_f16_cm_mof_reports_lack_of_fit_against_pure_error(seed):
    cm, _ = _cm_table()
    pts = _designed_sample(cm, seed)
    low = fit_mof(pts, "Cm", ["alpha", "de"], max_order=2)
    # a quadratic cannot follow the table's breaks in alpha: lack of fit is significant
    assert low.lack_of_fit is not None and low.lack_of_fit["p"] < 1e-3
    assert low.noise_sigma == pytest.approx(SIGMA, rel=0.5)  # 16 pure-error dof
