"""Dynamic-test inputs: forced oscillations, schedules, ramps, Schroeder sweeps, multisines."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelsid.design import dynamic as dy
from tunnelsid.errors import BadInput


def test_forced_oscillation_frequency_follows_the_reduced_frequency():
    # k = omega l / V  ->  omega = 0.1 * 30 / 0.5 = 6 rad/s
    ds = dy.forced_oscillation(
        alpha0=12.0, amplitude=4.0, k=0.1, l=0.5, V=30.0, cycles=3, rate=500.0
    )
    assert ds.attrs["omega"] == pytest.approx(6.0)
    t = ds.time.values
    assert t[-1] == pytest.approx(3 * 2 * np.pi / 6.0, abs=1 / 500)
    assert ds.alpha.max() == pytest.approx(16.0, abs=1e-3)
    assert ds.alpha.mean() == pytest.approx(12.0, abs=0.01)
    # alpha_dot is the analytic derivative: matches central differences to O(dt^2 omega^3 A)
    num = np.gradient(ds.alpha.values, t)
    assert np.max(np.abs(num[1:-1] - ds.alpha_dot.values[1:-1])) < 4 * 6.0**3 * (1 / 500) ** 2
    assert np.array_equal(ds.q.values, ds.alpha_dot.values)
    assert ds.alpha.attrs["units"] == "deg" and ds.alpha_dot.attrs["units"] == "deg/s"


def test_oscillation_schedule_is_the_full_product_of_alpha0_amplitude_and_k():
    sch = dy.oscillation_schedule([0, 10, 20], [2.0, 5.0], [0.05, 0.1, 0.2], l=0.5, V=30.0)
    assert len(sch) == 18
    assert sch.run.tolist() == list(range(1, 19))
    assert len(sch.drop_duplicates(["alpha0", "amplitude", "k"])) == 18
    assert np.allclose(sch.omega, sch.k * 30.0 / 0.5)
    stacked = dy.schedule_inputs(sch.iloc[:4], l=0.5, V=30.0)
    assert stacked.sizes["run"] == 4
    assert set(stacked.data_vars) >= {"alpha", "alpha_dot", "q"}


def test_ramp_holds_then_moves_at_the_commanded_rate():
    ds = dy.ramp(-2.0, 38.0, rate_deg_s=20.0, hold=0.5, rate_hz=100.0)
    t, a = ds.time.values, ds.alpha.values
    assert a[t < 0.5].tolist() == [-2.0] * int(np.sum(t < 0.5))
    assert a[-1] == pytest.approx(38.0)
    assert ds.attrs["ramp_time"] == pytest.approx(2.0)
    moving = (t > 0.55) & (t < 2.45)
    assert np.allclose(np.gradient(a, t)[moving], 20.0)
    assert np.allclose(ds.alpha_dot.values[moving], 20.0)
    down = dy.ramp(30.0, 0.0, 15.0)
    assert down.attrs["rate_deg_s"] == -15.0 and down.alpha_dot.min() == -15.0


def test_schroeder_sweep_covers_the_band_with_a_flat_spectrum_and_given_peak():
    ds = dy.schroeder_sweep(
        alpha0=20.0, amplitude=5.0, f_min=0.2, f_max=2.0, duration=10.0, rate=100.0
    )
    u = ds.alpha.values - 20.0
    assert np.max(np.abs(u)) == pytest.approx(5.0)
    spec = np.abs(np.fft.rfft(u))
    h = np.array(ds.attrs["harmonics"])
    assert h.min() == 2 and h.max() == 20  # f0 = 0.1 Hz
    assert np.allclose(spec[h], spec[h].mean(), rtol=1e-9)
    other = np.delete(spec, h)
    assert other.max() < 1e-9 * spec[h].max()
    # Schroeder phases keep the peak factor far below the sqrt(2 N) of phases all equal
    assert ds.attrs["relative_peak_factor"] < 1.6


def test_multisine_inputs_are_orthogonal_with_low_peak_factor():
    ds = dy.multisine(3, harmonics=30, duration=10.0, rate=100.0, amplitudes=[2.0, 1.0, 1.0])
    names = ds.attrs["names"]
    assert names == ["alpha", "de", "da"]
    sets = [set(map(int, s.split(","))) for s in ds.attrs["harmonics"]]
    assert all(not (a & b) for i, a in enumerate(sets) for b in sets[i + 1 :])
    U = np.array([ds[n].values for n in names])
    G = U @ U.T
    cos = G / np.sqrt(np.outer(np.diag(G), np.diag(G)))
    # disjoint harmonics over whole periods: inner products vanish to rounding
    assert np.max(np.abs(cos - np.eye(3))) < 1e-10
    # Morelli's optimised multisines reach RPF about 1.1 with ~10 harmonics; the bound here
    # is 1.2 (a single sine has 1, Schroeder phases about 1.3 for so few harmonics)
    rpf = ds.attrs["relative_peak_factor"]
    assert max(rpf) < 1.2
    assert [dy.relative_peak_factor(u) for u in U] == pytest.approx(rpf, rel=1e-9)
    assert np.max(np.abs(ds.alpha.values)) == pytest.approx(2.0)
    assert np.array_equal(ds.q.values, ds.alpha_dot.values)


@pytest.mark.parametrize(
    "call",
    [
        lambda: dy.forced_oscillation(0, 5, k=-0.1, l=0.5, V=30),
        lambda: dy.forced_oscillation(0, 5, k=2.0, l=0.5, V=30, rate=20),
        lambda: dy.ramp(5, 5, 10),
        lambda: dy.multisine(4, harmonics=3, duration=10),
        lambda: dy.schroeder_sweep(0, 1, 1.0, 1.05, 5),
    ],
)
def test_bad_dynamic_inputs_raise_bad_input(call):
    with pytest.raises(BadInput):
        call()
