"""The simulated tunnel in-process (``transport.kind = "simulated"``): no sockets, the same
safety layer and settling logic as the network drivers."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import xarray as xr

from ..errors import BadInput, RigFault
from .base import BaseRig, samples_to_dataset, trajectory_arrays
from .config import RigConfig
from .sim import FAULTS, SimTunnel


class SimRig(BaseRig):
    """A Rig on an in-process ``SimTunnel`` (``rig.tunnel`` for fault injection)."""

    def __init__(self, config: RigConfig, *, truth: Any = None, tunnel: SimTunnel | None = None):
        super().__init__(config)
        self.tunnel = tunnel if tunnel is not None else SimTunnel(config, truth=truth)
        self._open = False

    def connect(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    def _check_open(self) -> None:
        if not self._open:
            raise RigFault("simulated rig is closed (call connect())")

    def _send(self, setpoints: Mapping[str, float]) -> None:
        self._check_open()
        self.tunnel.command(setpoints)

    def _read(self) -> dict[str, float]:
        self._check_open()
        return self.tunnel.read_now()

    def _read_readbacks(self) -> dict[str, float]:
        self._check_open()
        return self.tunnel.read_readbacks()

    def _now(self) -> float:
        return self.tunnel.now()

    def _sleep(self, dt: float) -> None:
        self.tunnel.sleep(dt)

    def _stop(self) -> None:
        self.tunnel.stop()

    def _current_commands(self) -> dict[str, float]:
        return self.tunnel.commands

    def _record(self, duration: float, rate: float, dynamic: bool = False) -> dict[str, np.ndarray]:
        self._check_open()
        return self.tunnel.record(duration, rate, dynamic=dynamic)

    def _plc_status(self) -> dict[str, Any]:
        st = self.tunnel.status()
        st["fault_text"] = {
            k + "".join(f" {p}={v}" for p, v in params.items()): FAULTS[k]
            for k, params in st["faults"].items()
        }
        return st

    def inject(self, name: str, **params: Any) -> None:
        """Inject a fault into the simulated tunnel (see ``tunnelsid.rig.sim.FAULTS``)."""
        self.tunnel.inject(name, **params)

    def clear(self, name: str | None = None) -> None:
        self.tunnel.clear(name)

    def move(
        self, trajectory: xr.Dataset | Mapping[str, Any], rate: float | None = None
    ) -> xr.Dataset:
        """Dynamic mode: the sting follows ``alpha(time)`` (a Dataset with dimension ``time``
        and variable ``alpha`` in deg, time in s from the start) and the balance is sampled at
        ``rate`` Hz (default ``[dynamic] sample_rate``) over the trajectory. Returns samples
        with ``alpha_dot`` and ``q`` (deg/s) besides the usual channels."""
        self._check_open()
        t, a = trajectory_arrays(trajectory)
        rate = float(rate or self.config.dynamic["sample_rate"])
        if not rate > 0:
            raise BadInput(f"move: rate {rate!r} must be > 0 Hz")
        self.safety.check_trajectory(t, a, self._current_commands())
        # first bring alpha to the start of the trajectory and let it settle
        self.set({"alpha": float(a[0])}).wait()
        tun = self.tunnel
        duration = float(t[-1] - t[0])
        n = max(2, int(round(duration * rate)) + 1)
        with tun.lock:
            tun.command_trajectory(t - t[0], a)
            tun.start_recording(rate, n, sync=False)  # the first sample at the start
        tun.sleep((n - 1) / rate)
        while tun.recording:
            tun.sleep(0.5 / rate)
        data = tun.take_samples(dynamic=True)
        self.commanded["alpha"] = float(a[-1])
        self._watch_samples(data)
        attrs = {
            "rate": rate,
            "rig": self.config.source,
            "mode": "dynamic",
            "l": self.config.dynamic["l"],
            **{k: v for k, v in getattr(trajectory, "attrs", {}).items() if np.isscalar(v)},
        }
        return samples_to_dataset(data, attrs)
