"""The in-process simulated tunnel through the Rig protocol (transport "simulated")."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tunnelsid.errors import BadInput, RigFault, SafetyAbort
from tunnelsid.rig import load_rig_file, open_rig
from tunnelsid.rig.config import COMPONENTS
from tunnelsid.rig.protocol import Rig

REPO = Path(__file__).resolve().parents[1]

SIM = REPO / "rigs" / "sim.toml"


def linear_truth(state):
    """A small analytic truth: body-axis coefficients linear in alpha, beta, de."""
    a = np.asarray(state["alpha"], dtype=float)
    b = np.asarray(state["beta"], dtype=float)
    de = np.asarray(state["de"], dtype=float)
    return {
        "CX": -0.03 + 0.004 * a,
        "CY": -0.015 * b,
        "CZ": -0.08 * a - 0.01 * de,
        "Cl": -0.002 * b,
        "Cm": -0.01 * a - 0.012 * de,
        "Cn": 0.003 * b,
    }


@pytest.fixture
def rig():
    r = open_rig(SIM, truth=linear_truth, speed=0, seed=3)
    yield r
    r.close()


def expected_loads(cfg, alpha, beta, de, qbar):
    """Balance loads NF..YM for the linear truth, computed independently of the simulator."""
    C = {k: float(v) for k, v in linear_truth({"alpha": alpha, "beta": beta, "de": de}).items()}
    m = cfg.model
    qS = qbar * m["S"]
    F = qS * np.array([C["CX"], C["CY"], C["CZ"]])
    M = qS * np.array([m["b"] * C["Cl"], m["c"] * C["Cm"], m["b"] * C["Cn"]])
    M = M + np.cross(m["mrc"], F)  # moment at the balance centre
    a = np.radians(alpha)
    Fg = cfg.weight["W"] * np.array([-np.sin(a), 0.0, np.cos(a)])
    F, M = F + Fg, M + np.cross(cfg.weight["cg"], Fg)
    return np.array([-F[2], -F[0], F[1], *M])


def test_sim_rig_file_loads_and_is_a_rig(rig):
    cfg = load_rig_file(SIM)
    assert cfg.kind == "simulated"
    assert cfg.truth["kind"] == "f16"
    assert len(cfg.balance["C1"]) == 6 and len(cfg.balance["C2"][0]) == 21
    assert isinstance(rig, Rig)
    d = rig.describe()
    assert d["alpha"].kind == "setpoint" and d["alpha"].limits == (-10.0, 30.0)
    assert d["bridge_NF"].units == "mV/V"


def test_set_wait_acquire_gives_loads_of_the_truth_through_the_balance(rig):
    rig.set({"alpha": 6.0, "beta": 2.0, "de": -5.0, "qbar": 1000.0}).wait()
    ds = rig.acquire(0.5, 1000.0)
    assert ds.sizes["sample"] == 500
    assert np.allclose(np.diff(ds["time"].values), 1e-3)
    for name in ["alpha", "beta", "de", "da", "dr", "qbar", "T_balance", "T0", "p0", "sweep"]:
        assert name in ds
    for c in COMPONENTS:
        assert ds[f"bridge_{c}"].attrs["units"] == "mV/V"
    assert abs(float(ds["alpha"].mean()) - 6.0) < 0.02
    q = float(ds["qbar"].mean())
    assert abs(q - 1000.0) < 15.0
    loads = rig.safety.loads({k: ds[k].values for k in ds.data_vars}).mean(axis=0)
    want = expected_loads(rig.config, 6.0, 2.0, -5.0, q)
    # tolerance: turbulence (0.3 % rms, correlated over 50 ms) and bridge noise
    cap = np.asarray(rig.config.balance["capacity"])
    assert np.all(np.abs(loads - want) < 0.01 * np.abs(want) + 0.002 * cap), (loads, want)
    assert ds.attrs["alpha_set"] == 6.0


def test_alpha_step_overshoots_and_then_settles(rig):
    rig.set({"alpha": 10.0})
    ds = rig.acquire(4.0, 200.0)
    a = ds["alpha"].values
    assert a.max() > 10.1  # zeta 0.55 under a rate limit: overshoot, far above the noise
    assert abs(a[-50:].mean() - 10.0) < 0.01
    rate = np.abs(a[10:] - a[:-10]) * 20.0  # over 50 ms: readback noise 0.003 deg -> 0.09 deg/s
    assert rate.max() < 8.0 + 0.4  # rate limit 8 deg/s
    assert float(ds["sweep"][-1]) == 1.0
    rig.set({"alpha": 5.0}).wait()
    assert rig.read()["sweep"] == -1.0


def test_setpoint_outside_envelope_is_refused_before_the_tunnel_moves(rig):
    with pytest.raises(SafetyAbort, match="alpha = 40"):
        rig.set({"alpha": 40.0})
    with pytest.raises(SafetyAbort, match="alpha\\+beta"):
        rig.set({"alpha": 25.0, "beta": 12.0})
    assert rig.tunnel.commands["alpha"] == 0.0
    with pytest.raises(BadInput, match="not a setpoint"):
        rig.set({"gamma": 1.0})
    with pytest.raises(BadInput, match="not finite"):
        rig.set({"alpha": float("nan")})


def test_stuck_actuator_never_settles_and_is_named(rig):
    rig.inject("stuck_actuator", axis="alpha")
    with pytest.raises(RigFault, match="alpha.*stuck actuator"):
        rig.set({"alpha": 5.0}).wait(timeout=5.0)
    assert rig.events[-1]["kind"] == "fault"


def test_loss_of_dynamic_pressure_is_a_rig_fault(rig):
    rig.set({"qbar": 800.0}).wait()
    rig.inject("loss_of_qbar")
    with pytest.raises(RigFault, match="loss of dynamic pressure"):
        rig.acquire(1.0, 100.0)


def test_balance_overload_trips_runs_the_safe_sequence_and_is_recorded(rig):
    seen = []
    rig.on_event(seen.append)
    rig.set({"alpha": 4.0, "qbar": 600.0}).wait()
    rig.inject("balance_overload", component="PM", pct=130.0)
    with pytest.raises(SafetyAbort, match="PM at 1[23]\\d% of capacity"):
        rig.acquire(0.2, 500.0)
    kinds = [e["kind"] for e in seen]
    assert "trip" in kinds and "safe" in kinds
    v = rig.read()
    assert abs(v["alpha"]) < 0.05 and v["qbar"] < 6.0


def test_rig_file_errors_name_the_field(tmp_path):
    text = SIM.read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('kind = "simulated"', 'kind = "carrier-pigeon"'))
    with pytest.raises(BadInput, match="transport.kind"):
        load_rig_file(bad)
    bad.write_text(text.replace("capacity = [", "capacity = [1, "))
    with pytest.raises(BadInput, match="balance.capacity"):
        load_rig_file(bad)
    bad.write_text(text + "\n[wind]\nspeed = 3\n")
    with pytest.raises(BadInput, match=r"unknown section \[wind\]"):
        load_rig_file(bad)
    bad.write_text(text.replace("rate = 8.0", "rate = -8.0"))
    with pytest.raises(BadInput, match="axes.alpha.rate"):
        load_rig_file(bad)
    with pytest.raises(BadInput, match="missing.toml: no such file"):
        load_rig_file(tmp_path / "missing.toml")


def _pair(effects, **kw):
    """Two tunnels with the same seed, with and without hidden effects: same noise draws."""
    import copy

    base = load_rig_file(SIM)
    raw = copy.deepcopy(base.raw)
    raw["effects"] = effects
    from tunnelsid.rig.config import rig_config_from_dict

    with_fx = rig_config_from_dict(raw, "with-effects")
    a = open_rig(base, truth=linear_truth, speed=0, seed=11, **kw)
    b = open_rig(with_fx, truth=linear_truth, speed=0, seed=11, **kw)
    return a, b


def _mean_loads(rig, ds):
    return rig.safety.loads({k: ds[k].values for k in ds.data_vars}).mean(axis=0)


def test_a_terms_effect_adds_its_increment_over_recorded_variables():
    fx = [
        {
            "name": "qbar-dependent Cm",
            "coefficient": "Cm",
            "terms": ["qbar", "alpha*beta"],
            "coefficients": [2e-5, 1e-3],
        }
    ]
    plain, hidden = _pair(fx)
    for r in (plain, hidden):
        r.set({"alpha": 8.0, "beta": 3.0, "qbar": 1000.0}).wait()
    d0, d1 = plain.acquire(0.2, 500.0), hidden.acquire(0.2, 500.0)
    q = float(d1["qbar"].mean())
    dPM = _mean_loads(hidden, d1)[4] - _mean_loads(plain, d0)[4]
    m = plain.config.model
    want = q * m["S"] * m["c"] * (2e-5 * q + 1e-3 * 8.0 * 3.0)
    assert abs(dPM - want) < 1e-3 * abs(want) + 1e-3, (dPM, want)


def test_a_hysteresis_effect_depends_on_the_way_alpha_came():
    fx = [
        {
            "kind": "hysteresis",
            "coefficient": "CZ",
            "on": 14.0,
            "off": 10.0,
            "terms": ["1"],
            "coefficients": [-0.1],
        }
    ]
    _, rig = _pair(fx)
    rig.set({"alpha": 12.0, "qbar": 800.0}).wait()
    up = _mean_loads(rig, rig.acquire(0.2, 500.0))[0]
    rig.set({"alpha": 16.0}).wait()
    rig.set({"alpha": 12.0}).wait()
    ds = rig.acquire(0.2, 500.0)
    down = _mean_loads(rig, ds)[0]
    assert float(ds["sweep"][0]) == -1.0
    want = float(ds["qbar"].mean()) * rig.config.model["S"] * 0.1  # NF = -Z: +0.1 qS
    assert abs((down - up) - want) < 0.03 * want + 0.3, (down - up, want)


def test_a_lag_effect_follows_its_first_order_state_on_a_ramp():
    a, b = 0.002, 5.0  # 1/deg, 1/s
    fx = [
        {
            "kind": "lag",
            "coefficient": "Cm",
            "a": {"terms": ["1"], "coefficients": [a]},
            "b": {"terms": ["1"], "coefficients": [b]},
        }
    ]
    plain, hidden = _pair(fx)
    t = np.linspace(0.0, 2.0, 401)
    ramp = {"time": t, "alpha": 2.0 + 5.0 * t}  # 5 deg/s
    for r in (plain, hidden):
        r.set({"alpha": 2.0, "qbar": 900.0}).wait()
    d0, d1 = plain.move(ramp, rate=200.0), hidden.move(ramp, rate=200.0)
    late = slice(300, 400)  # x -> a r / b after 1.5 s (time constant 0.2 s)
    L0 = plain.safety.loads({k: d0[k].values[late] for k in d0.data_vars})
    L1 = hidden.safety.loads({k: d1[k].values[late] for k in d1.data_vars})
    q = d1["qbar"].values[late]
    m = plain.config.model
    dCm = ((L1 - L0)[:, 4] / (q * m["S"] * m["c"])).mean()
    assert abs(dCm - (-a * 5.0 / b)) < 0.03 * a * 5.0 / b, dCm
    assert "alpha_dot" in d1 and abs(float(d1["alpha_dot"][late].mean()) - 5.0) < 0.05


def test_default_rig_runs_the_f16_truth_end_to_end():
    pytest.importorskip("tunnelsid.rig.truth")
    with open_rig(SIM, speed=0) as r:
        r.set({"alpha": 10.0, "qbar": 1000.0}).wait()
        ds = r.acquire(0.2, 500.0)
        C = r.tunnel.truth({"alpha": np.array([10.0]), "beta": np.zeros(1), "de": np.zeros(1)})
        NF = _mean_loads(r, ds)[0]
        q = float(ds["qbar"].mean())
        W = r.config.weight["W"]
        want = -float(C["CZ"][0]) * q * r.config.model["S"] - W * np.cos(np.radians(10.0))
        assert abs(NF - want) < 0.01 * abs(want) + 1.0


def test_high_balance_load_warns_without_tripping(rig):
    rig.set({"alpha": 2.0, "qbar": 300.0}).wait()
    rig.inject("balance_overload", component="AF", pct=85.0)
    ds = rig.acquire(0.1, 500.0)
    warn = [e for e in rig.events if e["kind"] == "warn"]
    assert warn and "AF at 8" in warn[-1]["message"] and ds.sizes["sample"] == 50
    assert not [e for e in rig.events if e["kind"] == "trip"]


def test_effects_are_validated_when_the_rig_file_is_read():
    base = load_rig_file(SIM)
    bad = [{"coefficient": "Cm", "terms": ["alpha*humidity"], "coefficients": [1.0]}]
    with pytest.raises(BadInput, match="effects\\[0\\].terms: variable 'humidity'"):
        base.with_overrides(effects=bad)
    with pytest.raises(BadInput, match="effects\\[0\\].coefficient"):
        base.with_overrides(effects=[{"coefficient": "CL", "terms": ["1"], "coefficients": [1]}])
    lag = {
        "kind": "lag",
        "coefficient": "CZ",
        "a": {"terms": ["qbar"], "coefficients": [1]},
        "b": {"terms": ["1"], "coefficients": [5.0]},
    }
    with pytest.raises(BadInput, match="effects\\[0\\].a.terms: variable 'qbar'"):
        base.with_overrides(effects=[lag])


def test_faults_from_the_rig_file_are_active_from_the_start(tmp_path):
    path = tmp_path / "stuck.toml"
    path.write_text(
        SIM.read_text().replace("[faults]", '[faults]\nstuck_actuator = { axis = "de" }')
    )
    with open_rig(path, truth=linear_truth, speed=200) as r:  # a real-time clock
        h = r.health()
        assert not h.ok and "stuck_actuator axis=de" in h.faults[0]
        with pytest.raises(RigFault, match="de at .*not moving \\(stuck actuator"):
            r.set({"de": 5.0}).wait(timeout=2.0)


def test_the_settle_window_needs_readbacks_in_tolerance_and_bridges_without_drift():
    from tunnelsid.rig.base import SettleRule

    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 0.3, 16)
    noise = 4e-4 * rng.normal(size=t.size)  # the rig's bridge noise per sample

    def window(alpha, drift):  # drift: mV/V over the window
        return {"time": t, "alpha": alpha + 0 * t, "bridge_NF": 0.1 + noise + drift * t / 0.3}

    rule = SettleRule({"alpha": 0.05}, qbar_relative=0.01, hold=0.3, timeout=5.0)
    stable = rule.changed(balance_stability=0.002)
    assert stable.window_problem(window(4.0, 0.0), {"alpha": 4.0}) is None
    assert "alpha off" in stable.window_problem(window(4.1, 0.0), {"alpha": 4.0})
    # a drift of 0.01 mV/V over the hold is 25 noise sigmas: caught; without the check: settled
    assert "drifts" in stable.window_problem(window(4.0, 0.01), {"alpha": 4.0})
    assert rule.window_problem(window(4.0, 0.01), {"alpha": 4.0}) is None
    # qbar: relative to the target, never below 5 Pa
    assert rule.tolerance_of("qbar", 1200.0) == pytest.approx(12.0)
    assert rule.tolerance_of("qbar", 100.0) == 5.0
