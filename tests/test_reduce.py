"""The reduction chain: sign conventions frozen by vectors computed by hand.

Balance: NF = -Z (up), AF = -X (aft), SF = Y, RM/PM/YM about x/y/z at the BMC; body axes
x forward, y right, z down. Every expected number below is worked out in the comment beside
it, not taken from a previous run.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import xarray as xr

from tunnelsid.errors import BadInput
from tunnelsid.reduce import (
    BRIDGES,
    Calibration,
    ReductionConfig,
    TarePolar,
    fit_weight_tare,
    loads_from_bridges,
    reduce_points,
    steps,
)

IDENTITY = Calibration(C1=np.eye(6), C2=np.zeros((6, 21)), capacity=np.full(6, 1000.0))


def config(**kw) -> ReductionConfig:
    base = dict(calibration=IDENTITY, S=1.0, c=1.0, b=1.0, tares="off", zeros=False)
    base.update(kw)
    return ReductionConfig(**base)


def raw_from_loads(loads, alpha=0.0, beta=0.0, qbar=100.0, cal=IDENTITY, zero=None, n=3):
    """Samples whose bridges read exactly ``loads`` through ``cal`` (plus ``zero``)."""
    loads = np.atleast_2d(np.asarray(loads, dtype=float))
    R = cal.bridges(loads)
    if zero is not None:
        R = R + np.asarray(zero)
    n_p = loads.shape[0]
    shape = (n_p, n)
    ds = xr.Dataset(
        {
            b: (("point", "sample"), np.repeat(R[:, j : j + 1], n, axis=1))
            for j, b in enumerate(BRIDGES)
        }
    )
    for name, v in (("alpha", alpha), ("beta", beta), ("qbar", qbar)):
        ds[name] = (
            ("point", "sample"),
            np.broadcast_to(np.asarray(v, float).reshape(-1, 1), shape),
        )
    return ds


def test_h_terms_are_row_major_upper_triangle():
    h = steps.h_terms(np.array([1.0, 2, 3, 4, 5, 6]))
    assert h.shape == (21,)
    # (0,0)=1, (0,1)=2, ..., (0,5)=6, then (1,1)=4, (1,2)=6, ..., last (5,5)=36
    assert h[:7].tolist() == [1, 2, 3, 4, 5, 6, 4]
    assert h[-1] == 36


def test_nonlinear_calibration_iteration_inverts_one_square_term():
    # R_NF = F_NF + 0.01 F_NF^2: F = 10 N reads 11 mV/V; the iteration must give back 10.
    C2 = np.zeros((6, 21))
    C2[0, 0] = 0.01
    cal = Calibration(C1=np.eye(6), C2=C2, capacity=np.full(6, 100.0))
    F, iterations = loads_from_bridges(np.array([11.0, 0, 0, 0, 0, 0]), cal)
    assert F[0] == pytest.approx(10.0, abs=1e-5 * 100)
    assert iterations > 1
    np.testing.assert_allclose(F[1:], 0.0)


def test_calibration_round_trip_with_interactions_within_capacity_tolerance():
    rng = np.random.default_rng(1)
    cap = np.array([500.0, 200, 300, 20, 40, 20])
    C1 = np.diag(1.0 / cap) + 0.02 * rng.normal(size=(6, 6)) / cap
    C2 = 1e-3 * rng.normal(size=(6, 21)) / cap.max() ** 2
    cal = Calibration(C1=C1, C2=C2, capacity=cap)
    F_true = 0.8 * cap * rng.uniform(-1, 1, size=(50, 6))
    F, _ = loads_from_bridges(cal.bridges(F_true), cal)
    assert np.max(np.abs(F - F_true) / cap) < 1e-5


def test_pure_normal_force_at_alpha_90_is_all_drag():
    # NF = 100 N, q S = 100: CN = 1. alpha 90: L = N cos 90 - A sin 90 = 0, D = N sin 90 = N.
    out = reduce_points(raw_from_loads([100, 0, 0, 0, 0, 0], alpha=90.0), config())
    assert out.CL.item() == pytest.approx(0.0, abs=1e-12)
    assert out.CD.item() == pytest.approx(1.0)
    assert out.CZ.item() == pytest.approx(-1.0)  # Z = -NF (z down)
    assert out.CX.item() == pytest.approx(0.0)


def test_pure_normal_force_at_alpha_0_is_all_lift():
    out = reduce_points(raw_from_loads([100, 0, 0, 0, 0, 0], alpha=0.0), config())
    assert out.CL.item() == pytest.approx(1.0)
    assert out.CD.item() == pytest.approx(0.0, abs=1e-12)


def test_axial_force_is_drag_at_alpha_0_and_negative_lift_at_alpha_90():
    # AF = 50 N aft: CX = -0.5. alpha 0: D = A = 0.5. alpha 90: L = -A sin 90 = -0.5.
    out0 = reduce_points(raw_from_loads([0, 50, 0, 0, 0, 0], alpha=0.0), config())
    assert out0.CD.item() == pytest.approx(0.5)
    assert out0.CX.item() == pytest.approx(-0.5)
    out90 = reduce_points(raw_from_loads([0, 50, 0, 0, 0, 0], alpha=90.0), config())
    assert out90.CL.item() == pytest.approx(-0.5)
    assert out90.CD.item() == pytest.approx(0.0, abs=1e-12)


def test_side_force_in_wind_axes_with_sideslip():
    # SF = 100 N (Y right). beta 0: CY = 1, CD = 0. beta 90: D = -Y sin 90 = -100, Yw = 0.
    out0 = reduce_points(raw_from_loads([0, 0, 100, 0, 0, 0], beta=0.0), config())
    assert out0.CY.item() == pytest.approx(1.0)
    out90 = reduce_points(raw_from_loads([0, 0, 100, 0, 0, 0], beta=90.0), config())
    assert out90.CD.item() == pytest.approx(-1.0)
    assert out90.CY.item() == pytest.approx(0.0, abs=1e-12)
    assert out90.CY_body.item() == pytest.approx(1.0)
    # beta 30, axial force 100 N: D = A cos 30 = 86.6, Yw = A sin 30 = 50
    out30 = reduce_points(raw_from_loads([0, 100, 0, 0, 0, 0], beta=30.0), config())
    assert out30.CD.item() == pytest.approx(np.cos(np.radians(30)))
    assert out30.CY.item() == pytest.approx(0.5)


def test_moment_transfer_of_lift_at_a_balance_centre_aft_of_the_mrc():
    # NF = 100 N up at the BMC; MRC 0.1 m forward of the BMC: r = (0.1, 0, 0).
    # r x F = (0.1,0,0) x (0,0,-100) = (0, 10, 0): M_mrc = PM - 10 -> nose down, Cm = -10/(qSc).
    cfg = config(mrc=(0.1, 0.0, 0.0), c=0.5)
    out = reduce_points(raw_from_loads([100, 0, 0, 0, 0, 0]), cfg)
    assert out.Cm.item() == pytest.approx(-10.0 / (100 * 1.0 * 0.5))
    off = reduce_points(
        raw_from_loads([100, 0, 0, 0, 0, 0]), config(mrc=(0.1, 0, 0), moment_transfer=False)
    )
    assert off.Cm.item() == 0.0
    assert off.attrs["reduction_moment_transfer"] == "off"


def test_moment_coefficients_use_chord_and_span():
    # RM = 2, PM = 3, YM = 4 N*m, q S = 100, b = 2, c = 0.5: Cl = 0.01, Cm = 0.06, Cn = 0.02
    out = reduce_points(raw_from_loads([0, 0, 0, 2, 3, 4]), config(b=2.0, c=0.5))
    assert out.Cl.item() == pytest.approx(0.01)
    assert out.Cm.item() == pytest.approx(0.06)
    assert out.Cn.item() == pytest.approx(0.02)
    # stability axes at alpha 0 equal body axes
    assert out.Cl_s.item() == pytest.approx(0.01)


def test_stability_axis_moments_at_alpha_90():
    # l_s = l cos a + n sin a = n; n_s = n cos a - l sin a = -l
    M = steps.stability_moments(np.array([2.0, 3.0, 4.0]), 90.0)
    np.testing.assert_allclose(M, [4.0, 3.0, -2.0], atol=1e-12)


def test_weight_loads_by_hand():
    # W = 10 N, CG 0.05 m forward of the BMC. alpha 0: gravity (0,0,10) -> NF = -10,
    # moment cg x F = (0, -0.5, 0): PM = -0.5 (nose down). alpha 90: gravity (-10,0,0) -> AF = 10.
    np.testing.assert_allclose(
        steps.weight_loads(10.0, (0.05, 0, 0), 0.0), [-10, 0, 0, 0, -0.5, 0], atol=1e-12
    )
    np.testing.assert_allclose(
        steps.weight_loads(10.0, (0.05, 0, 0), 90.0), [0, 10, 0, 0, 0, 0], atol=1e-12
    )


def test_weight_tare_fit_recovers_w_and_cg_and_is_removed():
    W, cg = 25.0, (0.03, 0.004, -0.01)
    alphas = np.array([-4.0, 0, 4, 8, 12, 16, 20])
    tare_loads = steps.weight_loads(W, cg, alphas) - steps.weight_loads(W, cg, 0.0)
    fit = fit_weight_tare(tare_loads, alphas, alpha0=0.0)
    assert fit.W == pytest.approx(W)
    np.testing.assert_allclose(fit.cg, cg, atol=1e-12)
    assert fit.rms == pytest.approx(0.0, abs=1e-10)
    # bridges referred to no load (zeros off) at alpha 10: 100 N of lift plus the weight
    meas = np.array([100.0, 0, 0, 0, 0, 0]) + fit.weight(10.0)
    out = reduce_points(raw_from_loads(meas, alpha=10.0), config(tares="fit"), tare=fit)
    assert out.NF.item() == pytest.approx(100.0)
    assert out.PM.item() == pytest.approx(0.0, abs=1e-12)
    assert out.attrs["reduction_tares"] == "on"


def test_weight_at_the_zeros_is_kept_through_a_nonlinear_calibration():
    # R = F + 0.001 F^2 on NF. W = 50 N, CG at the BMC: at alpha 0 the weight is NF = -50.
    # Zeros at alpha 0 read R0 = -50 + 2.5 = -47.5; a point at alpha 0 with 100 N of lift
    # carries NF = +50 in total and reads R = 50 + 2.5 = 52.5, so R - R0 = 100.
    # Relative loads solve F + 0.001 F^2 = 100: F = 91.61 N, 8.4 N short of the air load.
    # Referred to no load, R_e = R0 - (-50 + 2.5) = 0: total NF = 50, minus the weight -50 = 100.
    C2 = np.zeros((6, 21))
    C2[0, 0] = 1e-3
    cal = Calibration(C1=np.eye(6), C2=C2, capacity=np.full(6, 200.0))
    weight = steps.WeightTare(W=50.0, cg=(0.0, 0.0, 0.0))
    zero = cal.bridges(weight.weight(0.0))
    raw = raw_from_loads([50.0, 0, 0, 0, 0, 0], alpha=0.0, cal=cal)
    relative, _ = loads_from_bridges(np.array([100.0, 0, 0, 0, 0, 0]), cal)  # R - R0
    assert relative[0] == pytest.approx(91.608, abs=1e-3)  # the relative way falls short
    out = reduce_points(
        raw, config(calibration=cal, zeros=True, tares="fit"), zeros=zero, tare=weight
    )
    assert out.NF.item() == pytest.approx(100.0, abs=1e-5 * 200)
    assert out.CL.item() == pytest.approx(1.0, abs=1e-5 * 2)


def test_weight_tare_fit_from_total_loads():
    W, cg = 30.0, (0.01, 0.0, 0.02)
    alphas = np.array([-4.0, 4.0, 12.0, 20.0])
    fit = fit_weight_tare(steps.weight_loads(W, cg, alphas), alphas, absolute=True)
    assert fit.W == pytest.approx(W) and np.allclose(fit.cg, cg)


def test_weight_tare_needs_two_attitudes():
    with pytest.raises(BadInput, match="two distinct"):
        fit_weight_tare(np.zeros((2, 6)), [4.0, 4.0])


def test_tare_polar_interpolates_in_alpha():
    polar = TarePolar(alpha=np.array([0.0, 10.0]), loads_table=np.array([[0.0] * 6, [10.0] * 6]))
    np.testing.assert_allclose(polar.loads(2.5), [2.5] * 6)
    np.testing.assert_allclose(polar.loads(30.0), [10.0] * 6)  # held beyond the end


def test_zeros_are_subtracted_before_the_calibration():
    zero = np.array([0.5, -0.2, 0.1, 0.0, 0.3, 0.0])
    raw = raw_from_loads([100, 0, 0, 0, 0, 0], zero=zero)
    out = reduce_points(raw, config(zeros=True), zeros=zero)
    assert out.CL.item() == pytest.approx(1.0)
    with pytest.raises(BadInput, match="zeros"):
        reduce_points(raw, config(zeros=True))


def test_blockage_scales_q_by_one_plus_eps_squared():
    # eps = 0.01: q_c = 100 * 1.0201, CL = 100 / 102.01
    cfg = config(blockage=True, eps_solid=0.01, tunnel_area=10.0)
    out = reduce_points(raw_from_loads([100, 0, 0, 0, 0, 0]), cfg)
    assert out.CL.item() == pytest.approx(1.0 / 1.0201)
    assert out.qbar_corrected.item() == pytest.approx(102.01)
    assert out.attrs["reduction_blockage"] == "on"


def test_lift_interference_adds_upwash_to_alpha():
    # delta 0.1, S/C = 1/10, CL = 1: d_alpha = 0.01 rad = 0.572958 deg; alpha 0 -> 0.572958
    cfg = config(lift_interference=True, delta=0.1, tunnel_area=10.0)
    out = reduce_points(raw_from_loads([100, 0, 0, 0, 0, 0], alpha=0.0), cfg)
    assert out.d_alpha.item() == pytest.approx(np.degrees(0.01))
    assert out.alpha.item() == pytest.approx(np.degrees(0.01))
    assert out.alpha_uncorrected.item() == 0.0
    # lift rotated by d_alpha: CD = CN sin(d_alpha) > 0 (induced drag of the upwash)
    assert out.CD.item() == pytest.approx(np.sin(0.01), rel=1e-3)


def test_per_point_std_comes_from_the_samples():
    raw = raw_from_loads([100, 0, 0, 0, 0, 0], n=4)
    raw["bridge_NF"][:] = np.array([[99.0, 101.0, 99.0, 101.0]])
    out = reduce_points(raw, config())
    assert out.CL.item() == pytest.approx(1.0)
    assert out.CL_std.item() == pytest.approx(np.std([0.99, 1.01, 0.99, 1.01], ddof=1))


def test_wind_off_points_have_no_coefficients():
    out = reduce_points(raw_from_loads([1, 0, 0, 0, 0, 0], qbar=0.0), config())
    assert np.isnan(out.CL.item())
    assert out.NF.item() == pytest.approx(1.0)


def test_every_step_is_recorded_in_attrs():
    out = reduce_points(raw_from_loads([1, 0, 0, 0, 0, 0]), config())
    record = json.loads(out.attrs["reduction"])
    assert [r["step"] for r in record] == [
        "zeros",
        "loads",
        "tares",
        "moment_transfer",
        "axes",
        "coefficients",
        "blockage",
        "lift_interference",
    ]
    assert out.attrs["reduction_zeros"] == "off"
    assert out.CL.attrs["units"] == "1"


def test_bad_reference_geometry_is_bad_input():
    with pytest.raises(BadInput, match="reduction.S"):
        config(S=0.0)
