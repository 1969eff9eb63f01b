"""The rig protocol: what the campaign needs from any tunnel, real or simulated.

Modelled on ophyd: a device is read, described and set; ``set`` returns a status to wait on.
Drivers (Modbus, serial, in-process simulator) implement it; the campaign knows nothing else.

Besides the protocol, the rigs of ``tunnelsid.rig`` (``open_rig``) have:

- ``check(setpoints)``: the envelope check alone (SafetyAbort when outside), and
  ``safety.violations(state) -> list[str]`` for checking a whole matrix before a campaign;
- ``events`` (list of dicts: ``time``, ``utc``, ``kind`` = warn | trip | fault | safe,
  ``message``, data) and ``on_event(callback)``;
- ``move(trajectory, rate=None) -> xr.Dataset`` (``DynamicRig``): the dynamic mode;
- ``settle_rule`` (``base.SettleRule``): when a ``set`` counts as settled; a campaign may
  replace it with ``settle_rule.changed(...)`` for its run;
- ``config`` (the ``RigConfig``); the in-process simulator also ``tunnel`` and
  ``inject(name, **params)`` / ``clear(name=None)`` for faults.

Errors: ``BadInput`` for a malformed request, ``SafetyAbort`` for a setpoint outside the
envelope (nothing was sent) or a trip (the safe sequence has run), ``RigFault`` for a link or
tunnel fault.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import xarray as xr

from ..balance import COMPONENTS

#: Channels of one sample (the acquire Dataset variables), with units; the dynamic mode adds
#: ``DYNAMIC_EXTRA_UNITS``.
SAMPLE_UNITS = {
    "alpha": "deg",
    "beta": "deg",
    "de": "deg",
    "da": "deg",
    "dr": "deg",
    "qbar": "Pa",
    **{f"bridge_{c}": "mV/V" for c in COMPONENTS},
    "T_balance": "K",
    "T0": "K",
    "p0": "Pa",
    "sweep": "1",
}
DYNAMIC_EXTRA_UNITS = {"alpha_dot": "deg/s", "q": "deg/s"}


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
    """Completion of a ``set`` or ``safe``: ``wait`` returns when done or raises RigFault.

    ``timeout`` is in seconds of the rig clock (sim time for the simulator; default the
    settle rule's). The rigs of ``tunnelsid.rig`` return a ``base.SettleStatus``: the one
    settle rule (``rig.settle_rule``), with ``describe()`` giving it."""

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


@runtime_checkable
class DynamicRig(Rig, Protocol):
    """A rig with a dynamic mode: the sting follows ``alpha(time)`` (a Dataset with dimension
    ``time``, variable ``alpha`` in deg) and samples come back at ``rate`` Hz with ``alpha_dot``
    and ``q`` (deg/s) besides the usual channels."""

    def move(self, trajectory: xr.Dataset, rate: float | None = None) -> xr.Dataset: ...
