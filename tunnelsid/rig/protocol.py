"""The rig protocol: what the campaign needs from any tunnel, real or simulated.

Modelled on ophyd: a device is read, described and set; ``set`` returns a status to wait on.
Drivers (Modbus, serial, in-process simulator) implement it; the campaign knows nothing else.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import xarray as xr


@dataclass(frozen=True)
class ChannelInfo:
    """One channel as the rig describes it.

    kind: "setpoint" (commanded, with a readback of the same name), "readback" or
    "measurement" (balance bridges, temperatures, pressures), "status" (bits).
    limits: the envelope (lo, hi) in ``units`` for setpoints, the capacity for measurements.
    rate_limit: the largest commanded rate, units/s, for setpoints.
    """

    name: str
    units: str
    kind: str
    limits: tuple[float, float] | None = None
    rate_limit: float | None = None


@dataclass
class Health:
    """Rig health: ``ok`` False when any fault is active; ``faults`` name them in words."""

    ok: bool
    state: str
    faults: list[str] = field(default_factory=list)


@runtime_checkable
class Status(Protocol):
    """Completion of a ``set`` or ``safe``: ``wait`` returns when done or raises RigFault."""

    @property
    def done(self) -> bool: ...

    def wait(self, timeout: float | None = None) -> None: ...


@runtime_checkable
class Rig(Protocol):
    """A tunnel rig. Angles in deg, qbar in Pa, bridge outputs in mV/V, time in s."""

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def describe(self) -> Mapping[str, ChannelInfo]: ...

    def set(self, setpoints: Mapping[str, float]) -> Status: ...

    def read(self) -> dict[str, float]: ...

    def acquire(self, duration: float, rate: float) -> xr.Dataset:
        """Samples over ``duration`` s at ``rate`` Hz: dimension ``sample``, coordinate
        ``time`` (s, rig monotonic clock), one variable per readback/measurement channel."""
        ...

    def safe(self) -> Status: ...

    def health(self) -> Health: ...
