"""Rates and lag states of the inputs, derived from time histories for the search.

Dynamic data (forced oscillations, ramps: CONVENTIONS "CSV with a run column") is a table
of samples with ``time`` (s) and, for several runs, ``run``. For each factor x of the model
the search may use:

- ``<x>_dot``: the rate dx/dt (deg/s), by central differences within each run, when the data
  does not record it;
- ``<x>_dot_lag<N>ms``: the rate through a first-order lag of time constant tau = N ms,
  z' = (x_dot - z) / tau, z = 0 at the start of each run, by its exact zero-order-hold
  discretisation z_k = phi z_{k-1} + (1 - phi) x_dot_{k-1}, phi = exp(-dt / tau).

A term ``c * alpha_dot_lag125ms`` is the indicial (Tobak) deficiency term of the unsteady
model x' = -b x + a alpha_dot with b = 1/tau and c = -a/b (tunnelsid.model.indicial).
Derived names are recognised on reading, so a model holding them can be evaluated again on
the raw data with :func:`derive_columns`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy.signal import lfilter

LAG_NAME = re.compile(r"^(?P<x>[A-Za-z_][A-Za-z0-9_]*)_dot_lag(?P<ms>\d+)ms$")
_RATE = re.compile(r"^(?P<x>[A-Za-z_][A-Za-z0-9_]*)_dot$")


def run_slices(frame: pd.DataFrame) -> list[np.ndarray] | None:
    """Row indices of each run in time order, or None when the data is not time histories.

    Time histories: a ``time`` column, at least 50 samples per run (runs from ``run`` when
    present), time strictly increasing in row order within a run, median step under 0.5 s.
    """
    if "time" not in frame.columns:
        return None
    t = frame["time"].to_numpy(dtype=float)
    if not np.all(np.isfinite(t)):
        return None
    if "run" in frame.columns:
        runs = frame["run"].to_numpy()
        order = pd.unique(runs)
        slices = [np.flatnonzero(runs == r) for r in order]
    else:
        slices = [np.arange(len(frame))]
    for s in slices:
        if s.size < 50:
            return None
        dt = np.diff(t[s])
        if np.any(dt <= 0) or float(np.median(dt)) >= 0.5:
            return None
    return slices


def rate(frame: pd.DataFrame, x: str, slices: Sequence[np.ndarray]) -> np.ndarray:
    """dx/dt by central differences (one-sided at the ends) within each run."""
    t = frame["time"].to_numpy(dtype=float)
    v = frame[x].to_numpy(dtype=float)
    out = np.empty_like(v)
    for s in slices:
        out[s] = np.gradient(v[s], t[s])
    return out


def lagged(u: np.ndarray, t: np.ndarray, tau: float, slices: Sequence[np.ndarray]) -> np.ndarray:
    """First-order lag of ``u`` with time constant ``tau`` (s), zero at each run's start."""
    out = np.zeros_like(u, dtype=float)
    for s in slices:
        us, ts = u[s], t[s]
        dt = np.diff(ts)
        if np.allclose(dt, dt[0], rtol=1e-6):  # uniform sampling: one recursive filter
            phi = math.exp(-dt[0] / tau)
            out[s] = lfilter([0.0, 1.0 - phi], [1.0, -phi], us)
            continue
        z = np.zeros(us.size)
        phis = np.exp(-dt / tau)
        for k in range(1, us.size):
            z[k] = phis[k - 1] * z[k - 1] + (1.0 - phis[k - 1]) * us[k - 1]
        out[s] = z
    return out


def lag_constants(frame: pd.DataFrame, slices: Sequence[np.ndarray], n: int = 25) -> list[int]:
    """Time constants (ms) to scan: log-spaced from 2 steps to a quarter of the shortest run."""
    t = frame["time"].to_numpy(dtype=float)
    dt = float(np.median(np.concatenate([np.diff(t[s]) for s in slices])))
    span = min(float(t[s][-1] - t[s][0]) for s in slices)
    lo, hi = 2.0 * dt, span / 4.0
    if hi <= lo:
        return []
    values = np.exp(np.linspace(math.log(lo), math.log(hi), n)) * 1000.0
    return sorted({round_ms(v) for v in values})


def round_ms(v: float) -> int:
    """Round to two significant digits, at least 1 ms."""
    e = max(int(math.floor(math.log10(v))) - 1, 0)
    return max(int(round(v / 10**e) * 10**e), 1)


def derive_columns(
    data: pd.DataFrame, factors: Sequence[str] = (), names: Sequence[str] = ()
) -> tuple[pd.DataFrame, dict[str, list[str]]]:
    """The table with rates and lag states added for time histories.

    ``factors``: the model factors to derive rates and lag scans for; ``names``: derived
    column names needed anyway (a model's own terms). Returns the new frame and
    ``{"rates": [...], "lags": {x_dot: [names...]}}``-style info as
    ``{"<x>_dot": [lag column names]}``. Non-time-history data is returned unchanged.
    """
    slices = run_slices(data)
    if slices is None:
        return data, {}
    frame = data.copy()
    t = frame["time"].to_numpy(dtype=float)
    info: dict[str, list[str]] = {}
    taus = lag_constants(frame, slices)
    wanted = list(dict.fromkeys(list(factors)))
    for name in names:
        m = LAG_NAME.match(name) or _RATE.match(name)
        if m and m.group("x") in frame.columns and name not in frame.columns:
            wanted.append(m.group("x"))
    for x in dict.fromkeys(wanted):
        if x not in frame.columns or x == "time" or x.endswith("_dot"):
            continue
        xd = f"{x}_dot"
        if xd not in frame.columns:
            frame[xd] = rate(frame, x, slices)
        u = frame[xd].to_numpy(dtype=float)
        if not np.all(np.isfinite(u)) or np.ptp(u) == 0:
            continue
        extra = [
            int(m.group("ms")) for n in names if (m := LAG_NAME.match(n)) and m.group("x") == x
        ]
        cols = []
        for ms in sorted(set(taus) | set(extra)):
            col = f"{xd}_lag{ms}ms"
            if col not in frame.columns:
                frame[col] = lagged(u, t, ms / 1000.0, slices)
            cols.append(col)
        if x in factors:
            info[xd] = cols
    return frame, info
