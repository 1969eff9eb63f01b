"""Run order for tunnel time and the occupancy time predicted from the rig file (issue 12).

The campaign runs on rigs/sim.toml with its real axis rates and fan (alpha 8 deg/s, beta
5 deg/s, elevator 40 deg/s, qbar 150 Pa/s) on a virtual clock (speed 0: no sleeping), so
the travel the order saves is the travel a real tunnel would spend.
"""

from __future__ import annotations

import numpy as np
from conftest import SIM_RIG

from tunnelsid.campaign import run_campaign
from tunnelsid.campaign.config import campaign_from_dict
from tunnelsid.campaign.plan import load_test_matrix, plan_steps
from tunnelsid.campaign.timing import (
    axis_settle_times,
    flow_settle_times,
    predict_occupancy,
    travel_costs,
)
from tunnelsid.rig import load_rig_file

FACTORS = {
    "alpha": {"range": [-4.0, 20.0], "units": "deg"},
    "beta": {"range": [-10.0, 10.0], "units": "deg"},
    "de": {"range": [-10.0, 10.0], "units": "deg"},
}


def _config(tmp_path, order: str, runs: int = 60, blocks: int = 3):
    rig = tmp_path / "rig.toml"
    rig.write_text(SIM_RIG.read_text().replace("speed = 20.0", "speed = 0.0"))
    raw = {
        "campaign": {"name": f"timing-{order}", "rig": str(rig)},
        "design": {
            "kind": "sobol",
            "runs": runs,
            "blocks": blocks,
            "order": order,
            "seed": 4,
            "factors": FACTORS,
        },
        "conditions": {"qbar": 1200.0},
        "acquisition": {"samples": 50, "rate": 500.0, "hold": 0.25},
        "zeros": {"every": 10, "attitude": {"alpha": 0.0, "beta": 0.0, "de": 0.0}},
        # three tare attitudes: two (one at the zeros' alpha) leave the CG fit ill-posed
        "tares": {"mode": "fit", "alpha": [0.0, 10.0, 20.0]},
    }
    path = tmp_path / f"{order}.toml"
    return campaign_from_dict(raw, path, repr(raw)), load_rig_file(rig)


def run_steps(folder) -> list[dict]:
    from tunnelsid.campaign.journal import Journal

    with Journal(folder / "journal.sqlite") as j:
        return [dict(s.setpoints) for s in j.steps()]


def _predicted(tmp_path, order: str, **kw):
    cfg, rig = _config(tmp_path, order, **kw)
    matrix, factors, design_obj = load_test_matrix(cfg, rig)
    steps = plan_steps(cfg, matrix, factors)
    return predict_occupancy(steps, rig, cfg.acquisition), matrix


def test_travel_costs_are_half_the_range_over_the_axis_rate():
    rig = load_rig_file(SIM_RIG)
    costs = travel_costs(rig, {"alpha": [-4, 20], "de": [-10, 10], "mach": [0.1, 0.3]})
    assert costs == {"alpha": 12.0 / 8.0, "de": 10.0 / 40.0, "mach": 0.0}


def test_servo_and_fan_settle_times_follow_the_rig_model():
    rig = load_rig_file(SIM_RIG)
    ax = rig.axes["alpha"]
    t = axis_settle_times(np.array([1.0, 24.0]), ax.rate, ax.wn, ax.zeta, ax.tolerance)
    # a long move is rate limited: 24 deg at 8 deg/s is 3 s, plus the servo's own settling
    assert 24.0 / ax.rate < t[1] < 24.0 / ax.rate + 2.0
    assert 0.0 < t[0] < t[1]
    fl = rig.flow
    tq = flow_settle_times(np.array([0.0]), np.array([1200.0]), fl["rate"], fl["tau"], 12.0)
    knee = fl["rate"] * fl["tau"]
    assert np.isclose(tq[0], (1200 - knee) / fl["rate"] + fl["tau"] * np.log(knee / 12.0))


def test_randomised_blocks_ordered_for_travel_cut_the_tunnel_time(tmp_path):
    rand, m_rand = _predicted(tmp_path, "random")
    trav, m_trav = _predicted(tmp_path, "travel")
    # the same points in the same blocks, only their order within each block differs
    key = ["alpha", "beta", "de"]
    assert sorted(map(tuple, m_rand[key].round(9).to_numpy())) == sorted(
        map(tuple, m_trav[key].round(9).to_numpy())
    )
    assert set(m_trav["block"]) == {1, 2, 3}
    assert trav["travel_s"] < 0.7 * rand["travel_s"]
    assert trav["total_s"] < rand["total_s"]


def test_predicted_tunnel_time_matches_the_simulated_run(tmp_path):
    cfg, _ = _config(tmp_path, "travel", runs=16, blocks=2)
    result = run_campaign(cfg, tmp_path / "out", progress=False)
    occ = result.to_json()["occupancy"]
    pred, meas = occ["predicted"], occ["measured"]
    assert occ["predicted_at_design"]["n_steps"] == pred["n_steps"] == meas["n_steps"]
    # per step the rig's settle detection is up to one poll late (BaseRig.poll_interval,
    # 0.01 s); a change of qbar settles through the fan's turbulence (0.3 % rms, 1.2 s
    # lag), which the model takes as a tolerance narrowed by one rms: +-0.5 s per change
    steps = run_steps(tmp_path / "out")
    changes = sum(1 for a, b in zip(steps[:-1], steps[1:], strict=True) if a["qbar"] != b["qbar"])
    n = meas["n_steps"]
    tol = n * 0.01 + changes * 0.5
    assert abs(meas["span_s"] - pred["span_s"]) <= tol
    assert abs(meas["wind_off_s"] - pred["wind_off_s"]) <= tol
    assert pred["span_s"] > 10 * tol  # the agreement is not trivial
