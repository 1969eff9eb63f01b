"""One balance physics: the simulator's forward model, the reduction's inverse and the safety
layer's loads are the same equations (tunnelsid.balance)."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelsid.balance import (
    BRIDGES,
    Calibration,
    bridge_zeros,
    invert_bridges,
    loads_from_bridges,
)
from tunnelsid.errors import BadInput
from tunnelsid.reduce import steps
from tunnelsid.rig.config import load_rig_file
from tunnelsid.rig.safety import Safety
from tunnelsid.rig.sim import SimTunnel

RIG = {"transport": {"kind": "simulated"}}


def _random_loads(cal: Calibration, n: int, fraction: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-fraction, fraction, (n, 6)) * cal.capacity


def test_reduction_and_safety_give_the_same_loads_from_the_same_bridges():
    cfg = load_rig_file(RIG)
    cal = Calibration.from_mapping(cfg.balance)
    assert np.any(cal.C2), "the default balance must have interactions for this test to bite"
    b = cfg.balance
    F = _random_loads(cal, 200, 0.8, seed=3)
    T = b["T_ref"] + np.linspace(-5.0, 8.0, len(F))
    R = cal.bridges(F) + bridge_zeros(b["zero"], b["zero_drift"], b["T_ref"], T)
    samples = {name: R[:, j] for j, name in enumerate(BRIDGES)} | {"T_balance": T}

    from_safety = Safety(cfg).loads(samples)
    zeros = bridge_zeros(b["zero"], b["zero_drift"], b["T_ref"], T)
    from_reduction, _ = steps.loads_from_bridges(steps.subtract_zeros(R, zeros), cal)

    # both iterate to 1e-5 of capacity per component on the same equations
    tol = 2e-5 * cal.capacity
    assert np.all(np.abs(from_safety - from_reduction) <= tol)
    assert np.all(np.abs(from_safety - F) <= tol)


def test_the_simulators_bridges_invert_to_the_loads_it_applied():
    cfg = load_rig_file(RIG)
    tunnel = SimTunnel(cfg, seed=0)
    F = _random_loads(tunnel.calibration, 50, 0.5, seed=4)
    R = tunnel.calibration.bridges(F)
    back, converged, k = invert_bridges(R, tunnel.calibration)
    assert converged.all() and k > 1
    assert np.all(np.abs(back - F) <= 2e-5 * tunnel.calibration.capacity)


def test_a_diverging_inversion_is_an_overload_for_safety_and_bad_input_for_reduction():
    cfg = load_rig_file(RIG)
    cal = Calibration.from_mapping(cfg.balance)
    # bridge outputs a thousand times full scale: the fixed-point iteration cannot converge
    R = np.tile(cal.bridges(cal.capacity * 0.5) * 1e3, (3, 1))
    F, converged, _ = invert_bridges(R, cal)
    assert not converged.any()
    with pytest.raises(BadInput, match="did not converge"):
        loads_from_bridges(R, cal)
    b = cfg.balance
    samples = {name: R[:, j] + b["zero"][j] for j, name in enumerate(BRIDGES)}
    level, message, _ = Safety(cfg).assess(samples)
    assert level == "abort" and "calibrated range" in message


def test_lost_samples_are_skipped_not_solved():
    cfg = load_rig_file(RIG)
    cal = Calibration.from_mapping(cfg.balance)
    R = cal.bridges(_random_loads(cal, 4, 0.3, seed=5))
    R[1] = np.nan
    F, converged, _ = invert_bridges(R, cal)
    assert converged.all()
    assert np.isnan(F[1]).all() and np.isfinite(F[[0, 2, 3]]).all()
