"""The sequential database strategy (issue 12, part B): rounds chosen by the live models."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.stats import qmc

from tunnelsid.campaign.sequential import best_of, check_start, choose_points, fit_family, judge
from tunnelsid.errors import BadInput
from tunnelsid.rig.stall import ALPHA_STALL, smooth_stall

FACTORS = ["alpha", "beta", "de"]
LO, HI = np.array([-4.0, -10.0, -10.0]), np.array([20.0, 10.0, 10.0])
SIGMA = {"CL": 1e-3, "Cm": 5e-4}


def _measure(X: np.ndarray, rng: np.random.Generator) -> pd.DataFrame:
    df = pd.DataFrame(X, columns=FACTORS)
    t = smooth_stall(df)
    for r, s in SIGMA.items():
        df[r] = t[r] + rng.normal(0.0, s, len(df))
    return df


def _start(n: int = 32, seed: int = 3) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    X = LO + qmc.Sobol(3, seed=seed).random(n) * (HI - LO)
    centre = np.tile([8.0, 0.0, 0.0], (4, 1))  # replicates: the pure error
    return _measure(np.vstack([X, centre]), rng)


def _candidates(n: int = 512) -> pd.DataFrame:
    return pd.DataFrame(LO + qmc.Sobol(3, seed=9).random(n) * (HI - LO), columns=FACTORS)


def test_the_family_holds_models_with_and_without_the_local_basis_and_picks_by_press():
    fam = fit_family(_start(), "CL", FACTORS, max_order=3, splines={"alpha": 3})
    assert set(fam) == {
        "MOF order 2",
        "MOF order 3",
        "MOF order 2 + local alpha^3",
        "MOF order 3 + local alpha^3",
    }
    best = best_of(fam)
    press = {k: m.info["press_rms"] for k, m in fam.items()}
    assert press[best] == min(press.values())


def test_new_points_go_where_the_models_disagree_and_the_variance_is_high():
    data = _start()
    fams = {r: fit_family(data, r, FACTORS, max_order=3, splines={"alpha": 3}) for r in SIGMA}
    cand = _candidates()
    points, why = choose_points(fams, cand, 16, FACTORS)
    assert len(points) == 16 and len(np.unique(points.to_numpy(), axis=0)) == 16
    # the stall is where polynomial and local models part: the batch leans past it
    # (a uniform batch has a fraction 6/24 of its alpha beyond 14 deg)
    share = float(np.mean(points["alpha"] >= ALPHA_STALL))
    assert share > 6 / 24
    # greedy with the variance update: the batch spreads, no two points nearly coincide
    U = (points.to_numpy() - LO) / (HI - LO)
    gaps = np.sqrt(((U[:, None, :] - U[None, :, :]) ** 2).sum(-1))[np.triu_indices(16, 1)]
    assert gaps.min() > 0.05
    assert all(0.0 <= p["disagreement"] <= 1.0 for p in why["points"])


def test_a_round_is_judged_on_its_targets():
    data = _start()
    fams = {r: fit_family(data, r, FACTORS, max_order=3, splines={"alpha": 3}) for r in SIGMA}
    cand = _candidates(256)
    loose = judge(fams, None, cand, interval_target={"CL": 1.0, "Cm": 1.0})
    assert loose.targets_met and not loose.unmet
    tight = judge(fams, None, cand, interval_target={"CL": 1e-6})
    assert not tight.targets_met and tight.unmet == ["CL prediction interval"]
    # a confirmation target without confirmation points is never met
    blind = judge(fams, None, cand, confirmation_rms={"CL": 1.0})
    assert not blind.targets_met and blind.unmet == ["CL confirmation rms"]
    assert "PI +-" in loose.text()


def test_the_start_must_have_the_levels_the_search_needs():
    grid = pd.DataFrame({"alpha": [0.0, 10.0, 20.0] * 4, "beta": np.linspace(-10, 10, 12)})
    with pytest.raises(BadInput, match="'alpha' has 3 distinct levels"):
        check_start(grid, ["alpha", "beta"], 3, {})
    five = grid.assign(alpha=np.linspace(0.0, 20.0, 5)[np.arange(12) % 5])
    check_start(five, ["alpha"], 3, {})  # a cubic needs 4 levels
    with pytest.raises(BadInput, match="local basis of order 3"):
        check_start(five, ["alpha"], 3, {"alpha": 3})  # a cubic hinge: 2 below, 4 above
    check_start(grid.assign(alpha=np.linspace(0, 20, 12)), ["alpha", "beta"], 3, {"alpha": 3})


def _campaign(tmp_path, stop: dict):
    from conftest import fast_rig_text

    from tunnelsid.campaign.config import campaign_from_dict

    rig = tmp_path / "rig.toml"
    text = fast_rig_text().replace('kind = "f16"', STALL_TRUTH)
    rig.write_text(text, encoding="utf-8")
    raw = {
        "campaign": {"name": "sequential", "rig": str(rig)},
        "design": {
            "kind": "sobol",
            "runs": 24,
            "center_points": 3,
            "order": "travel",
            "blocks": 2,
            "seed": 5,
            "factors": {
                "alpha": {"range": [-4.0, 20.0]},
                "beta": {"range": [-10.0, 10.0]},
                "de": {"range": [-10.0, 10.0]},
            },
        },
        "confirmation": {"points": 8},
        "conditions": {"qbar": 1200.0},
        "acquisition": {"samples": 50, "rate": 500.0, "hold": 0.1},
        "tares": {"mode": "off"},
        "live": {
            "every": 8,
            "responses": ["CL", "Cm"],
            "method": "mof",
            "max_order": 3,
            "splines": {"alpha": 3},
        },
        "stop": {"criterion": "live", "augment": 8, "augment_rounds": 4, **stop},
    }
    return campaign_from_dict(raw, tmp_path / "c.toml", repr(raw))


STALL_TRUTH = 'kind = "python"\nfunction = "tunnelsid.rig.stall:smooth_stall"'


def test_the_strategy_stops_on_its_confirmation_target(tmp_path):
    from tunnelsid.campaign import run_campaign

    cfg = _campaign(tmp_path, {"confirmation_rms": {"CL": 0.05, "Cm": 0.05}, "max_points": 80})
    res = run_campaign(cfg, tmp_path / "out", progress=False).to_json()
    assert res["status"] == "complete: targets met"
    assert res["n_points"] == 24 + 3 + 8  # met on the start: no point added
    (rnd,) = res["strategy"]
    assert rnd["targets_met"] and rnd["n_confirmation"] == 8
    assert all(v["confirmation_rms"] <= 0.05 for v in rnd["responses"].values())


def test_the_strategy_adds_rounds_until_the_budget_is_spent(tmp_path):
    from tunnelsid.campaign import run_campaign

    cfg = _campaign(tmp_path, {"confirmation_rms": {"CL": 1e-9}, "max_points": 51})
    res = run_campaign(cfg, tmp_path / "out", progress=False).to_json()
    assert res["status"].startswith("complete: budget spent, targets not met: CL confirmation")
    assert res["n_points"] == 51  # 35 planned, 8 + 8 added: the budget, never more
    assert [r["n_points"] for r in res["strategy"]] == [35, 43, 51]
    augment = [e for e in res["events"] if e["kind"] == "augment"]
    assert len(augment) == 2
