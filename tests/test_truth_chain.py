"""The truth chain end to end: simulated tunnel -> bridges -> reduction -> coefficients, against
a direct call of the same truth at the recorded attitudes.

The campaign's procedure is followed exactly: a wind-off zero at alpha = 0, a wind-off tare
polar fitted for W and the CG, then wind-on points reduced with that zero and tare. Noise,
turbulence and thermal zero drift are switched off in a copy of rigs/sim.toml, so what is left
is the reduction's own error (and the hard-coded 0.2 Pa rms of the qbar readback).

Finding (demo campaign, 72 points): the wind-off zero is read with the model's weight on the
balance (NF = -58.9 N, PM = -1.18 N*m at alpha 0). Subtracting it in bridge space and then
solving ``dR = C1 F + C2 h(F)`` treats that preload as zero load, so the interaction terms
``C2 [h(F_g0 + F) - h(F_g0) - h(F)]`` (cross products of the weight preload with the aero
loads, chiefly NF^2 and NF*PM) are read as load: CL error 5e-4 rms, correlated -1.0 with alpha,
that vanishes to 1e-16 when C2 = 0 and when the preload is put back before the iteration.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import xarray as xr

from tunnelsid.reduce import Calibration, ReductionConfig, fit_weight_tare, reduce_points, steps
from tunnelsid.reduce.steps import BRIDGES, wind_axes
from tunnelsid.rig import open_rig
from tunnelsid.rig.truth import load_truth

SIM = Path(__file__).resolve().parents[1] / "rigs" / "sim.toml"

QBAR = 1200.0  # Pa, the demo campaign's
RATE, SAMPLES = 500.0, 50  # Hz, samples per point
QBAR_READBACK_NOISE = 0.2  # Pa rms per sample, hard-coded in SimTunnel.measure
TARE_ALPHAS = (-4.0, 0.0, 4.0, 8.0, 12.0, 16.0, 20.0)
POINTS = (  # alpha, beta, de (deg): the corners and middle of the demo design space
    (-4.0, 0.0, 0.0),
    (4.0, -8.0, 10.0),
    (12.0, 8.0, -10.0),
    (20.0, 0.0, 5.0),
    (20.0, -10.0, -10.0),
)


def quiet_rig_table(*, linear_calibration: bool) -> dict[str, Any]:
    """rigs/sim.toml with every noise and the thermal zero drift off, on a virtual clock."""
    table = tomllib.loads(SIM.read_text("utf-8"))
    bal = table["balance"]
    bal["noise"] = [0.0] * 6
    bal["zero_drift"] = [0.0] * 6
    if linear_calibration:
        bal["C2"] = [[0.0] * 21 for _ in range(6)]
    for axis in table["axes"].values():
        axis["noise"] = 0.0
    table["flow"].update(turbulence=0.0, noise_qbar=0.0, noise_T=0.0, noise_p0=0.0)
    table["sim"]["speed"] = 0.0
    return table


def take_point(rig, alpha: float, beta: float, de: float, qbar: float) -> xr.Dataset:
    """Settle, let the servo ringing die out (no pitch rate in the data), then acquire."""
    rig.set({"alpha": alpha, "beta": beta, "de": de, "qbar": qbar}).wait()
    rig.acquire(4.0, 5.0)  # 4 s of rig time: the alpha servo (zeta wn = 5/s) snaps to rest
    return rig.acquire(SAMPLES / RATE, RATE)


def bridges_of(ds: xr.Dataset) -> np.ndarray:
    return np.stack([np.asarray(ds[b].values, dtype=float) for b in BRIDGES], axis=-1)


def truth_coefficients(raw: xr.Dataset) -> dict[str, float]:
    """The truth at every sample's attitude, averaged as the chain averages its samples."""
    state = {k: np.asarray(raw[k].values, dtype=float) for k in ("alpha", "beta", "de", "da", "dr")}
    C = load_truth({"kind": "f16"})(state)
    LDY = wind_axes(np.stack([C["CX"], C["CY"], C["CZ"]], -1), state["alpha"], state["beta"])
    out = {"CL": LDY[:, 0], "CD": LDY[:, 1], "CY": LDY[:, 2]}
    out.update({k: C[k] for k in ("Cl", "Cm", "Cn")})
    return {k: float(np.mean(v)) for k, v in out.items()}


def run_campaign_steps(table: dict[str, Any]):
    """Zero, tare polar and wind-on points on the quiet rig: (zero, tares, points) raw data."""
    with open_rig(table, seed=5) as rig:
        zero = take_point(rig, 0.0, 0.0, 0.0, 0.0)
        tares = [take_point(rig, a, 0.0, 0.0, 0.0) for a in TARE_ALPHAS]
        points = [take_point(rig, a, b, e, QBAR) for a, b, e in POINTS]
        rig.set({"qbar": 0.0, "alpha": 0.0, "beta": 0.0, "de": 0.0})
    return zero, tares, points


def chain_config(table: dict[str, Any]) -> ReductionConfig:
    m = table["model"]
    return ReductionConfig(
        calibration=Calibration.from_mapping(table["balance"]),
        S=m["S"],
        c=m["c"],
        b=m["b"],
        mrc=tuple(m["mrc"]),
    )


