"""The simulated wind tunnel: model support, flow, 6-component balance, pluggable truth.

One ``SimTunnel`` holds the physical state and integrates it on its own clock (sim seconds,
``[sim] speed`` times wall time, or a virtual clock that only moves when someone waits when
speed is 0). Everything that reads it (the in-process rig, the Modbus and serial servers)
goes through the same methods, so a campaign over Modbus sees the same tunnel as one
in-process.

Physics, all in the units of CONVENTIONS:

- support and control actuators (alpha, beta, de, da, dr): second-order servos
  ``x'' = u'' + wn^2 (u - x) + 2 zeta wn (u' - x')`` with the velocity clamped to the rate
  limit, so steps overshoot (zeta < 1) and settle; the commanded u may follow a trajectory
  (dynamic mode) whose rate and acceleration are fed forward (u' = u'' = 0 for steps), with
  the stiffer gain ``[dynamic] wn`` and the acceleration limit ``[dynamic] max_accel``.
  ``sweep`` tracks the direction alpha was last moved (+1 up, -1 down).
- qbar: first-order fan lag with a rate limit, plus a turbulence fluctuation (an
  Ornstein-Uhlenbeck process of relative rms ``turbulence``).
- T0 warms with qbar and cools towards ambient; T_balance lags T0.
- balance: coefficients from the truth (plus ``[[effects]]`` and the ``[[unsteady]]`` lag
  states) -> body forces and moments at the MRC -> moment transfer to the balance moment centre
  (``M_bmc = M_mrc + mrc x F``) -> plus the weight of the metric part at the attitude -> balance
  components (NF = -Z, AF = -X, SF = Y, RM, PM, YM) -> bridges
  ``R = zero + drift (T_balance - T_ref) + C1 F + C2 h(F)`` + noise (mV/V).

Faults (``inject``/``clear``; the physical ones act here, the link ones are read by the
servers): see ``FAULTS``.
"""

from __future__ import annotations

import math
import threading
import time as _time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from ..balance import BRIDGES, COMPONENTS, Calibration, body_to_balance, bridge_zeros, weight_loads
from ..data import BODY_COEFFICIENTS
from ..errors import BadInput
from ..terms import hinge, parse_terms
from .config import AXES, FAULT_NAMES, RigConfig, load_rig_file
from .protocol import DYNAMIC_EXTRA_UNITS, SAMPLE_UNITS

#: Fault names and what they do.
FAULTS = {
    "silent_peer": "the server reads requests and never answers",
    "drop_connection": "the server closes every connection (and refuses new ones while active)",
    "modbus_exception": "every request gets a Modbus exception reply (code, default 4)",
    "corrupt_frames": "the serial stream corrupts every Nth frame (every, default 5)",
    "stuck_actuator": "an axis (axis, default alpha) stops moving and never settles",
    "balance_overload": "a load on a component (component, pct of capacity, default NF 150)",
    "loss_of_qbar": "the fan trips: qbar decays to zero whatever is commanded",
    "nan_readings": "a channel (channel, default bridge_NF) reads NaN: a failed sensor",
    "frozen_readings": "a channel (channel, default bridge_NF) repeats the value it had when"
    " the fault came on: a frozen conditioner",
}
assert set(FAULTS) == set(FAULT_NAMES)

R_AIR = 287.05
GAMMA = 1.4


class Clock:
    """Sim time: ``speed`` sim seconds per wall second; speed 0 is a virtual clock that only
    advances in ``sleep`` (as fast as the computer goes, deterministic)."""

    def __init__(self, speed: float) -> None:
        self.speed = float(speed)
        self._w0 = _time.monotonic()
        self._offset = 0.0

    @property
    def virtual(self) -> bool:
        return self.speed <= 0

    def now(self) -> float:
        if self.virtual:
            return self._offset
        return (_time.monotonic() - self._w0) * self.speed + self._offset

    def sleep(self, dt: float) -> None:
        if dt <= 0:
            return
        if self.virtual:
            self._offset += dt
        else:
            _time.sleep(dt / self.speed)


