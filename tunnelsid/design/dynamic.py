"""Dynamic-test inputs as time series (../shared/reference/unsteady.md, "Test inputs").

Every function returns an xarray Dataset with dimension ``time`` (s) and variables ``alpha``
(deg), ``alpha_dot`` (deg/s) and ``q`` (deg/s; pure pitch, q = alpha_dot), with attrs that
describe the input. Derivatives are analytic, not differenced.

- forced oscillation  alpha = alpha_0 + A sin(omega t), omega = k V / l (k = omega l / V)
- ramp                hold, constant-rate ramp, hold
- Schroeder sweep     sum of harmonics of f_0 = 1/T with phases phi_j = -pi j^2 / N
- multisine           several inputs on disjoint harmonic sets (mutually orthogonal over
                      the record), phases optimised for a low relative peak factor
                      RPF = (max u - min u) / (2 sqrt(2) rms(u))
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd
import xarray as xr

from ..errors import BadInput


def _positive(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not v > 0:
        raise BadInput(f"{name} = {v!r}: expected a positive number")
    return float(v)


def _finite(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not np.isfinite(v):
        raise BadInput(f"{name} = {v!r}: expected a finite number")
    return float(v)


def _dataset(t: np.ndarray, alpha: np.ndarray, alpha_dot: np.ndarray, attrs: dict) -> xr.Dataset:
    ds = xr.Dataset(
        {
            "alpha": ("time", alpha, {"units": "deg", "long_name": "angle of attack"}),
            "alpha_dot": ("time", alpha_dot, {"units": "deg/s", "long_name": "rate of alpha"}),
            "q": ("time", alpha_dot.copy(), {"units": "deg/s", "long_name": "body pitch rate"}),
        },
        coords={"time": ("time", t, {"units": "s", "long_name": "time since run start"})},
    )
    ds.attrs.update({k: v for k, v in attrs.items() if v is not None})
    return ds


def relative_peak_factor(u: np.ndarray) -> float:
    """RPF = (max u - min u) / (2 sqrt(2) rms(u - mean u)); 1 for a single sinusoid."""
    u = np.asarray(u, dtype=float)
    rms = np.sqrt(np.mean((u - u.mean()) ** 2))
    return float((u.max() - u.min()) / (2 * np.sqrt(2) * rms)) if rms > 0 else float("inf")


def forced_oscillation(
    alpha0: float,
    amplitude: float,
    k: float,
    l: float,
    V: float,
    cycles: float = 5,
    rate: float = 200.0,
) -> xr.Dataset:
    """alpha(t) = alpha0 + amplitude sin(omega t) for ``cycles`` periods, sampled at ``rate``.

    omega = k V / l (rad/s) from the reduced frequency k = omega l / V; l (m) the
    characteristic length, V (m/s) the airspeed. alpha_dot = amplitude omega cos(omega t).
    """
    alpha0 = _finite("alpha0", alpha0)
    amplitude = _positive("amplitude", amplitude)
    k, l, V = _positive("k", k), _positive("l", l), _positive("V", V)
    cycles, rate = _positive("cycles", cycles), _positive("rate", rate)
    omega = k * V / l
    f = omega / (2 * np.pi)
    if rate < 10 * f:
        raise BadInput(f"rate = {rate:g} Hz: under 10 samples per cycle of {f:.4g} Hz")
    duration = cycles / f
    n = int(round(duration * rate)) + 1
    t = np.arange(n) / rate
    alpha = alpha0 + amplitude * np.sin(omega * t)
    alpha_dot = amplitude * omega * np.cos(omega * t)
    return _dataset(
        t,
        alpha,
        alpha_dot,
        {
            "input": "forced_oscillation",
            "alpha0": alpha0,
            "amplitude": amplitude,
            "k": k,
            "l": l,
            "V": V,
            "omega": omega,
            "frequency_hz": f,
            "cycles": cycles,
            "rate": rate,
        },
    )


def oscillation_schedule(
    alpha0s: Sequence[float],
    amplitudes: Sequence[float],
    ks: Sequence[float],
    l: float,
    V: float,
    cycles: float = 5,
    rate: float = 200.0,
    *,
    randomize: bool = False,
    seed: int = 1,
) -> pd.DataFrame:
    """The alpha_0 x amplitude x k product as a table of runs.

    Columns: run (1..), alpha0 (deg), amplitude (deg), k, omega (rad/s), frequency_hz,
    duration (s), cycles, rate (Hz). ``randomize`` shuffles the run order (seeded).
    Build each run's time series with ``forced_oscillation(**row)`` via :func:`schedule_inputs`.
    """
    l, V = _positive("l", l), _positive("V", V)
    rows = []
    for a0, amp, k in itertools.product(alpha0s, amplitudes, ks):
        a0, amp, k = _finite("alpha0", a0), _positive("amplitude", amp), _positive("k", k)
        omega = k * V / l
        f = omega / (2 * np.pi)
        rows.append(
            {
                "alpha0": a0,
                "amplitude": amp,
                "k": k,
                "omega": omega,
                "frequency_hz": f,
                "duration": cycles / f,
                "cycles": float(cycles),
                "rate": float(rate),
            }
        )
    if not rows:
        raise BadInput("oscillation_schedule: alpha0s, amplitudes and ks must each be non-empty")
    df = pd.DataFrame(rows)
    if randomize:
        df = df.iloc[np.random.default_rng(seed).permutation(len(df))].reset_index(drop=True)
    df.insert(0, "run", np.arange(1, len(df) + 1))
    df.attrs.update({"l": l, "V": V})
    return df


def schedule_inputs(schedule: pd.DataFrame, l: float, V: float) -> xr.Dataset:
    """Every run of an oscillation schedule as one Dataset with dimensions (run, time).

    Runs shorter than the longest are padded with NaN at the end.
    """
    runs = [
        forced_oscillation(r.alpha0, r.amplitude, r.k, l, V, r.cycles, r.rate)
        for r in schedule.itertuples()
    ]
    return stack_runs(runs, schedule["run"].to_numpy())


def stack_runs(runs: Sequence[xr.Dataset], run_ids: Sequence[int] | None = None) -> xr.Dataset:
    """Datasets with dimension time (same sample rate) stacked on a new ``run`` dimension."""
    if not runs:
        raise BadInput("stack_runs: no runs")
    longest = max(runs, key=lambda d: d.sizes["time"])
    t = longest["time"].values
    padded = [r.reindex(time=t[: r.sizes["time"]]).reindex(time=t) for r in runs]
    ds = xr.concat([p.drop_attrs(deep=False) for p in padded], dim="run")
    ds = ds.assign_coords(
        run=np.asarray(run_ids if run_ids is not None else range(1, len(runs) + 1))
    )
    ds.attrs["input"] = "schedule"
    return ds


def ramp(
    alpha_start: float,
    alpha_end: float,
    rate_deg_s: float,
    hold: float = 1.0,
    rate_hz: float = 200.0,
) -> xr.Dataset:
    """Hold at alpha_start for ``hold`` s, ramp at |rate_deg_s| to alpha_end, hold again.

    alpha_dot is +-rate during the ramp and 0 in the holds (pitch-up when end > start).
    """
    a0, a1 = _finite("alpha_start", alpha_start), _finite("alpha_end", alpha_end)
    if a0 == a1:
        raise BadInput("ramp: alpha_start equals alpha_end")
    r = _positive(
        "rate_deg_s", abs(rate_deg_s) if isinstance(rate_deg_s, (int, float)) else rate_deg_s
    )
    rate_hz = _positive("rate_hz", rate_hz)
    if isinstance(hold, bool) or not isinstance(hold, (int, float)) or hold < 0:
        raise BadInput(f"hold = {hold!r}: expected a number >= 0")
    t_ramp = abs(a1 - a0) / r
    duration = 2 * hold + t_ramp
    t = np.arange(int(round(duration * rate_hz)) + 1) / rate_hz
    s = np.sign(a1 - a0)
    alpha = np.clip(a0 + s * r * (t - hold), min(a0, a1), max(a0, a1))
    alpha_dot = np.where((t >= hold) & (t <= hold + t_ramp), s * r, 0.0)
    return _dataset(
        t,
        alpha,
        alpha_dot,
        {
            "input": "ramp",
            "alpha_start": a0,
            "alpha_end": a1,
            "rate_deg_s": s * r,
            "hold": float(hold),
            "ramp_time": t_ramp,
            "rate": rate_hz,
        },
    )


def _harmonic_signal(
    t: np.ndarray, f0: float, harmonics: np.ndarray, phases: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """u = sum_j cos(2 pi h_j f0 t + phi_j) and its time derivative (unit amplitudes)."""
    w = 2 * np.pi * f0 * harmonics
    arg = np.outer(t, w) + phases
    return np.cos(arg).sum(axis=1), (-np.sin(arg) * w).sum(axis=1)


def schroeder_phases(n: int) -> np.ndarray:
    """phi_j = -pi j^2 / n, j = 1..n (Schroeder, flat power spectrum)."""
    j = np.arange(1, n + 1)
    return -np.pi * j**2 / n


def schroeder_sweep(
    alpha0: float,
    amplitude: float,
    f_min: float,
    f_max: float,
    duration: float,
    rate: float = 200.0,
) -> xr.Dataset:
    """A Schroeder-phased sweep of every harmonic of f0 = 1/duration in [f_min, f_max].

    alpha = alpha0 + c sum_j cos(2 pi j f0 t + phi_j), phi_j = -pi j^2 / N, c set so that the
    peak excursion is ``amplitude`` (deg). One period per record: the spectrum is exact.
    """
    alpha0 = _finite("alpha0", alpha0)
    amplitude = _positive("amplitude", amplitude)
    duration, rate = _positive("duration", duration), _positive("rate", rate)
    f_min, f_max = _positive("f_min", f_min), _positive("f_max", f_max)
    n = int(round(duration * rate))
    f0 = rate / n
    h = np.arange(max(1, int(np.ceil(f_min / f0 - 1e-9))), int(np.floor(f_max / f0 + 1e-9)) + 1)
    if len(h) < 2:
        raise BadInput(
            f"schroeder_sweep: [{f_min:g}, {f_max:g}] Hz holds fewer than two "
            f"harmonics of 1/duration = {f0:.4g} Hz"
        )
    if f_max > rate / 10:
        raise BadInput(f"rate = {rate:g} Hz: under 10 samples per cycle of f_max = {f_max:g} Hz")
    t = np.arange(n) / rate
    u, du = _harmonic_signal(t, f0, h.astype(float), schroeder_phases(len(h)))
    c = amplitude / np.max(np.abs(u))
    return _dataset(
        t,
        alpha0 + c * u,
        c * du,
        {
            "input": "schroeder_sweep",
            "alpha0": alpha0,
            "amplitude": amplitude,
            "f0": f0,
            "harmonics": [int(x) for x in h],
            "f_min": f_min,
            "f_max": f_max,
            "duration": n / rate,
            "rate": rate,
            "relative_peak_factor": relative_peak_factor(u),
        },
    )


def optimise_phases(
    harmonics: np.ndarray, n: int, rng: np.random.Generator, iterations: int = 200, tries: int = 6
) -> tuple[np.ndarray, float]:
    """Phases of unit cosines at integer ``harmonics`` (n samples per period) with low RPF.

    Clipping iteration (van der Ouderaa et al.): clip the signal at a fraction of its peak,
    take the phases of the clipped signal's harmonics, repeat, keep the best; started from
    Schroeder phases and from random phases. Returns phases and the RPF reached.
    """
    best_phi, best = None, np.inf
    for trial in range(tries):
        phi = (
            schroeder_phases(len(harmonics))
            if trial == 0
            else rng.uniform(-np.pi, np.pi, len(harmonics))
        )
        for _ in range(iterations):
            spec = np.zeros(n // 2 + 1, dtype=complex)
            spec[harmonics] = np.exp(1j * phi)
            u = np.fft.irfft(spec, n)
            r = relative_peak_factor(u)
            if r < best:
                best, best_phi = r, phi.copy()
            peak = np.max(np.abs(u))
            clipped = np.clip(u, -0.9 * peak, 0.9 * peak)
            phi = np.angle(np.fft.rfft(clipped)[harmonics])
    assert best_phi is not None
    return best_phi, float(best)


DEFAULT_NAMES = ("alpha", "de", "da", "dr")


def multisine(
    n_inputs: int,
    harmonics: int | Sequence[int],
    duration: float,
    rate: float = 200.0,
    amplitudes: float | Sequence[float] = 1.0,
    *,
    names: Sequence[str] | None = None,
    offsets: Sequence[float] | None = None,
    seed: int = 1,
) -> xr.Dataset:
    """Orthogonal phase-optimised multisines on disjoint harmonic sets (Morelli).

    ``harmonics``: the number of harmonics of f0 = 1/duration to use (1..H), or their list;
    input i takes harmonics i, i + n, i + 2n, ... of that list, so the inputs are mutually
    orthogonal over the record (disjoint frequencies, whole periods). Phases minimise each
    input's relative peak factor; the input is scaled so its peak excursion is its amplitude.
    Variables: one per input (``names``, default alpha, de, da, dr, ...) and ``<name>_dot``;
    with alpha among them also ``alpha_dot`` and ``q`` (pure pitch). attrs record the
    harmonics, the RPF reached per input and the largest normalised inner product between
    inputs.
    """
    if isinstance(n_inputs, bool) or not isinstance(n_inputs, int) or n_inputs < 1:
        raise BadInput(f"n_inputs = {n_inputs!r}: expected a positive integer")
    duration, rate = _positive("duration", duration), _positive("rate", rate)
    n = int(round(duration * rate))
    f0 = rate / n
    if isinstance(harmonics, (int, np.integer)) and not isinstance(harmonics, bool):
        hs = np.arange(1, int(harmonics) + 1)
    else:
        hs = np.array(sorted({int(h) for h in harmonics}))
    if len(hs) < n_inputs or hs.min() < 1:
        raise BadInput(f"harmonics: need at least one positive harmonic per input ({n_inputs})")
    if hs.max() * f0 > rate / 10:
        raise BadInput(
            f"rate = {rate:g} Hz: under 10 samples per cycle of the top harmonic "
            f"{hs.max() * f0:.4g} Hz"
        )
    amps = np.broadcast_to(np.asarray(amplitudes, dtype=float), (n_inputs,)).copy()
    if np.any(amps <= 0) or not np.all(np.isfinite(amps)):
        raise BadInput(f"amplitudes = {amplitudes!r}: expected positive numbers")
    names = (
        list(names)
        if names is not None
        else [DEFAULT_NAMES[i] if i < len(DEFAULT_NAMES) else f"d_{i}" for i in range(n_inputs)]
    )
    if len(names) != n_inputs or len(set(names)) != n_inputs:
        raise BadInput(f"names = {names!r}: need {n_inputs} distinct names")
    offs = np.zeros(n_inputs) if offsets is None else np.asarray(offsets, dtype=float)
    if offs.shape != (n_inputs,):
        raise BadInput(f"offsets: need {n_inputs} values")
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    data: dict[str, Any] = {}
    sets, rpfs, signals = [], [], []
    for i in range(n_inputs):
        h = hs[i::n_inputs]
        phi, rpf = optimise_phases(h, n, rng)
        u, du = _harmonic_signal(t, f0, h.astype(float), phi)
        c = amps[i] / np.max(np.abs(u))
        signals.append(c * u)
        units = "deg"
        data[names[i]] = ("time", offs[i] + c * u, {"units": units})
        data[f"{names[i]}_dot"] = ("time", c * du, {"units": f"{units}/s"})
        sets.append([int(x) for x in h])
        rpfs.append(rpf)
    if "alpha" in names:
        data["q"] = ("time", data["alpha_dot"][1].copy(), {"units": "deg/s"})
    S = np.array(signals)
    G = S @ S.T
    norms = np.sqrt(np.diag(G))
    C = np.abs(G / np.outer(norms, norms))
    np.fill_diagonal(C, 0.0)
    ds = xr.Dataset(data, coords={"time": ("time", t, {"units": "s"})})
    ds.attrs.update(
        {
            "input": "multisine",
            "names": list(names),
            "f0": f0,
            "duration": n / rate,
            "rate": rate,
            "harmonics": [",".join(map(str, s)) for s in sets],
            "relative_peak_factor": rpfs,
            "max_inner_product": float(C.max()) if n_inputs > 1 else 0.0,
        }
    )
    return ds
