"""The rig stage: rig files, the simulated tunnel, drivers, servers and the safety layer.

    from tunnelsid.rig import open_rig
    with open_rig("rigs/sim.toml") as rig:          # transport "simulated": in-process
        rig.set({"alpha": 4.0, "qbar": 1200.0}).wait()
        samples = rig.acquire(1.0, 500.0)          # xarray Dataset, dimension "sample"

``open_rig(config_or_path, **overrides)``: overrides replace transport keys (host, port,
device_id, timeout, retries, ...), sim keys (speed, seed), ``truth`` (a table or a callable),
``faults``. Network transports: ``modbus-tcp``, ``modbus-rtu`` (``tunnelsid.rig.modbus``),
``serial-line`` (``tunnelsid.rig.serial_line``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from ..errors import BadInput
from .config import RigConfig, default_rig_path, load_rig_file, rig_config_from_dict
from .protocol import ChannelInfo, Health, Rig, Status

__all__ = [
    "ChannelInfo",
    "Health",
    "Rig",
    "RigConfig",
    "Status",
    "default_rig_path",
    "load_rig_file",
    "open_rig",
    "rig_config_from_dict",
    "serve_in_background",
]


def open_rig(
    config_or_path: RigConfig | str | os.PathLike | Mapping[str, Any] | None = None,
    **overrides: Any,
):
    """A connected rig for a rig file (default: the package's ``rigs/sim.toml``)."""
    if config_or_path is None:
        config_or_path = default_rig_path("sim.toml")
    cfg = load_rig_file(config_or_path)
    truth = overrides.pop("truth", None)
    if truth is not None and not callable(truth):
        overrides["truth"] = truth
        truth = None
    cfg = cfg.with_overrides(**overrides) if overrides else cfg
    kind = cfg.kind
    if kind == "simulated":
        from .inproc import SimRig

        rig = SimRig(cfg, truth=truth)
    elif kind in ("modbus-tcp", "modbus-rtu"):
        from .modbus import ModbusRig

        rig = ModbusRig(cfg)
    elif kind == "serial-line":
        from .serial_line import SerialRig

        rig = SerialRig(cfg)
    else:  # pragma: no cover - validated in config
        raise BadInput(f"{cfg.source}: transport.kind {kind!r} not supported")
    rig.connect()
    return rig


def serve_in_background(rig_file_or_config: Any = None, port: int = 0, **options: Any):
    """Serve the simulated tunnel over Modbus TCP on 127.0.0.1 in a background thread.
    See ``tunnelsid.rig.server.serve_in_background``."""
    from .server import serve_in_background as _serve

    return _serve(rig_file_or_config, port=port, **options)
