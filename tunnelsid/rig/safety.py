"""The software safety layer (the second layer; the tunnel's own interlocks are the first).

- every setpoint is checked against the envelope (per-axis limits, qbar limits and the
  rig file's combined linear inequalities) before it is sent: ``check`` raises SafetyAbort
  and the tunnel does not move;
- trajectories (dynamic mode) are checked for position, rate and acceleration;
- balance loads are watched in % of capacity on raw samples, per component and combined,
  with warn and abort levels (``assess``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ..balance import BRIDGES, COMPONENTS, Calibration, bridge_zeros, invert_bridges
from ..errors import BadInput, SafetyAbort
from .config import AXES, RigConfig

SETPOINTS = (*AXES, "qbar")


class Safety:
    def __init__(self, config: RigConfig) -> None:
        self.config = config
        self.calibration = Calibration.from_mapping(config.balance, "balance")
        self.capacity = self.calibration.capacity

    def limits(self, name: str) -> tuple[float, float]:
        if name == "qbar":
            return tuple(self.config.flow["limits"])  # type: ignore[return-value]
        return self.config.axes[name].limits

    def violations(self, point: Mapping[str, float]) -> list[str]:
        """Every envelope limit the point breaks, in words (empty when inside)."""
        out = []
        for name, value in point.items():
            if name not in SETPOINTS:
                continue
            lo, hi = self.limits(name)
            if not lo <= value <= hi:
                out.append(f"{name} = {value:g} is outside [{lo:g}, {hi:g}]")
        for c in self.config.envelope:
            if all(k in point for k in c["coefficients"]):
                s = sum(v * point[k] for k, v in c["coefficients"].items())
                if s > c["max"] + 1e-9:
                    expr = " + ".join(f"{v:g}*{k}" for k, v in c["coefficients"].items())
                    out.append(f"{c['name']}: {expr} = {s:g} exceeds {c['max']:g}")
        return out

    def validate(self, setpoints: Mapping[str, Any]) -> dict[str, float]:
        """Names and numbers: BadInput for an unknown channel or a non-finite value."""
        if not isinstance(setpoints, Mapping) or not setpoints:
            raise BadInput(f"setpoints {setpoints!r}: expected a mapping of channel -> value")
        out = {}
        for name, value in setpoints.items():
            if name not in SETPOINTS:
                raise BadInput(f"setpoint {name!r}: not a setpoint channel (expected {SETPOINTS})")
            try:
                x = float(value)
            except (TypeError, ValueError):
                raise BadInput(f"setpoint {name} = {value!r}: not a number") from None
            if not np.isfinite(x):
                raise BadInput(f"setpoint {name} = {value!r}: not finite")
            out[name] = x
        return out

    def check(self, setpoints: Mapping[str, float], current: Mapping[str, float]) -> None:
        """Raise SafetyAbort (before anything is sent) when the commanded state, the current
        commands updated with ``setpoints``, breaks the envelope."""
        state = {**{k: v for k, v in current.items() if k in SETPOINTS}, **setpoints}
        bad = self.violations(state)
        if bad:
            raise SafetyAbort(
                "setpoint refused, outside the envelope (the tunnel did not move): "
                + "; ".join(bad)
            )

    def check_trajectory(self, time: np.ndarray, alpha: np.ndarray, current: Mapping[str, float]):
        """Positions, rate and acceleration of a commanded alpha(t) before it is sent."""
        t = np.asarray(time, dtype=float)
        a = np.asarray(alpha, dtype=float)
        if t.ndim != 1 or t.shape != a.shape or len(t) < 2:
            raise BadInput("trajectory: time and alpha must be 1-D arrays of the same length >= 2")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(a))):
            raise BadInput("trajectory: time and alpha must be finite")
        if np.any(np.diff(t) <= 0):
            raise BadInput("trajectory: time must increase")
        lo, hi = self.limits("alpha")
        if a.min() < lo or a.max() > hi:
            raise SafetyAbort(
                f"trajectory refused: alpha spans [{a.min():g}, {a.max():g}], "
                f"outside [{lo:g}, {hi:g}]"
            )
        for k in (int(np.argmin(a)), int(np.argmax(a))):
            self.check({"alpha": float(a[k])}, current)
        dyn = self.config.dynamic
        rate = np.gradient(a, t)
        if np.max(np.abs(rate)) > dyn["max_rate"] * (1 + 1e-9):
            raise SafetyAbort(
                f"trajectory refused: alpha rate {np.max(np.abs(rate)):.4g} deg/s exceeds "
                f"{dyn['max_rate']:g} deg/s"
            )
        acc = np.gradient(rate, t)
        if np.max(np.abs(acc)) > dyn["max_accel"] * (1 + 1e-9):
            raise SafetyAbort(
                f"trajectory refused: alpha acceleration {np.max(np.abs(acc)):.4g} deg/s^2 "
                f"exceeds {dyn['max_accel']:g} deg/s^2"
            )

    # ------------------------------------------------------------------ balance loads
    def loads(self, samples: Mapping[str, np.ndarray]) -> np.ndarray:
        """Balance loads (n, 6) in N and N*m from raw bridge samples, with the rig file's zeros
        at the sample's T_balance and the calibration inverted as the reduction inverts it
        (:func:`tunnelsid.balance.invert_bridges`). A sample whose inversion diverges (bridge
        outputs far beyond the calibrated range) is an overload: its loads are +inf."""
        R = np.stack([np.asarray(samples[name], dtype=float) for name in BRIDGES], 1)
        b = self.config.balance
        T = samples["T_balance"] if "T_balance" in samples else b["T_ref"]
        dR = R - bridge_zeros(b["zero"], b["zero_drift"], b["T_ref"], np.broadcast_to(T, len(R)))
        F, converged, _ = invert_bridges(dR, self.calibration)
        F[~converged] = np.inf
        return F

    def assess(self, samples: Mapping[str, np.ndarray]) -> tuple[str, str, dict[str, float]]:
        """("ok" | "warn" | "abort", message, peak % of capacity per component and combined)."""
        pct = np.abs(self.loads(samples)) / self.capacity * 100.0
        pct = pct[~np.any(np.isnan(pct), axis=1)]  # samples lost on the link are NaN rows
        if pct.size == 0:
            return "ok", "", {}
        if np.isinf(pct).any():
            return (
                "abort",
                "balance overload: bridge outputs beyond the calibrated range "
                "(the calibration inversion diverged) on raw samples",
                {},
            )
        peak = pct.max(axis=0)
        combined = float(pct.sum(axis=1).max())
        info = {c: float(p) for c, p in zip(COMPONENTS, peak, strict=True)}
        info["combined"] = combined
        s = self.config.safety
        worst = int(np.argmax(peak))
        name = COMPONENTS[worst]
        if peak[worst] >= s["abort_pct"]:
            return (
                "abort",
                f"balance overload: {name} at {peak[worst]:.0f}% of capacity "
                f"({self.capacity[worst]:g}) on raw samples, abort level {s['abort_pct']:g}%",
                info,
            )
        if combined >= s["combined_abort_pct"]:
            return (
                "abort",
                f"balance overload: combined load {combined:.0f}% of capacity, "
                f"abort level {s['combined_abort_pct']:g}%",
                info,
            )
        if peak[worst] >= s["warn_pct"]:
            return (
                "warn",
                f"balance load high: {name} at {peak[worst]:.0f}% of capacity "
                f"(warn level {s['warn_pct']:g}%)",
                info,
            )
        return "ok", "", info
