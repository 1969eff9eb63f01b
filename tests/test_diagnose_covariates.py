"""Covariates that correlate with the factors are not credited with the factors' structure.

In a randomised run order the approach direction of alpha (``sweep``) is mostly +1 at high
alpha and -1 at low alpha: a step function of alpha. When the model misses a nonlinearity
in alpha, sweep terms can soak it up; they must then not be flagged as hysteresis, while a
real hysteresis on the same data still is.
"""

import numpy as np
import pandas as pd
import pytest

import tunnelsid as ts
from tunnelsid.diagnose import diagnose

SIGMA = 0.002  # noise of the simulated coefficient


def _campaign(seed: int, hysteresis: float = 0.0) -> pd.DataFrame:
    """A D-optimal cubic design in alpha and beta run in its randomised order."""
    rng = np.random.default_rng(seed)
    spec = {
        "factors": {"alpha": {"range": [-4, 20]}, "beta": {"range": [-10, 10]}},
        "design": {
            "kind": "d-optimal",
            "model": "cubic",
            "runs": 60,
            "center_points": 4,
            "seed": seed,
        },
    }
    matrix = ts.design(spec).matrix
    alpha, beta = matrix["alpha"].to_numpy(float), matrix["beta"].to_numpy(float)
    previous = np.r_[0.0, alpha[:-1]]
    sweep = np.where(alpha >= previous, 1.0, -1.0)
    # a stall break at 13 deg and curvature below 8 deg: not a cubic polynomial
    cl = 0.1 + 0.08 * alpha - 0.06 * np.maximum(alpha - 13.0, 0.0) ** 1.5
    cl = cl + 0.0004 * np.maximum(8.0 - alpha, 0.0) ** 2 + 0.001 * alpha * beta
    cl = cl + hysteresis * sweep * np.maximum(alpha - 12.0, 0.0)
    return pd.DataFrame(
        {
            "alpha": alpha,
            "beta": beta,
            "sweep": sweep,
            "time": np.arange(alpha.size) * 10.0,
            "CL": cl + rng.normal(0.0, SIGMA, alpha.size),
        }
    )


@pytest.mark.parametrize("seed", range(6))
def test_sweep_is_not_mistaken_for_hysteresis_when_the_model_misses_a_stall(seed):
    data = _campaign(seed)
    assert abs(np.corrcoef(data["sweep"], data["alpha"])[0, 1]) > 0.3, "sweep tracks alpha"
    model = ts.fit(data, response="CL", terms="1,alpha,beta,alpha*beta,alpha^2,alpha^3")
    d = diagnose(data, model)
    flagged = [s for s in d.suggestions if s.significant]
    assert flagged, "the missing stall is significant"
    assert all("sweep" not in s.variables for s in flagged), [s.effect for s in flagged]
    assert set(flagged[0].variables) == {"alpha"}


@pytest.mark.parametrize("seed", range(3))
def test_a_real_hysteresis_is_found_by_the_engineers_loop_beside_a_missing_stall(seed):
    """With a stall missing too, the hysteresis shows once the stall is in: diagnose, add
    the top suggestion, diagnose again (at most three rounds)."""
    # 0.02 per deg above 12 deg: at 20 deg the branches differ by 0.32 = 160 sigma
    data = _campaign(seed, hysteresis=0.02)
    model = ts.fit(data, response="CL", terms="1,alpha,beta,alpha*beta,alpha^2,alpha^3")
    added = []
    for _ in range(3):
        d = diagnose(data, model)
        if d.at_noise_floor:
            break
        added.append(d.suggestions[0])
        model = d.add(d.suggestions[0].id)
    assert any("sweep" in s.variables for s in added), [s.effect for s in added]
    assert model.rms_fit < 2.0 * SIGMA


def test_a_drift_names_the_covariates_it_cannot_be_told_apart_from():
    """Time and a temperature that rises with it explain a drift equally well: the
    suggestion takes one and names the other as an alias, in the JSON and the sentence."""
    rng = np.random.default_rng(3)
    n = 60
    alpha = rng.permutation(np.repeat(np.linspace(-4.0, 16.0, 6), n // 6))
    time = np.arange(n) * 15.0
    data = pd.DataFrame(
        {
            "alpha": alpha,
            "time": time,
            "T0": 293.0 + 0.004 * time + rng.normal(0.0, 0.01, n),
            "Cm": 0.02 - 0.01 * alpha + 3e-6 * time + rng.normal(0.0, SIGMA / 4, n),
        }
    )
    model = ts.fit(data, response="Cm", terms="1,alpha")
    top = diagnose(data, model).suggestions[0]
    assert top.significant
    own, alias = set(top.variables) - {"alpha"}, set(top.aliases)
    assert own | alias == {"time", "T0"} and not own & alias, (top.variables, top.aliases)
    assert "cannot be told apart" in top.explanation
    assert top.to_json()["aliases"] == top.aliases