class _Poly:
    """sum c_i term_i over a mapping of floats or arrays (terms in CONVENTIONS syntax)."""

    def __init__(self, block: Mapping[str, Any]) -> None:
        self.terms = parse_terms(list(block["terms"]))
        self.coefficients = [float(c) for c in block["coefficients"]]
        self.variables = sorted({v for t in self.terms for v in t.variables})

    def scalar(self, env: Mapping[str, float]) -> float:
        total = 0.0
        for term, c in zip(self.terms, self.coefficients, strict=True):
            v = c
            for f in term.factors:  # the terms' one spline rule, on floats
                v *= float(hinge(env[f.var], f.knot, f.direction)) ** f.power
            total += v
        return total

    def array(self, env: Mapping[str, np.ndarray], n: int) -> np.ndarray:
        out = np.zeros(n)
        for term, c in zip(self.terms, self.coefficients, strict=True):
            out += c * term.evaluate(env, n)
        return out


class _Lag:
    """x_dot = -b(alpha) x + a(alpha) alpha_dot; the coefficient increment is -x (+ cq term)."""

    def __init__(self, spec: Mapping[str, Any]) -> None:
        self.name = spec["name"]
        self.coefficient = spec["coefficient"]
        self.a = _Poly(spec["a"])
        self.b = _Poly(spec["b"])
        self.cq = _Poly(spec["cq"]) if "cq" in spec else None


class _Relay:
    def __init__(self, spec: Mapping[str, Any]) -> None:
        self.name = spec["name"]
        self.coefficient = spec["coefficient"]
        self.variable = spec["variable"]
        self.on = spec["on"]
        self.off = spec["off"]
        self.poly = _Poly(spec)


def resolve_truth(spec: Any) -> Callable[[Mapping[str, np.ndarray]], Mapping[str, np.ndarray]]:
    """A truth callable from a callable (returned as is) or a ``[truth]`` table."""
    if callable(spec):
        return spec
    if not isinstance(spec, Mapping):
        raise BadInput(f"truth: expected a table with a kind or a callable, got {spec!r}")
    from .truth import load_truth

    return load_truth(dict(spec))


class Recorder:
    """Samples at ``rate`` Hz: ``left`` to take (-1: continuous), ``rows`` not yet drained."""

    def __init__(self) -> None:
        self.rate = 0.0
        self.next = 0.0
        self.left = 0
        self.rows: list[tuple] = []

    def start(self, rate: float, count: int, t: float) -> None:
        self.rate, self.next, self.left, self.rows = float(rate), t, int(count), []

    def add(self, row: tuple) -> None:
        self.rows.append(row)
        self.next += 1.0 / self.rate
        if self.left > 0:
            self.left -= 1


