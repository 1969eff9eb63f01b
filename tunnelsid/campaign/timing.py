"""Tunnel occupancy time: predicted from the rig file before the run, measured after it.

A step (a data point, a wind-off zero, a tare point) occupies the tunnel for

    t_step = t_move + hold (+ hold with balance_stability) + samples / rate

``t_move``: the slowest commanded channel's time to come within its settle tolerance for good,
from the rig file's servo model of each axis (``[axes.<name>]`` rate deg/s, wn rad/s, zeta:
``x'' = wn^2 (u - x) - 2 zeta wn x'`` with ``|x'| <= rate``) and of the fan (``[flow]`` rate
Pa/s, tau s: a first-order lag, rate limited), integrated from the previous step's setpoints;
then the settle rule's hold (``tunnelsid.rig.base.SettleRule``: the rig file's, with the
campaign's ``[acquisition]`` settle keys), a second hold for the balance-stability window
when the rule has one, and the acquisition.
Wind-on time is the time of steps with qbar > 0; the rest is wind-off (zeros, tares and the
fan ramps to and from them). ``travel`` sums the axes' part of t_move, ``fan`` the flow's.

The measured occupancy comes from the campaign's own clock: the time stamp (mid-acquisition,
s since the campaign started) of each step in the journal. The span between the first and
the last acquisition is what both sides compare (the first move from wherever the rig stood
is not part of the campaign).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..rig.base import SettleRule

#: Integration step of the servo and fan models (s).
DT = 0.002


def axis_settle_times(
    moves: np.ndarray, rate: float, wn: float, zeta: float, tol: float, t_max: float = 120.0
) -> np.ndarray:
    """Time (s) until each step move of ``moves`` (deg) stays within ``tol`` of its target.

    Rate-limited second-order servo from rest (the rig file's axis model), integrated with
    the simulator's semi-implicit Euler step ``DT`` for all moves at once.
    """
    e = -np.abs(np.asarray(moves, dtype=float))  # position error x - u, from rest
    out = np.zeros(e.shape)
    v = np.zeros(e.shape)
    live = np.abs(e) > tol
    last_out = np.where(live, np.inf, 0.0)
    t = 0.0
    while np.any(live) and t < t_max:
        v = v + (-(wn * wn) * e - 2.0 * zeta * wn * v) * DT
        v = np.clip(v, -rate, rate)
        e = e + v * DT
        t += DT
        outside = np.abs(e) > tol
        last_out = np.where(outside, t, last_out)
        # settled for good: inside, and the remaining oscillation cannot leave the band
        # (energy bound: |e| + |v| / wn below the tolerance)
        done = ~outside & (np.abs(e) + np.abs(v) / max(wn, 1e-9) <= tol)
        live &= ~done
    out = np.where(np.isfinite(last_out), last_out, t)
    return out


def flow_settle_times(
    q_from: np.ndarray, q_to: np.ndarray, rate: float, tau: float, tol: np.ndarray
) -> np.ndarray:
    """Time (s) for the fan's qbar to come within ``tol`` (Pa) of ``q_to``: first-order lag
    with time constant ``tau`` and slew limit ``rate`` Pa/s (the rig file's ``[flow]``).

    Closed form: slewing at ``rate`` while the lag would ask for more (|dq| > rate tau),
    then exponential: t = max(|dq| - rate tau, 0) / rate + tau ln(min(|dq|, rate tau) / tol).
    """
    dq = np.abs(np.asarray(q_to, dtype=float) - np.asarray(q_from, dtype=float))
    tol = np.broadcast_to(np.asarray(tol, dtype=float), dq.shape)
    knee = rate * tau
    slew = np.clip(dq - knee, 0.0, None) / rate
    with np.errstate(divide="ignore", invalid="ignore"):
        tail = np.where(dq > tol, tau * np.log(np.minimum(dq, knee) / tol), 0.0)
    return slew + np.clip(tail, 0.0, None)


def predict_occupancy(
    steps: Sequence[Mapping[str, Any]],
    rig_config: Any,
    acquisition: Any,
    *,
    zero_samples: int | None = None,
    start: Mapping[str, float] | None = None,
    settle: SettleRule | None = None,
) -> dict[str, Any]:
    """Predicted tunnel time of ``steps`` (plan step dicts with ``kind`` and ``setpoints``).

    Returns ``{"total_s", "span_s", "wind_on_s", "wind_off_s", "travel_s", "fan_s",
    "moving_s", "n_steps", "per_step_s"}`` (travel: the axes' moves and settling; fan: the
    qbar changes; moving: the time either is under way). ``span_s`` is from the first
    acquisition to the last (what the measured occupancy is compared with), ``total_s``
    adds the first step. ``start``: the rig's state
    before the first step (default: every axis at 0, wind off). ``settle``: the settle rule
    the run uses (default: the rig file's, changed by ``acquisition``'s settle keys); its
    tolerances are where a move ends, the fan's narrowed by the rms readback turbulence
    (``[flow] turbulence`` x qbar), which must stay inside it too.
    """
    rule = settle or SettleRule.from_config(rig_config).changed(**acquisition.settle_changes())
    steps = [_as_dict(s) for s in steps]
    n = len(steps)
    state = {"qbar": 0.0, **{k: 0.0 for k in rig_config.axes}, **dict(start or {})}
    channels = sorted({k for s in steps for k in s["setpoints"]} | set(state))
    X = np.zeros((n + 1, len(channels)))
    cur = dict(state)
    X[0] = [cur.get(c, 0.0) for c in channels]
    for i, s in enumerate(steps):
        cur.update({k: float(v) for k, v in s["setpoints"].items()})
        X[i + 1] = [cur.get(c, 0.0) for c in channels]
    move = np.zeros(n)
    axes_t = np.zeros(n)
    fan_t = np.zeros(n)
    for j, c in enumerate(channels):
        d = np.diff(X[:, j])
        if c == "qbar":
            fl = rig_config.flow
            q = np.abs(X[1:, j])
            tol = np.array([rule.tolerance_of(c, v) for v in X[1:, j]])
            tol = np.maximum(tol - float(fl.get("turbulence", 0.0)) * q, 0.5 * tol)
            t = flow_settle_times(X[:-1, j], X[1:, j], float(fl["rate"]), float(fl["tau"]), tol)
            fan_t = np.maximum(fan_t, t)
        elif c in rig_config.axes:
            ax = rig_config.axes[c]
            t = np.zeros(n)
            moving = d != 0
            if moving.any():
                tol = min(rule.tolerance_of(c, v) for v in X[1:, j][moving])
                t[moving] = axis_settle_times(d[moving], ax.rate, ax.wn, ax.zeta, tol)
            axes_t = np.maximum(axes_t, t)
        else:
            continue
        move = np.maximum(move, t)
    hold = rule.hold * (2.0 if rule.balance_stability > 0 else 1.0)  # + the stability window
    acq = np.array(
        [
            (zero_samples if s["kind"] == "zero" and zero_samples else acquisition.samples)
            / acquisition.rate
            for s in steps
        ]
    )
    per = move + hold + acq
    wind_on = np.array([float(s["setpoints"].get("qbar", 0.0)) > 0 for s in steps])
    # span: from the middle of the first acquisition to the middle of the last
    span = float(per[1:].sum() + 0.5 * (acq[0] - acq[-1])) if n > 1 else 0.0
    return {
        "total_s": float(per.sum()),
        "span_s": span,
        "wind_on_s": float(per[wind_on].sum()),
        "wind_off_s": float(per[~wind_on].sum()),
        "travel_s": float(axes_t.sum()),
        "fan_s": float(fan_t.sum()),
        "moving_s": float(move.sum()),
        "n_steps": n,
        "per_step_s": [float(x) for x in per],
    }


def measured_occupancy(steps: Sequence[Any]) -> dict[str, Any] | None:
    """Measured tunnel time from the journal's steps (their ``reduced['time']`` stamps, s
    since the campaign started, at mid-acquisition): ``{"span_s", "wind_on_s",
    "wind_off_s", "n_steps"}``, a step's time being the gap since the previous step."""
    rows = [
        (float(s.reduced["time"]), float(s.setpoints.get("qbar", 0.0)) > 0)
        for s in steps
        if getattr(s, "reduced", None) and np.isfinite(s.reduced.get("time", np.nan))
    ]
    if len(rows) < 2:
        return None
    t = np.array([r[0] for r in rows])
    on = np.array([r[1] for r in rows])
    gaps = np.diff(t)
    return {
        "span_s": float(t[-1] - t[0]),
        "wind_on_s": float(gaps[on[1:]].sum()),
        "wind_off_s": float(gaps[~on[1:]].sum()),
        "n_steps": len(rows),
    }


def travel_costs(rig_config: Any, ranges: Mapping[str, Sequence[float]]) -> dict[str, float]:
    """Seconds per coded unit of each factor's travel: half its range / the axis rate (the
    cost ``tunnelsid.design.order.travel_order`` minimises; factors without an axis: 0)."""
    out = {}
    for f, (lo, hi) in ranges.items():
        ax = rig_config.axes.get(f)
        out[f] = 0.5 * (float(hi) - float(lo)) / float(ax.rate) if ax is not None else 0.0
    return out


def _as_dict(step: Any) -> Mapping[str, Any]:
    if isinstance(step, Mapping):
        return step
    return {"kind": step.kind, "setpoints": dict(step.setpoints)}
