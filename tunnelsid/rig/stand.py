"""The balance calibration stand: known loads applied to the balance, bridges read back.

A device of the rig protocol (``connect, close, describe, set -> status, read, acquire,
safe, health``) whose setpoints are the six balance loads ``NF, AF, SF, RM, PM, YM`` (N, N*m)
instead of attitudes and dynamic pressure. ``SimStand`` is the simulated tunnel's balance on
its stand: the rig file's own ``C1``/``C2``, zeros, zero drift and bridge noise, with the
applied loads known to the load cells' accuracy (``load_noise_pct`` of capacity, 1 sigma).

Loads beyond ``max_pct`` of a component's capacity are refused before anything is applied
(SafetyAbort); ``safe()`` removes every load.

A loading settles by the rig's one rule (:class:`tunnelsid.rig.base.SettleRule`, run by
:class:`tunnelsid.rig.base.SettleStatus`): ``stand.settle_rule`` has the load cells'
tolerance (:data:`LOAD_TOLERANCE_SIGMAS` standard deviations of their noise), the
schedule's ``hold`` and the rig file's ``[support] settle_timeout`` and
``balance_stability``; ``set(...).describe()`` states it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import xarray as xr

from ..balance import BRIDGES, COMPONENTS
from ..errors import BadInput, RigFault, SafetyAbort
from .base import (
    BaseRig,
    DoneStatus,
    SettleRule,
    SettleStatus,
    bad_readings,
    samples_to_dataset,
)
from .config import RigConfig, load_rig_file
from .protocol import ChannelInfo, Health
from .sim import SimTunnel

#: A load cell reading counts as on its loading within this many standard deviations of
#: the cells' noise (6: a reading outside it once in ~5e8 by chance, i.e. the loading moved).
LOAD_TOLERANCE_SIGMAS = 6.0


class SimStand:
    """The simulated balance on its calibration stand (in-process).

    ``hold`` (s): time a loading is held before it is read (the settle rule's hold);
    ``load_noise_pct``: 1-sigma error of the applied loads' load cells, % of capacity;
    ``max_pct``: the largest load a component may be given, % of capacity.
    """

    #: stand-clock seconds between load-cell polls while settling (as a rig's)
    poll_interval = BaseRig.poll_interval
    #: units of the six loads (the setpoints)
    setpoint_units: Mapping[str, str] = {
        c: "N" if i < 3 else "N*m" for i, c in enumerate(COMPONENTS)
    }

    def __init__(
        self,
        config: RigConfig | Mapping[str, Any] | str,
        *,
        seed: int | None = None,
        hold: float = 2.0,
        load_noise_pct: float = 0.002,
        max_pct: float = 100.0,
    ) -> None:
        self.config = load_rig_file(config)
        if not (hold >= 0 and load_noise_pct >= 0 and max_pct > 0):
            raise BadInput(
                f"stand: hold {hold!r} s, load_noise_pct {load_noise_pct!r}, "
                f"max_pct {max_pct!r}: expected hold >= 0, noise >= 0, max_pct > 0"
            )
        self.tunnel = SimTunnel(self.config, seed=seed, speed=0.0)
        self.capacity = self.tunnel.capacity
        self.load_noise = float(load_noise_pct) / 100.0 * self.capacity
        rig_rule = SettleRule.from_config(self.config)
        #: the settle rule of every ``set`` (the rig's rule over the six loads)
        self.settle_rule = SettleRule(
            tolerance={
                c: LOAD_TOLERANCE_SIGMAS * float(s)
                for c, s in zip(COMPONENTS, self.load_noise, strict=True)
            },
            qbar_relative=0.0,
            hold=float(hold),
            timeout=rig_rule.timeout,
            balance_stability=rig_rule.balance_stability,
        )
        self.max_pct = float(max_pct)
        self.applied = np.zeros(6)
        self._open = False

    # ---------------------------------------------------------------- protocol
    def connect(self) -> None:
        self._open = True
        self.tunnel.stand_loads = self.applied.copy()

    def close(self) -> None:
        self._open = False

    def __enter__(self) -> SimStand:
        self.connect()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def describe(self) -> dict[str, ChannelInfo]:
        lim = self.max_pct / 100.0 * self.capacity
        out = {
            c: ChannelInfo(c, self.setpoint_units[c], "setpoint", (-lim[i], lim[i]))
            for i, c in enumerate(COMPONENTS)
        }
        for i, name in enumerate(BRIDGES):
            cap = float(self.capacity[i])
            out[name] = ChannelInfo(name, "mV/V", "measurement", (-cap, cap))
        out["T_balance"] = ChannelInfo("T_balance", "K", "measurement")
        return out

    def _check_open(self) -> None:
        if not self._open:
            raise RigFault("calibration stand is closed (call connect())")

    def loads(self, setpoints: Mapping[str, Any]) -> np.ndarray:
        """The six loads of a loading (components not named stay at 0), validated."""
        if not isinstance(setpoints, Mapping):
            raise BadInput(f"loading {setpoints!r}: expected a mapping component -> load")
        F = np.zeros(6)
        for name, value in setpoints.items():
            if name not in COMPONENTS:
                raise BadInput(f"loading {name!r}: not a balance component {COMPONENTS}")
            try:
                F[COMPONENTS.index(name)] = float(value)
            except (TypeError, ValueError):
                raise BadInput(f"loading {name} = {value!r}: not a number") from None
        if not np.all(np.isfinite(F)):
            raise BadInput(f"loading {dict(setpoints)!r}: not finite")
        pct = np.abs(F) / self.capacity * 100.0
        over = [
            f"{c} = {f:g} ({p:.0f}% of capacity)"
            for c, f, p in zip(COMPONENTS, F, pct, strict=True)
            if p > self.max_pct + 1e-9
        ]
        if over:
            raise SafetyAbort(
                f"loading refused, beyond {self.max_pct:g}% of capacity (nothing applied): "
                + "; ".join(over)
            )
        return F

    def set(self, setpoints: Mapping[str, Any]) -> SettleStatus:
        """Apply a loading; the status settles by ``settle_rule`` at the six loads."""
        F = self.loads(setpoints)
        self._check_open()
        self.applied = F
        self.tunnel.stand_loads = F.copy()
        return SettleStatus(self, dict(zip(COMPONENTS, F.tolist(), strict=True)))

    def _cells(self, n: int) -> np.ndarray:
        """``n`` readings of the six load cells, (n, 6) N or N*m."""
        return self.applied + self.tunnel.rng.standard_normal((n, 6)) * self.load_noise

    def _measured(self, data: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        cells = self._cells(len(data["time"]))
        out = {"time": data["time"], **{b: data[b] for b in BRIDGES}}
        out["T_balance"] = data["T_balance"]
        out.update({c: cells[:, i] for i, c in enumerate(COMPONENTS)})
        return out

    def read(self) -> dict[str, float]:
        self._check_open()
        row = self._measured({k: np.atleast_1d(v) for k, v in self.tunnel.read_now().items()})
        return {k: float(v[0]) for k, v in row.items()}

    def acquire(self, duration: float, rate: float) -> xr.Dataset:
        self._check_open()
        if not (duration > 0 and rate > 0):
            raise BadInput(f"acquire: duration {duration!r} s and rate {rate!r} Hz must be > 0")
        data = self._measured(self.tunnel.record(duration, rate))
        # as on every acquisition: a failed or frozen conditioner
        if message := bad_readings(data, self.config, "the calibration stand"):
            raise RigFault(message)
        ds = samples_to_dataset(data, {"rate": float(rate), "source": "calibration stand"})
        for c in COMPONENTS:
            ds[c].attrs.update(units=self.setpoint_units[c], long_name=f"applied {c}")
        return ds

    def safe(self) -> DoneStatus:
        self.applied = np.zeros(6)
        self.tunnel.stand_loads = self.applied.copy()
        return DoneStatus()

    def health(self) -> Health:
        return Health(ok=True, state="loaded" if np.any(self.applied) else "unloaded")

    # ------------------------------------------- what SettleStatus polls (as a driver's)
    def _now(self) -> float:
        return self.tunnel.now()

    def _sleep(self, dt: float) -> None:
        self.tunnel.sleep(dt)

    def _read_readbacks(self) -> dict[str, float]:
        """The load cells, once, and the stand time."""
        cells = self._cells(1)[0]
        return {"time": self.tunnel.now(), **dict(zip(COMPONENTS, cells.tolist(), strict=True))}

    def _plc_status_from(self, values: Mapping[str, float]) -> dict[str, Any]:
        return {}  # no fan, no flow to lose

    def _record(self, duration: float, rate: float) -> dict[str, np.ndarray]:
        """Samples of the bridges and the load cells (the rule's stability window)."""
        return self._measured(self.tunnel.record(duration, rate))

    def _fault(self, message: str) -> None:
        raise RigFault(message)
