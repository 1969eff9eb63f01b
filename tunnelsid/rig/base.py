"""What every rig driver shares: the safety layer around set/acquire, settling, the safe
sequence, the event record. A driver supplies the link: ``_send``, ``_read``, ``_now``,
``_sleep``, ``_record`` (raw samples), ``_plc_status`` and ``connect``/``close``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from typing import Any, Protocol

import numpy as np
import xarray as xr

from ..balance import BRIDGES
from ..errors import BadInput, RigFault, SafetyAbort
from .config import AXES, COMPONENTS, RigConfig
from .protocol import DYNAMIC_EXTRA_UNITS, SAMPLE_UNITS, ChannelInfo, Health
from .safety import SETPOINTS, Safety


def samples_to_dataset(data: Mapping[str, np.ndarray], attrs: Mapping[str, Any]) -> xr.Dataset:
    """Raw samples as a Dataset: dimension ``sample``, coordinate ``time`` (s, rig clock)."""
    units = {**SAMPLE_UNITS, **DYNAMIC_EXTRA_UNITS}
    t = np.asarray(data["time"], dtype=float)
    ds = xr.Dataset(coords={"time": ("sample", t, {"units": "s", "long_name": "rig clock"})})
    for name, values in data.items():
        if name == "time":
            continue
        ds[name] = ("sample", np.asarray(values, dtype=float), {"units": units.get(name, "")})
    ds.attrs.update({k: v for k, v in attrs.items() if v is not None})
    return ds


def trajectory_arrays(trajectory: Any) -> tuple[np.ndarray, np.ndarray]:
    """(time s, alpha deg) of a dynamic-mode trajectory: a Dataset or a mapping with both."""
    if isinstance(trajectory, xr.Dataset):
        if "alpha" not in trajectory:
            raise BadInput("trajectory: needs a variable alpha (deg)")
        t = np.asarray(trajectory["time"].values, dtype=float)
        a = np.asarray(trajectory["alpha"].values, dtype=float)
    elif isinstance(trajectory, Mapping):
        try:
            t = np.asarray(trajectory["time"], dtype=float)
            a = np.asarray(trajectory["alpha"], dtype=float)
        except KeyError as exc:
            raise BadInput(f"trajectory: missing {exc}") from None
    else:
        raise BadInput("trajectory: expected an xarray Dataset with time and alpha")
    return t, a


#: Fewest samples on which a channel that reads the same value every time counts as frozen.
FROZEN_MIN_SAMPLES = 8
#: A channel is judged frozen only where its noise is at least this many steps of the
#: float32 the samples travel in (a finer noise may legitimately read one value).
FROZEN_MIN_STEPS = 10


def channel_noise(config: RigConfig) -> dict[str, float]:
    """Rms noise per raw sample of each measured channel the rig file states a noise for:
    ``[balance] noise`` (the bridges, mV/V), ``[axes.<name>] noise`` (the readbacks, deg),
    ``[flow] noise_qbar`` (Pa), ``noise_T`` (T0 and T_balance, K) and ``noise_p0`` (Pa).

    Only the file's own values count: the simulator's defaults describe its sensors, not a
    real rig's, whose slow registers (a PT100, a barometer, a held encoder readback) may
    read one value over a whole acquisition. A channel without a stated noise (or 0) may
    legitimately read constant."""
    raw = config.raw
    stated_balance = "noise" in _section(raw, "balance")
    noise = (
        dict(zip(BRIDGES, config.balance.get("noise", ()), strict=False)) if stated_balance else {}
    )
    axes = _section(raw, "axes")
    noise.update(
        {name: a.noise for name, a in config.axes.items() if "noise" in _section(axes, name)}
    )
    flow = _section(raw, "flow")
    for key, channels in (
        ("noise_qbar", ("qbar",)),
        ("noise_T", ("T0", "T_balance")),
        ("noise_p0", ("p0",)),
    ):
        if key in flow:
            noise.update(dict.fromkeys(channels, config.flow[key]))
    return {name: float(v) for name, v in noise.items()}


def _section(raw: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    value = raw.get(key) if isinstance(raw, Mapping) else None
    return value if isinstance(value, Mapping) else {}


def reading_problem(data: Mapping[str, np.ndarray], config: RigConfig) -> str | None:
    """Why an acquisition's samples cannot be a measurement (None when they can).

    A sample lost on the link is a row of NaN in every channel (the driver keeps the time
    base) and is no problem unless every sample was lost. A non-finite value on a sample
    that arrived is a failed sensor or conditioner. A channel that reads exactly the same
    value on at least :data:`FROZEN_MIN_SAMPLES` samples, where the rig file gives it noise
    (:func:`channel_noise`) of at least :data:`FROZEN_MIN_STEPS` float32 steps at that
    value, is a frozen sensor or conditioner (a noisy channel always scatters); a channel
    without noise is never judged so.
    """
    channels = {
        k: np.asarray(v, dtype=float)
        for k, v in data.items()
        if not k.startswith("_") and k not in ("time", "sweep") and np.ndim(v) == 1
    }
    if not channels:
        return None
    block = np.stack(list(channels.values()), axis=1)
    if block.shape[0] == 0:
        return "no samples"
    lost = np.all(np.isnan(block), axis=1)
    if lost.all():
        return f"all {block.shape[0]} samples lost on the link"
    for name, values in channels.items():
        bad = ~np.isfinite(values[~lost])
        if bad.any():
            return (
                f"{name} is not finite (NaN or inf) on {int(bad.sum())} of {int((~lost).sum())}"
                " samples (a failed sensor or conditioner?)"
            )
    noise = channel_noise(config)
    for name, values in channels.items():
        sigma = noise.get(name, 0.0)
        kept = values[~lost]
        if sigma <= 0 or kept.size < FROZEN_MIN_SAMPLES or not np.all(kept == kept[0]):
            continue
        if sigma < FROZEN_MIN_STEPS * float(np.spacing(np.float32(abs(kept[0])))):
            continue  # the noise is finer than the samples can show
        units = SAMPLE_UNITS.get(name, "")
        return (
            f"{name} reads {kept[0]:.7g} {units} on all {kept.size} samples, where the rig"
            f" file gives it a noise of {sigma:g} {units} (a frozen sensor or conditioner?)"
        )
    return None


def bad_readings(data: Mapping[str, np.ndarray], config: RigConfig, source: str) -> str | None:
    """The rig fault's message for an acquisition from ``source`` (the rig, a balance stream,
    the calibration stand) whose samples cannot be a measurement (:func:`reading_problem`),
    None when they can."""
    problem = reading_problem(data, config)
    if problem is None:
        return None
    return f"bad readings from {source}: {problem}; the samples are not used"


class DoneStatus:
    """A status that is already complete."""

    done = True

    def wait(self, timeout: float | None = None) -> None:
        return None


#: Floor of the qbar settle tolerance, Pa (the rule's relative tolerance times a small qbar).
QBAR_TOLERANCE_FLOOR = 5.0


@dataclass(frozen=True)
class SettleRule:
    """When a rig is settled at its targets: THE settle rule of every tunnelsid rig.

    Settled when every target's readback has stayed within its tolerance for ``hold``
    seconds of rig time (readbacks polled every ``BaseRig.poll_interval``), and, with
    ``balance_stability`` > 0 (mV/V), a following window of ``hold`` s of samples has every
    readback within tolerance and no balance bridge drifting by more than
    ``balance_stability`` over it (least-squares slope x window length: robust to the
    per-sample noise, where a peak-to-peak is not). Not settled after ``timeout`` s of rig
    time: RigFault naming what did not settle.

    Tolerances: ``tolerance[name]`` (channel units) where given, else qbar
    ``max(qbar_relative * |target|, 5 Pa)``. Built from the rig file
    (:meth:`from_config`: ``[axes.<name>] tolerance``, ``[flow] tolerance``, ``[support]
    hold, settle_timeout, balance_stability``); a campaign changes it with
    :meth:`changed` (``[acquisition]`` keys).
    """

    tolerance: Mapping[str, float]
    qbar_relative: float
    hold: float
    timeout: float
    balance_stability: float = 0.0

    @classmethod
    def from_config(cls, cfg: RigConfig) -> SettleRule:
        return cls(
            tolerance={name: float(cfg.axes[name].tolerance) for name in AXES},
            qbar_relative=float(cfg.flow["tolerance"]),
            hold=float(cfg.support["hold"]),
            timeout=float(cfg.support["settle_timeout"]),
            balance_stability=float(cfg.support["balance_stability"]),
        )

    def changed(
        self,
        *,
        tolerance: Mapping[str, float] | None = None,
        hold: float | None = None,
        timeout: float | None = None,
        balance_stability: float | None = None,
    ) -> SettleRule:
        """This rule with the given parts replaced (``tolerance`` entries override per channel)."""
        return replace(
            self,
            tolerance={**self.tolerance, **{k: float(v) for k, v in (tolerance or {}).items()}},
            hold=self.hold if hold is None else float(hold),
            timeout=self.timeout if timeout is None else float(timeout),
            balance_stability=(
                self.balance_stability if balance_stability is None else float(balance_stability)
            ),
        )

    def tolerance_of(self, name: str, target: float) -> float:
        """The settle tolerance of channel ``name`` at ``target`` (channel units)."""
        if name in self.tolerance:
            return float(self.tolerance[name])
        if name == "qbar":
            return max(self.qbar_relative * abs(target), QBAR_TOLERANCE_FLOOR)
        raise BadInput(f"settle: no tolerance for channel {name!r}")

    def describe(self, targets: Mapping[str, float] | None = None) -> dict[str, Any]:
        """The rule as plain data; tolerances resolved at ``targets`` when given."""
        out: dict[str, Any] = {
            "rule": "readbacks within tolerance for hold s of rig time; with balance_stability,"
            " then a hold-s window with no bridge drifting more than it",
            "hold": self.hold,
            "timeout": self.timeout,
            "balance_stability": self.balance_stability,
        }
        if targets is None:
            out["tolerance"] = dict(self.tolerance)
            out["qbar_relative"] = self.qbar_relative
        else:
            out["tolerance"] = {k: self.tolerance_of(k, v) for k, v in targets.items()}
        return out

    def window_problem(
        self, window: Mapping[str, np.ndarray], targets: Mapping[str, float]
    ) -> str | None:
        """Why a window of samples (arrays by channel, ``time`` in s) is not settled, or None."""
        for name, target in targets.items():
            if name in window:
                dev = float(np.nanmax(np.abs(np.asarray(window[name], float) - target)))
                tol = self.tolerance_of(name, target)
                if not dev <= tol:
                    return f"{name} off by {dev:.4g} (tolerance {tol:.4g})"
        t = np.asarray(window.get("time", ()), dtype=float)
        if self.balance_stability > 0 and t.size >= 3:
            t = t - t.mean()
            span = float(t.max() - t.min())
            for b in BRIDGES:
                if b in window and span > 0:
                    y = np.asarray(window[b], dtype=float)
                    drift = abs(float(t @ (y - y.mean()) / (t @ t))) * span
                    if drift > self.balance_stability:
                        return (
                            f"{b} drifts by {drift:.3g} mV/V over the hold"
                            f" (stability {self.balance_stability:g})"
                        )
        return None


#: Sample rate of the balance-stability window, Hz (at least 8 samples per hold).
STABILITY_RATE = 50.0


class SettleDevice(Protocol):
    """What :class:`SettleStatus` polls: every rig driver (:class:`BaseRig`) and the
    calibration stand (:class:`tunnelsid.rig.stand.SimStand`)."""

    settle_rule: SettleRule
    poll_interval: float
    #: units of the setpoint channels, for the message of a status that did not settle
    setpoint_units: Mapping[str, str]

    def _now(self) -> float: ...
    def _sleep(self, dt: float) -> None: ...
    def _read_readbacks(self) -> dict[str, float]: ...
    def _plc_status_from(self, values: Mapping[str, float]) -> dict[str, Any]: ...
    def _record(self, duration: float, rate: float) -> dict[str, np.ndarray]: ...
    def _fault(self, message: str) -> None: ...


class SettleStatus:
    """The Status of ``set`` and ``safe``: done when ``rule`` (the device's
    :class:`SettleRule` when the status was made) holds at the targets. ``wait(timeout)``:
    timeout in device-clock seconds (default the rule's); raises RigFault naming what did
    not settle. ``describe()``: the rule, with the tolerances at these targets."""

    def __init__(
        self, rig: SettleDevice, targets: Mapping[str, float], rule: SettleRule | None = None
    ) -> None:
        self.rig = rig
        self.targets = dict(targets)
        self.rule = rule if rule is not None else rig.settle_rule
        self.done = False

    def tolerance(self, name: str) -> float:
        return self.rule.tolerance_of(name, self.targets[name])

    def describe(self) -> dict[str, Any]:
        return self.rule.describe(self.targets)

    def wait(self, timeout: float | None = None) -> None:
        if self.done:
            return
        rig = self.rig
        timeout = self.rule.timeout if timeout is None else float(timeout)
        hold = self.rule.hold
        t0 = rig._now()
        since: float | None = None
        first = None
        values: dict[str, float] = {}
        problem = None
        while True:
            values = rig._read_readbacks()
            now = values.get("time", rig._now())
            if first is None:
                first = dict(values)
            plc = rig._plc_status_from(values)
            if plc.get("flow_fault") and self.targets.get("qbar", 0) > 0:
                rig._fault(
                    "loss of dynamic pressure: the tunnel reports a fan trip; qbar "
                    f"{values.get('qbar', float('nan')):.1f} Pa, "
                    f"commanded {self.targets['qbar']:g} Pa"
                )
            ok = all(abs(values[k] - v) <= self.tolerance(k) for k, v in self.targets.items())
            if ok:
                since = now if since is None else since
                if now - since >= hold:
                    problem = self._stability_problem()
                    if problem is None:
                        self.done = True
                        return
                    since = None
                    now = rig._now()
            else:
                since = None
            if since is None and now - t0 > timeout:  # (in tolerance: let the hold finish)
                break
            rig._sleep(rig.poll_interval)
        bad = []
        for k, v in self.targets.items():
            if not abs(values[k] - v) <= self.tolerance(k):  # a NaN readback is off too
                moved = abs(values[k] - first[k]) if first else 0.0
                hint = ""
                if not math.isfinite(values[k]):
                    hint = " (the readback is not a number: a failed sensor?)"
                elif k != "qbar" and moved < self.tolerance(k):
                    hint = ", not moving (stuck actuator?)"
                elif k == "qbar":
                    hint = " (loss of dynamic pressure?)" if values[k] < 0.5 * v else ""
                unit = rig.setpoint_units.get(k, "")
                bad.append(f"{k} at {values[k]:.3f} {unit}, commanded {v:g} {unit}{hint}")
        if problem and not bad:
            bad.append(problem)
        rig._fault(f"did not settle within {timeout:g} s (rig clock): " + "; ".join(bad))

    def _stability_problem(self) -> str | None:
        """The balance-stability window of the rule (None when it is off or passes)."""
        rule = self.rule
        if rule.balance_stability <= 0 or rule.hold <= 0:
            return None
        rate = max(STABILITY_RATE, 8.0 / rule.hold)
        window = self.rig._record(rule.hold, rate)
        window.pop("_dropped", None)
        return rule.window_problem(window, self.targets)


class BaseRig:
    """The common half of every driver (the Rig protocol of ``tunnelsid.rig.protocol``).

    ``events``: what happened (warnings, trips, faults, safe sequences), each a dict with
    ``time`` (rig clock), ``utc``, ``kind``, ``message`` and data; ``on_event(callback)`` adds a
    listener called with each new event.
    """

    #: rig-clock seconds between readback polls while settling
    poll_interval = 0.01
    #: units of the setpoint channels
    setpoint_units: Mapping[str, str] = {name: SAMPLE_UNITS[name] for name in SETPOINTS}

    def __init__(self, config: RigConfig) -> None:
        self.config = config
        self.safety = Safety(config)
        #: the settle rule of every ``set`` and ``safe`` status (a campaign may change it)
        self.settle_rule = SettleRule.from_config(config)
        self.events: list[dict[str, Any]] = []
        self._listeners: list[Callable[[dict[str, Any]], None]] = []
        self.commanded: dict[str, float] = {}

    # ------------------------------------------------------------ driver interface
    def connect(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def _send(self, setpoints: Mapping[str, float]) -> None:
        raise NotImplementedError

    def _read(self) -> dict[str, float]:
        raise NotImplementedError

    def _now(self) -> float:
        raise NotImplementedError

    def _sleep(self, dt: float) -> None:
        raise NotImplementedError

    def _record(self, duration: float, rate: float) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def _plc_status(self) -> dict[str, Any]:
        return {}

    def _plc_status_from(self, values: Mapping[str, float]) -> dict[str, Any]:
        """The tunnel's status, from values just read when they hold it (saves a request)."""
        return self._plc_status()

    def _read_readbacks(self) -> dict[str, float]:
        """At least the setpoint channels' readbacks and ``time`` (settling polls this)."""
        return self._read()

    def _current_commands(self) -> dict[str, float]:
        return dict(self.commanded)

    # ------------------------------------------------------------ protocol
    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def describe(self) -> dict[str, ChannelInfo]:
        cfg = self.config
        out: dict[str, ChannelInfo] = {}
        for name in AXES:
            ax = cfg.axes[name]
            out[name] = ChannelInfo(name, "deg", "setpoint", ax.limits, ax.rate)
        out["qbar"] = ChannelInfo(
            "qbar", "Pa", "setpoint", tuple(cfg.flow["limits"]), cfg.flow["rate"]
        )
        for i, c in enumerate(COMPONENTS):
            cap = cfg.balance["capacity"][i]
            out[f"bridge_{c}"] = ChannelInfo(f"bridge_{c}", "mV/V", "measurement", (-cap, cap))
        out["T_balance"] = ChannelInfo("T_balance", "K", "measurement")
        out["T0"] = ChannelInfo("T0", "K", "measurement")
        out["p0"] = ChannelInfo("p0", "Pa", "measurement")
        out["sweep"] = ChannelInfo("sweep", "1", "status")
        return out

    def check(self, setpoints: Mapping[str, float]) -> None:
        """Envelope check of a setpoint without sending it (SafetyAbort when outside)."""
        sp = self.safety.validate(setpoints)
        self.safety.check(sp, self._current_commands())

    def set(self, setpoints: Mapping[str, float]):
        sp = self.safety.validate(setpoints)
        self.safety.check(sp, self._current_commands())
        self._send(sp)
        self.commanded.update(sp)
        return SettleStatus(self, sp)

    def read(self) -> dict[str, float]:
        return self._read()

    def acquire(self, duration: float, rate: float) -> xr.Dataset:
        if not (isinstance(duration, int | float) and np.isfinite(duration) and duration > 0):
            raise BadInput(f"acquire: duration {duration!r} must be a positive number of seconds")
        if not (isinstance(rate, int | float) and np.isfinite(rate) and rate > 0):
            raise BadInput(f"acquire: rate {rate!r} must be a positive number of Hz")
        data = self._record(float(duration), float(rate))
        self._watch_samples(data)
        attrs = {
            "rate": float(rate),
            "duration": float(duration),
            "rig": self.config.source,
            "dropped": int(data.pop("_dropped", 0)) if "_dropped" in data else 0,
            **{f"{k}_set": v for k, v in self.commanded.items()},
        }
        return samples_to_dataset(data, attrs)

    def _watch_loads(self, data: Mapping[str, np.ndarray]) -> None:
        """The safety layer's verdict on the balance loads of acquired samples: a warning
        event, or a trip (SafetyAbort) past the abort limit."""
        level, message, info = self.safety.assess(data)
        if level == "warn":
            self._event("warn", message, loads_pct=info)
        elif level == "abort":
            self.trip(message, loads_pct=info)

    def _watch_samples(self, data: Mapping[str, np.ndarray]) -> None:
        """Bad readings are a RigFault; then :meth:`_watch_loads`, then the flow: a fan trip
        or a qbar loss is a RigFault."""
        if message := bad_readings(data, self.config, "the rig"):
            self._fault(message)
        self._watch_loads(data)
        q_cmd = self.commanded.get("qbar", 0.0)
        if q_cmd > 0 and len(data.get("qbar", ())) and self._plc_status().get("flow_fault"):
            self._fault(
                f"loss of dynamic pressure during acquisition: the tunnel reports a fan trip; "
                f"qbar {float(np.nanmean(data['qbar'])):.1f} Pa, commanded {q_cmd:g} Pa"
            )
        if q_cmd > 0 and np.any(np.isfinite(data.get("qbar", ()))):
            low = float(np.nanmin(data["qbar"]))
            if low < self.config.flow["loss_threshold"] * q_cmd:
                self._fault(
                    f"loss of dynamic pressure during acquisition: qbar fell to {low:.1f} Pa, "
                    f"commanded {q_cmd:g} Pa"
                )

    def safe(self):
        """The safe sequence: stop motion, drive to the safe attitude, ramp qbar down."""
        cfg = self.config
        self._event("safe", "safe sequence: stop, safe attitude, qbar down")
        try:
            self._stop()
            attitude = {a: cfg.axes[a].safe for a in AXES}
            self._send(attitude)
            self.commanded.update(attitude)
            self._send({"qbar": 0.0})
            self.commanded["qbar"] = 0.0
        except RigFault as exc:
            self._event("fault", f"safe sequence incomplete: {exc}")
            raise
        return SettleStatus(self, {**attitude, "qbar": 0.0})

    def _stop(self) -> None:
        values = self._read()
        self._send({a: values[a] for a in AXES})

    def trip(self, message: str, **data: Any) -> None:
        """A safety trip: record it, run the safe sequence, raise SafetyAbort."""
        self._event("trip", message, **data)
        try:
            self.safe().wait()
        except RigFault as exc:
            raise SafetyAbort(f"{message}; safe sequence failed: {exc}") from None
        raise SafetyAbort(f"{message}; safe sequence run")

    def health(self) -> Health:
        plc = self._plc_status()
        faults = [f"{k}: {v}" for k, v in plc.get("fault_text", {}).items()]
        state = "moving" if plc.get("moving") else "idle"
        return Health(ok=not faults, state=state, faults=faults)

    def on_event(self, callback: Callable[[dict[str, Any]], None]) -> None:
        self._listeners.append(callback)

    def _event(
        self, kind: str, message: str, *, at: float | None = None, **data: Any
    ) -> dict[str, Any]:
        """Record an event at rig time ``at`` (default: ask the rig; NaN if it cannot say)."""
        now = at
        if now is None:
            try:
                now = self._now()
            except Exception:  # noqa: BLE001 - an event must be recorded even with a dead link
                now = float("nan")
        ev = {
            "time": now,
            "utc": datetime.now(UTC).isoformat(timespec="milliseconds"),
            "kind": kind,
            "message": message,
            **data,
        }
        self.events.append(ev)
        for cb in list(self._listeners):
            try:
                cb(ev)
            except Exception:  # noqa: BLE001 - a listener that cannot record (a full disk)
                pass  # must not stop the rig: the event stays in ``events``, the sequence goes on
        return ev

    def _fault(self, message: str) -> None:
        self._event("fault", message)
        raise RigFault(message)


__all__ = [
    "BaseRig",
    "DoneStatus",
    "SettleRule",
    "SettleStatus",
    "SETPOINTS",
    "bad_readings",
    "channel_noise",
    "reading_problem",
    "samples_to_dataset",
    "trajectory_arrays",
]