class SimTunnel:
    """The simulated tunnel. Thread-safe: every public method takes the tunnel's lock."""

    def __init__(
        self,
        config: RigConfig | Mapping[str, Any] | str,
        *,
        truth: Any = None,
        seed: int | None = None,
        speed: float | None = None,
    ) -> None:
        self.config = cfg = load_rig_file(config)
        self.lock = threading.RLock()
        self.truth = resolve_truth(truth if truth is not None else cfg.truth)
        self.rng = np.random.default_rng(cfg.sim["seed"] if seed is None else seed)
        self.clock = Clock(cfg.sim["speed"] if speed is None else speed)
        self.dt = float(cfg.sim["dt"])
        self.t = self.clock.now()
        self.t_start = self.t
        self._axes = [cfg.axes[a] for a in AXES]
        self.pos = [min(max(0.0, a.limits[0]), a.limits[1]) for a in self._axes]
        self.vel = [0.0] * len(AXES)
        self.cmd = list(self.pos)
        self.sweep = 0.0
        self.trajectory: tuple[np.ndarray, ...] | None = None  # t, alpha, rate, acceleration
        self.q = 0.0
        self.q_cmd = 0.0
        self.turb = 0.0
        self._turb_t = self.t - 1e3  # first sample: drawn from the stationary distribution
        fl = cfg.flow
        self.T0 = fl["T_amb"]
        self.Tb = fl["T_amb"]
        self.p0 = fl["p0"]
        # balance
        b = cfg.balance
        self.calibration = Calibration.from_mapping(b, "balance")
        self.capacity = self.calibration.capacity
        self.bridge_noise = np.asarray(b["noise"], dtype=float)
        #: calibration mode: loads (NF..YM, N and N*m) applied to the balance on its
        #: calibration stand, replacing air loads and weight; None in the tunnel
        self.stand_loads: np.ndarray | None = None
        # effects
        self.term_effects = [
            (e["coefficient"], _Poly(e)) for e in cfg.effects if e["kind"] == "terms"
        ]
        self.lags = [
            _Lag(e) for e in (*cfg.unsteady, *(e for e in cfg.effects if e["kind"] == "lag"))
        ]
        self.relays = [_Relay(e) for e in cfg.effects if e["kind"] == "hysteresis"]
        self.lag_x = [0.0] * len(self.lags)
        self.relay_on = [0.0] * len(self.relays)
        # recorders: samples at fixed times, drained by readers; the first is the rig's
        self.recorder = Recorder()
        self.recorders: list[Recorder] = [self.recorder]
        # faults; listeners are called with the fault names after every change (a server
        # drops or restores its connections at once)
        self.faults: dict[str, dict[str, Any]] = {}
        self.fault_listeners: list[Callable[[dict[str, dict[str, Any]]], None]] = []
        for name, params in cfg.faults.items():
            self.inject(name, **params)

    # ------------------------------------------------------------------ faults
    def inject(self, name: str, **params: Any) -> None:
        """Switch a fault on (see ``FAULTS``); parameters as in the rig file's ``[faults]``."""
        if name not in FAULTS:
            raise BadInput(f"fault {name!r}: unknown (expected one of {sorted(FAULTS)})")
        params = dict(params)
        with self.lock:
            self.sync()
            if name == "stuck_actuator":
                axis = params.setdefault("axis", "alpha")
                if axis not in AXES:
                    raise BadInput(f"fault stuck_actuator: axis {axis!r} is not one of {AXES}")
            if name == "balance_overload":
                comp = params.setdefault("component", "NF")
                if comp not in COMPONENTS:
                    raise BadInput(
                        f"fault balance_overload: component {comp!r} not in {COMPONENTS}"
                    )
                params.setdefault("pct", 150.0)
            if name == "modbus_exception":
                params.setdefault("code", 4)
            if name == "corrupt_frames":
                params.setdefault("every", 5)
            if name in ("nan_readings", "frozen_readings"):
                channel = params.setdefault("channel", "bridge_NF")
                if channel not in SAMPLE_UNITS or channel == "sweep":
                    raise BadInput(
                        f"fault {name}: channel {channel!r} is not a measured channel"
                        f" (expected one of {[c for c in SAMPLE_UNITS if c != 'sweep']})"
                    )
                params.pop("value", None)  # frozen at the first reading under the fault
            self.faults[name] = dict(params)
        self._faults_changed()

    def _faults_changed(self) -> None:
        for cb in list(self.fault_listeners):
            cb(dict(self.faults))

    def clear(self, name: str | None = None) -> None:
        """Clear one fault, or all of them."""
        with self.lock:
            self.sync()
            if name is None:
                self.faults.clear()
            else:
                self.faults.pop(name, None)
        self._faults_changed()

    # ------------------------------------------------------------------ commands
    def command(self, setpoints: Mapping[str, float]) -> None:
        """Set new targets (no envelope check here: that is the rig's safety layer)."""
        with self.lock:
            self.sync()
            for name, value in setpoints.items():
                value = float(value)
                if name == "qbar":
                    self.q_cmd = value
                    continue
                i = AXES.index(name)
                if name == "alpha":
                    self.trajectory = None  # a new alpha command ends a trajectory
                    if value != self.cmd[i]:
                        self.sweep = 1.0 if value > self.cmd[i] else -1.0
                self.cmd[i] = value

    def command_trajectory(self, times: np.ndarray, alpha: np.ndarray) -> float:
        """Make alpha follow ``alpha(t)`` (sim times relative to now); returns the start time."""
        with self.lock:
            self.sync()
            t = np.asarray(times, dtype=float) + self.t
            a = np.asarray(alpha, dtype=float)
            rate = np.gradient(a, t) if len(t) > 1 else np.zeros_like(a)
            accel = np.gradient(rate, t) if len(t) > 1 else np.zeros_like(a)
            self.trajectory = (t, a, rate, accel)
            return float(t[0])

    def stop(self) -> None:
        """Stop every motion where it is."""
        with self.lock:
            self.sync()
            self.trajectory = None
            for i in range(len(AXES)):
                self.cmd[i] = self.pos[i]

    @property
    def commands(self) -> dict[str, float]:
        with self.lock:
            return {**dict(zip(AXES, self.cmd, strict=True)), "qbar": self.q_cmd}

    # ------------------------------------------------------------------ time
    def now(self) -> float:
        return self.clock.now()

    def sync(self) -> None:
        """Bring the state up to the clock."""
        with self.lock:
            self._advance(self.clock.now())

    def sleep(self, dt: float) -> None:
        """Let ``dt`` sim seconds pass (sleeps wall time, or moves a virtual clock)."""
        self.clock.sleep(dt)
        self.sync()

    def _at_rest(self) -> bool:
        if self.trajectory is not None or any(self.lag_x):
            return False
        for i in range(len(AXES)):
            if self.vel[i] != 0.0 or self.pos[i] != self.cmd[i]:
                return False
        target = 0.0 if "loss_of_qbar" in self.faults else self.q_cmd
        return self.q == target

    def _advance(self, t_end: float) -> None:
        if t_end <= self.t:
            return
        while self.t < t_end:
            active = [r for r in self.recorders if r.left != 0]
            t_next = min([t_end, *(r.next for r in active)])
            if t_next > self.t:
                self._integrate(t_next)
            due = [r for r in active if self.t >= r.next - 1e-12]
            if due:
                row = self._snapshot()
                for r in due:
                    r.add(row)

    def _integrate(self, t_end: float) -> None:
        """Integrate the state from self.t to t_end with steps of at most dt."""
        total = t_end - self.t
        if self._at_rest():
            self._thermal(total)
            self.t = t_end
            return
        n = max(1, math.ceil(total / self.dt - 1e-9))
        h = total / n
        for _ in range(n):
            self._step(h)
            if self._at_rest():
                rest = t_end - self.t
                if rest > 0:
                    self._thermal(rest)
                break
        self.t = t_end

    def _thermal(self, h: float) -> None:
        fl = self.config.flow
        q_eff = self.q
        T_inf = fl["T_amb"] + fl["heating"] * fl["cooling_tau"] * q_eff / fl["q_ref"]
        self.T0 = T_inf + (self.T0 - T_inf) * math.exp(-h / fl["cooling_tau"])
        self.Tb += (self.T0 - self.Tb) * (1.0 - math.exp(-h / fl["balance_tau"]))

    def _step(self, h: float) -> None:
        t_new = self.t + h
        stuck = self.faults.get("stuck_actuator", {}).get("axis")
        traj = self.trajectory
        alpha_prev = self.pos[0]
        for i, ax in enumerate(self._axes):
            if AXES[i] == stuck:
                self.vel[i] = 0.0
                continue
            x, v = self.pos[i], self.vel[i]
            if i == 0 and traj is not None:
                self.pos[0], self.vel[0] = self._track(traj, ax, x, v, h, t_new)
                continue
            u, rate, wn = self.cmd[i], ax.rate, ax.wn
            v += (wn * wn * (u - x) - 2.0 * ax.zeta * wn * v) * h
            v = max(-rate, min(rate, v))
            x += v * h
            if abs(x - u) < 1e-7 and abs(v) < 1e-6:
                x, v = u, 0.0
            self.pos[i], self.vel[i] = x, v
        if traj is not None:
            if self.vel[0] > 1e-6:
                self.sweep = 1.0
            elif self.vel[0] < -1e-6:
                self.sweep = -1.0
            if t_new > traj[0][-1]:
                self.trajectory = None
        # flow
        fl = self.config.flow
        if "loss_of_qbar" in self.faults:
            self.q += (0.0 - self.q) * (1.0 - math.exp(-h / 0.3))
            if self.q < 1e-6:
                self.q = 0.0
        else:
            dq = (self.q_cmd - self.q) * (1.0 - math.exp(-h / fl["tau"]))
            lim = fl["rate"] * h
            self.q += max(-lim, min(lim, dq))
            if abs(self.q - self.q_cmd) < 1e-6:
                self.q = self.q_cmd
        self._thermal(h)
        # lag states and relays
        if self.lags:
            alpha = self.pos[0]
            alpha_dot = (alpha - alpha_prev) / h
            env = {"alpha": alpha}
            for k, lag in enumerate(self.lags):
                b = lag.b.scalar(env)
                a = lag.a.scalar(env)
                x = self.lag_x[k]
                decay = math.exp(-b * h)
                gain = (1.0 - decay) / b if b > 1e-12 else h
                x = x * decay + a * alpha_dot * gain
                self.lag_x[k] = 0.0 if abs(x) < 1e-14 and alpha_dot == 0.0 else x
        self.t = t_new
        if self.relays:
            env = self._env_scalar()
            for k, r in enumerate(self.relays):
                v = env[r.variable]
                if v > r.on:
                    self.relay_on[k] = 1.0
                elif v < r.off:
                    self.relay_on[k] = 0.0

    def _track(self, traj, ax, x: float, v: float, h: float, t_new: float) -> tuple[float, float]:
        """The oscillation drive following alpha(t): the tracking error e = x - u obeys
        e'' = -wn^2 e - 2 zeta wn e' (rate and acceleration fed forward), integrated on e so a
        converged drive follows u exactly; the rate and acceleration limits still clamp."""
        dyn = self.config.dynamic
        wn = max(ax.wn, dyn["wn"])
        tt, aa, rr, acc_ff = traj
        u0 = float(np.interp(self.t, tt, aa))
        ud0 = float(np.interp(self.t, tt, rr)) if self.t <= tt[-1] else 0.0
        u1 = float(np.interp(t_new, tt, aa))
        ud1 = float(np.interp(t_new, tt, rr)) if t_new <= tt[-1] else 0.0
        udd = float(np.interp(t_new, tt, acc_ff)) if t_new <= tt[-1] else 0.0
        e, ed = x - u0, v - ud0
        e_acc = -wn * wn * e - 2.0 * ax.zeta * wn * ed
        amax = dyn["max_accel"]
        e_acc = max(-amax - udd, min(amax - udd, e_acc))
        ed += e_acc * h
        rate = max(ax.rate, dyn["max_rate"])
        ed = max(-rate - ud1, min(rate - ud1, ed))
        e += ed * h
        self.cmd[0] = u1
        return u1 + e, ud1 + ed

    def _env_scalar(self) -> dict[str, float]:
        env = dict(zip(AXES, self.pos, strict=True))
        env.update(
            qbar=self.q,
            time=self.t - self.t_start,
            T_balance=self.Tb,
            T0=self.T0,
            p0=self.p0,
            sweep=self.sweep,
            alpha_dot=self.vel[0],
            q=self.vel[0],
        )
        return env

    # ------------------------------------------------------------------ sampling
    def _snapshot(self) -> tuple:
        fl = self.config.flow
        # turbulence: exact OU update from its last update time
        dt = max(self.t - self._turb_t, 0.0)
        self._turb_t = self.t
        rho = math.exp(-dt / fl["turbulence_tau"])
        self.turb = (
            self.turb * rho
            + fl["turbulence"] * math.sqrt(1 - rho * rho) * self.rng.standard_normal()
        )
        return (
            self.t,
            *self.pos,
            self.vel[0],
            self.q * (1.0 + self.turb),
            self.T0,
            self.Tb,
            self.p0,
            self.sweep,
            *self.lag_x,
            *self.relay_on,
        )

    def start_recording(
        self, rate: float, count: int = -1, recorder: Recorder | None = None, *, sync=True
    ) -> float:
        """Record ``count`` samples (-1: until stopped) at ``rate`` Hz from now, the first
        one now (its time is returned). Pending samples of that recorder are discarded.
        ``sync=False``: from the state's time (right after a command, the same instant)."""
        if not rate > 0:
            raise BadInput(f"acquisition rate {rate!r}: must be > 0 Hz")
        rec = recorder or self.recorder
        with self.lock:
            if sync:
                self.sync()
            if rec not in self.recorders:
                self.recorders.append(rec)
            rec.start(rate, count, self.t)
            if count != 0:
                rec.add(self._snapshot())
            return self.t

    def stop_recording(self, recorder: Recorder | None = None) -> None:
        with self.lock:
            (recorder or self.recorder).left = 0

    @property
    def recording(self) -> bool:
        return self.recorder.left != 0

    def pending(self, recorder: Recorder | None = None) -> int:
        return len((recorder or self.recorder).rows)

    def record(self, duration: float, rate: float, dynamic: bool = False) -> dict[str, np.ndarray]:
        """Record ``round(duration * rate)`` samples (at least one) at ``rate`` Hz from now,
        waiting on the sim clock until they are taken; the channels as ``take_samples``."""
        n = max(1, int(round(duration * rate)))
        self.start_recording(rate, n)
        self.sleep((n - 1) / rate)
        while self.recording:
            self.sleep(0.5 / rate)
        return self.take_samples(dynamic=dynamic)

    def take_samples(
        self, dynamic: bool = False, recorder: Recorder | None = None
    ) -> dict[str, np.ndarray]:
        """Drain the recorded samples: a dict channel -> array (with ``time``)."""
        rec = recorder or self.recorder
        with self.lock:
            self.sync()
            rows, rec.rows = rec.rows, []
        return self.measure(rows, dynamic=dynamic)

    def read_now(self, dynamic: bool = False) -> dict[str, float]:
        """One sample of every channel at the current time."""
        with self.lock:
            self.sync()
            row = self._snapshot()
        out = self.measure([row], dynamic=dynamic)
        return {k: float(v[0]) for k, v in out.items()}

    def read_readbacks(self) -> dict[str, float]:
        """Readbacks of the setpoint channels and the time only (no balance: cheap)."""
        with self.lock:
            self.sync()
            row = self._snapshot()
        out = {"time": self.t}
        for i, ax in enumerate(self._axes):
            out[ax.name] = row[1 + i] + float(self.rng.standard_normal()) * ax.noise
        noise = self.config.flow["noise_qbar"]
        out["qbar"] = max(row[2 + len(AXES)], 0.0) + float(self.rng.standard_normal()) * noise
        return self._bad_readings(out)

    def measure(self, rows: list[tuple], dynamic: bool = False) -> dict[str, np.ndarray]:
        """Turn state snapshots into measured channels (vectorised over the rows)."""
        cfg = self.config
        n = len(rows)
        if n == 0:
            keys = ["time", *SAMPLE_UNITS, *(DYNAMIC_EXTRA_UNITS if dynamic else ())]
            return {k: np.zeros(0) for k in keys}
        arr = np.asarray(rows, dtype=float)
        t = arr[:, 0]
        pos = {a: arr[:, 1 + i] for i, a in enumerate(AXES)}
        k0 = 1 + len(AXES)
        alpha_dot = arr[:, k0]
        qbar = np.maximum(arr[:, k0 + 1], 0.0)
        T0, Tb, p0, sweep = arr[:, k0 + 2], arr[:, k0 + 3], arr[:, k0 + 4], arr[:, k0 + 5]
        lag_x = arr[:, k0 + 6 : k0 + 6 + len(self.lags)]
        relay = arr[:, k0 + 6 + len(self.lags) :]
        rho_air = p0 / (R_AIR * T0)
        V = np.sqrt(2.0 * qbar / rho_air)
        mach = V / np.sqrt(GAMMA * R_AIR * T0)
        model = cfg.model
        with np.errstate(divide="ignore", invalid="ignore"):
            q_hat = np.where(
                V > 0.1, np.radians(alpha_dot) * model["c"] / (2.0 * np.maximum(V, 0.1)), 0.0
            )
        state = {
            **pos,
            "qbar": qbar,
            "mach": mach,
            "V": V,
            "alpha_dot": alpha_dot,
            "q": alpha_dot,
            "p_hat": np.zeros(n),
            "q_hat": q_hat,
            "r_hat": np.zeros(n),
            "time": t - self.t_start,
            "T_balance": Tb,
            "T0": T0,
            "p0": p0,
            "sweep": sweep,
        }
        coeffs = self.truth(state)
        C = {}
        for name in BODY_COEFFICIENTS:
            v = np.asarray(coeffs.get(name, 0.0), dtype=float)
            C[name] = np.broadcast_to(v, (n,)).astype(float).copy()
        for name, poly in self.term_effects:
            C[name] += poly.array(state, n)
        for k, lag in enumerate(self.lags):
            C[lag.coefficient] -= lag_x[:, k]
            if lag.cq is not None:
                l_ = cfg.dynamic["l"]
                with np.errstate(divide="ignore", invalid="ignore"):
                    lv = np.where(V > 0.1, l_ / np.maximum(V, 0.1), 0.0)
                C[lag.coefficient] += lv * lag.cq.array(state, n) * alpha_dot
        for k, r in enumerate(self.relays):
            C[r.coefficient] += relay[:, k] * r.poly.array(state, n)
        qS = qbar * model["S"]
        F = np.stack([qS * C["CX"], qS * C["CY"], qS * C["CZ"]], axis=1)
        M = np.stack(
            [qS * model["b"] * C["Cl"], qS * model["c"] * C["Cm"], qS * model["b"] * C["Cn"]],
            axis=1,
        )
        M = M + np.cross(np.asarray(model["mrc"]), F)
        loads = body_to_balance(F, M) + weight_loads(
            cfg.weight["W"], np.asarray(cfg.weight["cg"]), pos["alpha"]
        )
        if self.stand_loads is not None:
            loads = np.broadcast_to(self.stand_loads, (n, 6)).copy()
        ov = self.faults.get("balance_overload")
        if ov:
            j = COMPONENTS.index(ov["component"])
            loads[:, j] += float(ov["pct"]) / 100.0 * self.capacity[j]
        b = cfg.balance
        R = self.calibration.bridges(loads) + bridge_zeros(
            b["zero"], b["zero_drift"], b["T_ref"], Tb
        )
        R += self.rng.standard_normal((n, 6)) * self.bridge_noise
        out: dict[str, np.ndarray] = {"time": t}
        for ax in self._axes:
            out[ax.name] = pos[ax.name] + self.rng.standard_normal(n) * ax.noise
        out["qbar"] = qbar + self.rng.standard_normal(n) * cfg.flow["noise_qbar"]
        for j, name in enumerate(BRIDGES):
            out[name] = R[:, j]
        fl = cfg.flow
        out["T_balance"] = Tb + self.rng.standard_normal(n) * fl["noise_T"]
        out["T0"] = T0 + self.rng.standard_normal(n) * fl["noise_T"]
        out["p0"] = p0 + self.rng.standard_normal(n) * fl["noise_p0"]
        out["sweep"] = sweep
        if dynamic:
            out["alpha_dot"] = alpha_dot
            out["q"] = alpha_dot
        return self._bad_readings(out)

    def _bad_readings(self, out: dict[str, Any]) -> dict[str, Any]:
        """The ``nan_readings`` and ``frozen_readings`` faults on measured channels (arrays
        or single readings): NaN, or the value the channel had when the fault came on."""
        for name in ("nan_readings", "frozen_readings"):
            fault = self.faults.get(name)
            if not fault or fault["channel"] not in out:
                continue
            channel = fault["channel"]
            values = np.asarray(out[channel], dtype=float)
            if name == "nan_readings":
                value = float("nan")
            else:
                value = fault.setdefault("value", float(values.flat[0]) if values.size else 0.0)
            out[channel] = np.full_like(values, value) if values.ndim else value
        return out

    # ------------------------------------------------------------------ status
    def status(self) -> dict[str, Any]:
        """What a PLC would report: positions, commands, motion and fault flags."""
        with self.lock:
            self.sync()
            moving = not self._at_rest()
            return {
                "time": self.t,
                "moving": moving,
                "commands": self.commands,
                "faults": {k: dict(v) for k, v in self.faults.items()},
                "flow_fault": "loss_of_qbar" in self.faults,
                "actuator_fault": "stuck_actuator" in self.faults,
            }