def tolerance(C: float) -> float:
    """5 sigma of the qbar readback noise in a mean of SAMPLES coefficients
    (|C| 0.2 Pa / (qbar sqrt(n))), plus 1e-7 for the calibration iteration's stop rule (the
    change < 1e-5 of capacity, contracted by ~3e-3 per iteration: < 1e-7 in a coefficient)."""
    return 5.0 * abs(C) * QBAR_READBACK_NOISE / (QBAR * np.sqrt(SAMPLES)) + 1e-7


def chain_errors(table: dict[str, Any]) -> list[dict[str, tuple[float, float]]]:
    """The campaign's reduction (reduce_points, fit_weight_tare) minus the truth, per point:
    {coefficient: (error, tolerance)}."""
    zero, tares, points = run_campaign_steps(table)
    cfg = chain_config(table)
    R0 = bridges_of(zero).mean(axis=0)
    alpha0 = float(zero["alpha"].mean())
    tare_cfg = ReductionConfig(**{**cfg.__dict__, "tares": "off"})
    tare_rows = reduce_points(tares, tare_cfg, zeros=R0)
    tare_loads = np.stack([tare_rows[c].values for c in steps.COMPONENTS], axis=-1)
    tare = fit_weight_tare(tare_loads, tare_rows["alpha"].values, alpha0=alpha0)
    out = []
    for raw in points:
        row = reduce_points([raw], cfg, zeros=R0, tare=tare)
        truth = truth_coefficients(raw)
        out.append({k: (float(row[k].values[0]) - v, tolerance(v)) for k, v in truth.items()})
    return out


def assert_within(errors: list[dict[str, tuple[float, float]]]) -> None:
    worst = max((abs(e) / tol, k, i, e) for i, p in enumerate(errors) for k, (e, tol) in p.items())
    assert worst[0] <= 1.0, f"point {worst[2]} {worst[1]}: error {worst[3]:.2e} beyond tolerance"


def test_chain_recovers_the_truth_with_a_linear_calibration():
    # C2 = 0: zeros, tare fit, moment transfer, axes and coefficients agree with the sim's
    # physics and with a direct truth call to the readback noise.
    assert_within(chain_errors(quiet_rig_table(linear_calibration=True)))


def test_chain_recovers_the_truth_with_the_rigs_calibration_interactions():
    assert_within(chain_errors(quiet_rig_table(linear_calibration=False)))


def test_putting_the_weight_preload_back_before_the_iteration_recovers_the_truth():
    # The fix, done here by hand with the step functions: loads = solve(dR + R(F_g0)) - F_g0,
    # F_g0 the weight at the zero attitude from the tare fit, iterated with the tare fit
    # itself (the tare points carry the same interaction). This pins the diagnosis: the same
    # data that fail above agree with the truth once the preload is accounted for.
    table = quiet_rig_table(linear_calibration=False)
    zero, tares, points = run_campaign_steps(table)
    cfg = chain_config(table)
    cal = cfg.calibration
    R0 = bridges_of(zero).mean(axis=0)
    alpha0 = float(zero["alpha"].mean())

    def loads(raw: xr.Dataset, preload: np.ndarray) -> np.ndarray:
        F, _ = steps.loads_from_bridges(bridges_of(raw) - R0 + cal.bridges(preload), cal)
        return F - preload

    tare_alpha = np.array([float(t["alpha"].mean()) for t in tares])
    preload = np.zeros(6)
    for _ in range(4):  # the preload changes the fit by ~4e-4 relative: converged in 3
        tare_loads = np.array([loads(t, preload).mean(axis=0) for t in tares])
        tare = fit_weight_tare(tare_loads, tare_alpha, alpha0=alpha0)
        preload = steps.weight_loads(tare.W, np.asarray(tare.cg), alpha0)
    W, cg = table["weight"]["W"], np.asarray(table["weight"]["cg"])
    assert tare.W == pytest.approx(W, rel=1e-6)
    assert np.allclose(tare.cg, cg, atol=1e-7)

    errors = []
    for raw in points:
        a, b, q = (np.asarray(raw[k].values, dtype=float) for k in ("alpha", "beta", "qbar"))
        L = steps.remove_tares(loads(raw, preload), tare, a, b)
        F, M = steps.balance_to_body(L)
        M = steps.transfer_moments(F, M, np.asarray(cfg.mrc))
        qS = (q * cfg.S)[:, None]
        LDY = wind_axes(F, a, b) / qS
        got = {
            "CL": LDY[:, 0],
            "CD": LDY[:, 1],
            "CY": LDY[:, 2],
            "Cl": M[:, 0] / (qS[:, 0] * cfg.b),
            "Cm": M[:, 1] / (qS[:, 0] * cfg.c),
            "Cn": M[:, 2] / (qS[:, 0] * cfg.b),
        }
        truth = truth_coefficients(raw)
        errors.append({k: (float(got[k].mean()) - v, tolerance(v)) for k, v in truth.items()})
    assert_within(errors)
