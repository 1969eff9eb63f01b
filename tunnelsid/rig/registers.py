"""The Modbus register map of the simulated tunnel, and the register codec.

The same map is used by ``tunnelsid rig serve`` and by the driver when a rig file gives no
``[[registers]]``; a rig file that gives them (``rigs/sim-modbus.toml``) must name at least the
channels the driver uses (setpoints, readbacks, ``time``, ``status``). Addresses are 0-based
(mbpoll's ``-r`` is 1-based: add one). float32/float64/uint32 span 2/4/2 registers in the rig
file's word order (``big``: high word first).

Holding registers (commands)::

    0 alpha  2 beta  4 de  6 da  8 dr  10 qbar      float32 setpoints (deg, Pa)
    20 command       uint16: 1 stop, 2 safe, 3 start acquisition, 4 start trajectory
                     (+ acquisition), 5 stop acquisition; executed on write, then reads 0
    22 acq_rate      float32 Hz
    24 acq_count     uint32 samples (0: continuous until stopped)
    26 acq_layout    uint16: 0 dynamic (16 channels, with alpha_dot), 1 bridges only (6),
                     2 static (15 channels)
    28 win_start     uint32: sequence number of the first sample of the sample window
    30 traj_dt       float32 s between trajectory points
    32 traj_n        uint32 points
    1000..           float32 alpha(t) trajectory points (up to 8000)

Input registers (readbacks)::

    0 alpha .. 10 qbar (float32), 12 T_balance, 14 T0, 16 p0 (float32), 18 time (float64),
    22 sweep (int16), 23 status (uint16 bits: 0 moving, 1 flow fault, 2 actuator fault,
    3 recording, 4 trajectory), 24 cmd_ack (uint16, counts executed commands),
    26..37 bridge_NF..bridge_YM (float32, latest sample),
    40 acq_first (uint32), 42 acq_done (uint32), 44 buf_oldest (uint32), 46 buf_next (uint32),
    48 acq_t0 (float64), 52 acq_rate (float32), 54 acq_layout (uint16)
    1000..           the sample window: sample ``win_start + k`` at 1000 + k * stride
                     (stride 32, 12 or 30 by layout), float32 channels in LAYOUTS order

Coils: 0 safe (write 1: the safe sequence). Discrete inputs: 0 moving, 1 flow_fault,
2 actuator_fault.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence

import numpy as np

from ..balance import BRIDGES
from .config import AXES, REGISTER_TYPES, Register

SETPOINT_CHANNELS = (*AXES, "qbar")
LAYOUTS = {
    0: (*SETPOINT_CHANNELS, *BRIDGES, "T_balance", "T0", "p0", "alpha_dot"),  # dynamic
    1: BRIDGES,  # fast balance samples
    2: (*SETPOINT_CHANNELS, *BRIDGES, "T_balance", "T0", "p0"),  # static: 4 samples a read
}
WINDOW_BASE = 1000
WINDOW_END = 65000
TRAJ_BASE = 1000
TRAJ_MAX = 8000

COMMANDS = {"stop": 1, "safe": 2, "acquire": 3, "trajectory": 4, "stop_acquisition": 5}
STATUS_BITS = {"moving": 0, "flow_fault": 1, "actuator_fault": 2, "recording": 3, "trajectory": 4}


def stride(layout: int) -> int:
    return 2 * len(LAYOUTS[layout])


def window_size(layout: int) -> int:
    return (WINDOW_END - WINDOW_BASE) // stride(layout)


def _r(name, table, address, type="float32", units=""):
    return Register(name=name, table=table, address=address, type=type, units=units)


DEFAULT_MAP: tuple[Register, ...] = (
    *(
        _r(n, "holding", 2 * i, units="Pa" if n == "qbar" else "deg")
        for i, n in enumerate(SETPOINT_CHANNELS)
    ),
    _r("command", "holding", 20, "uint16"),
    _r("acq_rate", "holding", 22, "float32", "Hz"),
    _r("acq_count", "holding", 24, "uint32"),
    _r("acq_layout", "holding", 26, "uint16"),
    _r("win_start", "holding", 28, "uint32"),
    _r("traj_dt", "holding", 30, "float32", "s"),
    _r("traj_n", "holding", 32, "uint32"),
    *(
        _r(n, "input", 2 * i, units="Pa" if n == "qbar" else "deg")
        for i, n in enumerate(SETPOINT_CHANNELS)
    ),
    _r("T_balance", "input", 12, units="K"),
    _r("T0", "input", 14, units="K"),
    _r("p0", "input", 16, units="Pa"),
    _r("time", "input", 18, "float64", "s"),
    _r("sweep", "input", 22, "int16"),
    _r("status", "input", 23, "uint16"),
    _r("cmd_ack", "input", 24, "uint16"),
    *(_r(n, "input", 26 + 2 * i, units="mV/V") for i, n in enumerate(BRIDGES)),
    _r("acq_first", "input", 40, "uint32"),
    _r("acq_done", "input", 42, "uint32"),
    _r("buf_oldest", "input", 44, "uint32"),
    _r("buf_next", "input", 46, "uint32"),
    _r("acq_t0", "input", 48, "float64", "s"),
    _r("acq_rate", "input", 52, "float32", "Hz"),
    _r("acq_layout", "input", 54, "uint16"),
    _r("safe", "coil", 0, "bit"),
    _r("moving", "discrete", 0, "bit"),
    _r("flow_fault", "discrete", 1, "bit"),
    _r("actuator_fault", "discrete", 2, "bit"),
)

_FMT = {"float32": "f", "float64": "d", "int16": "h", "uint16": "H", "uint32": "I"}


def encode(value: float, reg: Register, word_order: str = "big") -> list[int]:
    """Engineering value -> registers (raw = (value - offset) / scale)."""
    raw = (float(value) - reg.offset) / reg.scale
    if reg.type == "bit":
        return [1 if raw else 0]
    fmt = _FMT[reg.type]
    if fmt in "hHI":
        raw = int(round(raw))
        lo, hi = {"h": (-32768, 32767), "H": (0, 65535), "I": (0, 2**32 - 1)}[fmt]
        if not lo <= raw <= hi:
            raise ValueError(f"{reg.name} = {value!r} does not fit {reg.type}")
    words = list(struct.unpack(f">{REGISTER_TYPES[reg.type]}H", struct.pack(f">{fmt}", raw)))
    if word_order == "little":
        words.reverse()
    return words


def decode(words: Sequence[int], reg: Register, word_order: str = "big") -> float:
    """Registers -> engineering value."""
    if reg.type == "bit":
        raw = float(bool(words[0]))
    else:
        w = list(words[: REGISTER_TYPES[reg.type]])
        if word_order == "little":
            w.reverse()
        raw = struct.unpack(f">{_FMT[reg.type]}", struct.pack(f">{len(w)}H", *w))[0]
    return float(raw) * reg.scale + reg.offset


def float32_block_to_words(values: np.ndarray, word_order: str = "big") -> np.ndarray:
    """(n, k) float array -> (n, 2k) uint16 words."""
    w = np.ascontiguousarray(values, dtype=">f4").view(">u2").reshape(len(values), -1)
    if word_order == "little":
        w = w.reshape(len(values), -1, 2)[:, :, ::-1].reshape(len(values), -1)
    return w.astype(np.uint16)


def words_to_float32_block(words: Iterable[int], k: int, word_order: str = "big") -> np.ndarray:
    """Flat registers of n samples x k float32 channels -> (n, k) float64 array."""
    w = np.asarray(list(words) if not isinstance(words, np.ndarray) else words, dtype=np.uint16)
    w = w.reshape(-1, k, 2)
    if word_order == "little":
        w = w[:, :, ::-1]
    return np.ascontiguousarray(w.astype(">u2")).view(">f4").reshape(-1, k).astype(float)


def by_name(registers: Iterable[Register], table: str) -> dict[str, Register]:
    return {r.name: r for r in registers if r.table == table}


def blocks(
    regs: Sequence[Register], max_count: int = 120, max_gap: int = 8
) -> list[tuple[int, int, list[Register]]]:
    """Group registers of one table into read blocks (start, count, members)."""
    out: list[tuple[int, int, list[Register]]] = []
    for r in sorted(regs, key=lambda r: r.address):
        end = r.address + r.width
        if (
            out
            and r.address - (out[-1][0] + out[-1][1]) <= max_gap
            and end - out[-1][0] <= max_count
        ):
            start, _, members = out[-1]
            out[-1] = (start, max(out[-1][1], end - start), [*members, r])
        else:
            out.append((r.address, r.width, [r]))
    return out
