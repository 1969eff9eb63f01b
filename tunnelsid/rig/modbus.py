"""Modbus driver (pymodbus 3.x sync client): ``transport.kind = "modbus-tcp" | "modbus-rtu"``.

What a real link needs and this driver does:

- register map from the rig file (``tunnelsid.rig.registers`` when it gives none): float32,
  float64, int16, uint16, uint32, bits; word order; scale and offset;
- a timeout per request, ``retries`` more tries with a doubling ``backoff``; a failed link is
  recovered by ``close()`` then ``connect()`` (the sync client's ``connect()`` alone reports
  True on a dead socket);
- every setpoint write is verified by reading the holding registers back;
- no write is re-sent blindly after a reconnect: the holding registers are read first, and
  the write is repeated only when the value did not land;
- Modbus exception replies, a silent peer, a refused connection each raise ``RigFault`` with
  the address, the operation and what it likely means.
"""

from __future__ import annotations

import logging
import time as _time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import xarray as xr

from ..errors import BadInput, RigFault
from .base import BaseRig, samples_to_dataset, trajectory_arrays
from .config import AXES, RigConfig
from .registers import (
    COMMANDS,
    DEFAULT_MAP,
    LAYOUTS,
    SETPOINT_CHANNELS,
    STATUS_BITS,
    TRAJ_BASE,
    TRAJ_MAX,
    WINDOW_BASE,
    blocks,
    by_name,
    decode,
    encode,
    stride,
    window_size,
    words_to_float32_block,
)

# pymodbus logs every timeout with frame dumps; our RigFault says it once, clearly
logging.getLogger("pymodbus").addHandler(logging.NullHandler())

EXCEPTION_TEXT = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value (the tunnel refused it: outside its own limits?)",
    4: "server device failure",
    5: "acknowledge (busy with a long command)",
    6: "server device busy",
    8: "memory parity error",
    10: "gateway path unavailable",
    11: "gateway target failed to respond",
}


#: input registers that belong to the link (acquisition bookkeeping), not to the tunnel
_LINK_REGISTERS = {
    "status",
    "cmd_ack",
    "acq_first",
    "acq_done",
    "buf_oldest",
    "buf_next",
    "acq_t0",
    "acq_rate",
    "acq_layout",
}


class ModbusRig(BaseRig):
    """A rig over Modbus TCP or RTU (RTU over ``socket://host:port`` or a serial device)."""

    #: wall seconds between polls while waiting for the tunnel
    poll_wall = 0.004

    def __init__(self, config: RigConfig) -> None:
        super().__init__(config)
        t = config.transport
        self.kind = t["kind"]
        self.device_id = int(t["device_id"])
        self.word_order = t["word_order"]
        self.timeout = float(t["timeout"])
        self.retries = int(t["retries"])
        self.backoff = float(t["backoff"])
        regs = tuple(config.registers) or DEFAULT_MAP
        self.holding = by_name(regs, "holding")
        self.inputs = by_name(regs, "input")
        self.coils = by_name(regs, "coil")
        self.discretes = by_name(regs, "discrete")
        for need in (*SETPOINT_CHANNELS, "command"):
            if need not in self.holding:
                raise BadInput(f"{config.source}: registers: no holding register for {need!r}")
        for need in (*SETPOINT_CHANNELS, "time", "status"):
            if need not in self.inputs:
                raise BadInput(f"{config.source}: registers: no input register for {need!r}")
        self._read_blocks = blocks([r for r in self.inputs.values() if r.address < WINDOW_BASE])
        self.client = None
        self.stream = None
        if t.get("stream_port"):
            from .serial_line import BalanceStream

            self.stream = BalanceStream(t["stream_port"], t["stream_baudrate"], self.timeout)
        self.reconnects = 0
        self.requests = 0
        self.dropped = 0
        self._fc23 = True
        self._cmd_cache: dict[str, float] | None = None  # commands as last verified

    # ------------------------------------------------------------ link
    @property
    def where(self) -> str:
        t = self.config.transport
        if self.kind == "modbus-tcp":
            return f"{t['host']}:{t['port']}"
        return str(t["serial_port"])

    def _make_client(self):
        from pymodbus.client import ModbusSerialClient, ModbusTcpClient
        from pymodbus.framer import FramerType

        t = self.config.transport
        if self.kind == "modbus-tcp":
            return ModbusTcpClient(
                t["host"], port=int(t["port"]), timeout=self.timeout, retries=0, reconnect_delay=0
            )
        return ModbusSerialClient(
            t["serial_port"],
            framer=FramerType.RTU,
            baudrate=int(t["baudrate"]),
            parity=t["parity"],
            timeout=self.timeout,
            retries=0,
            reconnect_delay=0,
        )

    def connect(self) -> None:
        """Connect, with ``retries`` more tries and a doubling backoff."""
        delay = self.backoff
        for attempt in range(self.retries + 1):
            if self.client is None:
                self.client = self._make_client()
            if self.client.connect():
                if self.stream is not None and self.stream.serial is None:
                    self.stream.open()
                return
            self.client.close()
            self.client = None
            if attempt < self.retries:
                _time.sleep(delay)
                delay *= 2
        raise RigFault(
            f"cannot connect to the rig at {self.where} after {self.retries + 1} tries "
            "(nothing listening?)"
        )

    def close(self) -> None:
        if self.stream is not None:
            self.stream.close()
        if self.client is not None:
            self.client.close()
            self.client = None

    def _reconnect(self) -> bool:
        self.reconnects += 1
        self._cmd_cache = None  # read the state again before relying on it
        try:
            if self.client is not None:
                self.client.close()
            self.client = self._make_client()
            return bool(self.client.connect())
        except Exception:  # noqa: BLE001 - a failed reconnect is retried or reported
            return False

    def _call(self, what: str, fn: Callable[[Any], Any], allow: tuple[int, ...] = ()) -> Any:
        """One request with retries, backoff and reconnect; RigFault when it cannot be done.
        Exception replies with a code in ``allow`` are returned to the caller instead."""
        from pymodbus.exceptions import ModbusException
        from pymodbus.pdu import ExceptionResponse

        attempts = self.retries + 1
        delay = self.backoff
        last = ""
        for attempt in range(attempts):
            if self.client is None:
                self._reconnect()
            try:
                self.requests += 1
                resp = fn(self.client)
            except (ModbusException, OSError) as exc:
                last = " ".join(str(exc).split()) or type(exc).__name__
                if attempt + 1 < attempts:
                    _time.sleep(delay)
                    delay *= 2
                    self._reconnect()
                continue
            if isinstance(resp, ExceptionResponse) or (hasattr(resp, "isError") and resp.isError()):
                code = int(getattr(resp, "exception_code", 0))
                if code in allow:
                    return resp
                if code == 6 and attempt + 1 < attempts:  # busy: worth another try
                    _time.sleep(delay)
                    delay *= 2
                    continue
                self._link_fault(
                    f"Modbus exception {code} ({EXCEPTION_TEXT.get(code, 'unknown')}) from the rig "
                    f"at {self.where} on {what}"
                )
            return resp
        self._link_fault(
            f"no answer from the rig at {self.where} on {what} after {attempts} tries "
            f"(timeout {self.timeout:g} s each; silent peer or link down): {last}"
        )

    def _link_fault(self, message: str) -> None:
        """Record a link fault as an event (no request: the link is what failed) and raise."""
        self._event("fault", message, at=float("nan"))
        raise RigFault(message)

    # ------------------------------------------------------------ register access
    def _read_holding_words(self, address: int, count: int) -> list[int]:
        resp = self._call(
            f"reading holding registers {address}..{address + count - 1}",
            lambda c: c.read_holding_registers(address, count=count, device_id=self.device_id),
        )
        return list(resp.registers)

    def _read_input_words(self, address: int, count: int) -> list[int]:
        resp = self._call(
            f"reading input registers {address}..{address + count - 1}",
            lambda c: c.read_input_registers(address, count=count, device_id=self.device_id),
        )
        return list(resp.registers)

    def _write_words(
        self, address: int, words: Sequence[int], what: str, verify: bool = False
    ) -> list[int] | None:
        """Write holding registers; with ``verify`` read them back in the same transaction
        (function 23, read/write multiple registers; a separate read where the device does
        not support it) and return what they hold. After a link failure the registers are
        read first and the write repeated only when the value did not land (never blindly)."""
        from pymodbus.exceptions import ConnectionException, ModbusException

        words = [int(w) for w in words]
        n = len(words)

        def send(c):
            if verify and self._fc23:
                return c.readwrite_registers(
                    read_address=address,
                    read_count=n,
                    write_address=address,
                    values=words,
                    device_id=self.device_id,
                )
            return c.write_registers(address, words, device_id=self.device_id)

        def result(resp) -> list[int] | None:
            if not verify:
                return None
            if self._fc23:
                return list(resp.registers)
            return self._read_holding_words(address, n)

        try:
            if self.client is None:
                raise ConnectionException("not connected")
            self.requests += 1
            resp = send(self.client)
            if not resp.isError():
                return result(resp)
            if verify and self._fc23 and getattr(resp, "exception_code", 0) == 1:
                self._fc23 = False  # no function 23 on this device: write, then read back
                return self._write_words(address, words, what, verify)
        except (ModbusException, OSError):
            self._reconnect()
            current = self._read_holding_words(address, n)
            if current == words:
                return current if verify else None  # it landed before the link failed
        return result(self._call(what, send))

    def _write_values(self, values: Mapping[str, float], *, verify: bool = True) -> None:
        regs = [self.holding[n] for n in values]
        for start, count, members in blocks(regs, max_count=120, max_gap=0):
            words = [0] * count
            for r in members:
                words[r.address - start : r.address - start + r.width] = encode(
                    values[r.name], r, self.word_order
                )
            names = ", ".join(r.name for r in members)
            back = self._write_words(start, words, f"writing {names}", verify=verify)
            if verify and back != words:
                got = {
                    r.name: decode(back[r.address - start :], r, self.word_order) for r in members
                }
                raise RigFault(
                    f"setpoint readback mismatch at {self.where}: wrote {dict(values)}, "
                    f"holding registers hold {got}"
                )
            for r in members:
                if r.name in SETPOINT_CHANNELS and self._cmd_cache is not None:
                    self._cmd_cache[r.name] = decode(words[r.address - start :], r, self.word_order)

    def _command(self, name: str) -> None:
        """Write a command word and wait for the acknowledgement counter to move."""
        self._cmd_cache = None  # a command (stop, safe, trajectory) changes the setpoints
        ack0 = self._read_input_value("cmd_ack")
        self._write_values({"command": COMMANDS[name]}, verify=False)
        ack = self._read_input_value("cmd_ack")
        if ack == ack0:
            raise RigFault(f"the rig at {self.where} did not acknowledge command {name!r}")

    def _read_input_value(self, name: str) -> float:
        r = self.inputs[name]
        return decode(self._read_input_words(r.address, r.width), r, self.word_order)

    def _read_input_values(self, *names: str) -> list[float]:
        """Several input registers in as few requests as their addresses allow."""
        out: dict[str, float] = {}
        for start, count, members in blocks([self.inputs[n] for n in names]):
            words = self._read_input_words(start, count)
            for r in members:
                out[r.name] = decode(words[r.address - start :], r, self.word_order)
        return [out[n] for n in names]

    def _read(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for start, count, members in self._read_blocks:
            words = self._read_input_words(start, count)
            for r in members:
                out[r.name] = decode(words[r.address - start :], r, self.word_order)
        return out

    def read(self) -> dict[str, float]:
        """Latest values of the channels (the link's own counters and words left out)."""
        return {k: v for k, v in self._read().items() if k not in _LINK_REGISTERS}

    # ------------------------------------------------------------ BaseRig hooks
    def _send(self, setpoints: Mapping[str, float]) -> None:
        self._write_values(setpoints)

    def _now(self) -> float:
        return self._read_input_value("time")

    def _sleep(self, dt: float) -> None:
        _time.sleep(min(max(dt, 0.0), self.poll_wall))

    def _stop(self) -> None:
        self._command("stop")

    def _current_commands(self) -> dict[str, float]:
        if self._cmd_cache is not None:
            return dict(self._cmd_cache)
        out = {}
        for start, count, members in blocks([self.holding[n] for n in SETPOINT_CHANNELS]):
            words = self._read_holding_words(start, count)
            for r in members:
                out[r.name] = decode(words[r.address - start :], r, self.word_order)
        self._cmd_cache = dict(out)
        return out

    def _plc_status(self) -> dict[str, Any]:
        return self._status_bits(int(self._read_input_value("status")))

    def _plc_status_from(self, values: Mapping[str, float]) -> dict[str, Any]:
        if "status" in values:
            return self._status_bits(int(values["status"]))
        return self._plc_status()

    @staticmethod
    def _status_bits(status: int) -> dict[str, Any]:
        st: dict[str, Any] = {k: bool(status >> bit & 1) for k, bit in STATUS_BITS.items()}
        text = {}
        if st["flow_fault"]:
            text["flow"] = "the tunnel reports a fan trip (loss of dynamic pressure)"
        if st["actuator_fault"]:
            text["actuator"] = "the tunnel reports an actuator fault"
        st["fault_text"] = text
        return st

    def read_bits(self) -> dict[str, bool]:
        """The coils and discrete inputs of the register map (e.g. moving, flow_fault)."""
        out: dict[str, bool] = {}
        for table, regs in (("coil", self.coils), ("discrete", self.discretes)):
            for start, count, members in blocks(list(regs.values()), max_count=2000):
                if table == "coil":
                    fn = lambda c, s=start, n=count: c.read_coils(  # noqa: E731
                        s, count=n, device_id=self.device_id
                    )
                else:
                    fn = lambda c, s=start, n=count: c.read_discrete_inputs(  # noqa: E731
                        s, count=n, device_id=self.device_id
                    )
                bits = self._call(f"reading {table}s {start}..{start + count - 1}", fn).bits
                for r in members:
                    out[r.name] = bool(bits[r.address - start])
        return out

    def safe(self):
        """The safe sequence, by the tunnel's own ``safe`` coil when the map has one (else the
        command word): stop, safe attitude, qbar down."""
        self._event("safe", "safe sequence: stop, safe attitude, qbar down")
        if "safe" in self.coils:
            ack0 = self._read_input_value("cmd_ack")
            addr = self.coils["safe"].address
            self._call(
                f"writing coil {addr} (safe)",
                lambda c: c.write_coil(addr, True, device_id=self.device_id),
            )
            self._cmd_cache = None
            if self._read_input_value("cmd_ack") == ack0:
                raise RigFault(f"the rig at {self.where} did not acknowledge the safe coil")
        else:
            self._command("safe")
        cfg = self.config
        targets = {**{a: cfg.axes[a].safe for a in AXES}, "qbar": 0.0}
        self.commanded.update(targets)
        from .base import SettleStatus

        return SettleStatus(self, targets)

    def _record(self, duration: float, rate: float, layout: int = 2) -> dict[str, np.ndarray]:
        n = max(1, int(round(duration * rate)))
        self._write_values({"acq_rate": rate, "acq_count": n, "acq_layout": layout})
        self._command("acquire")
        return self._collect(n, layout)

    def _collect(self, n: int, layout: int, dynamic: bool = False) -> dict[str, np.ndarray]:
        """Read ``n`` samples of the current acquisition through the sample window."""
        first, t0, rate = self._read_input_values("acq_first", "acq_t0", "acq_rate")
        first = int(first)
        chans = LAYOUTS[layout]
        s = stride(layout)
        per_read = 120 // s
        wsize = window_size(layout)
        got: list[np.ndarray] = []
        have = 0
        win = None
        idle_since = _time.monotonic()
        dropped = 0
        while have < n:
            done, oldest = (int(v) for v in self._read_input_values("acq_done", "buf_oldest"))
            if first + have < oldest:  # the ring overwrote samples we had not read
                lost = min(oldest - (first + have), n - have)
                got.append(np.full((lost, len(chans)), np.nan))  # keep the time base
                dropped += lost
                have += lost
                continue
            avail = min(done, n) - have
            if avail <= 0:
                if _time.monotonic() - idle_since > max(5.0, self.timeout * (self.retries + 1)):
                    raise RigFault(
                        f"the rig at {self.where} stopped delivering samples ({have} of {n})"
                    )
                _time.sleep(self.poll_wall)
                continue
            idle_since = _time.monotonic()
            while avail > 0:
                seq = first + have
                if win is None or not (win <= seq < win + wsize - per_read):
                    win = seq
                    self._write_values({"win_start": win}, verify=False)
                k = min(per_read, avail)
                address = WINDOW_BASE + (seq - win) * s
                resp = self._call(
                    f"reading samples {seq}..{seq + k - 1} (input registers from {address})",
                    lambda c, a=address, m=k * s: c.read_input_registers(
                        a, count=m, device_id=self.device_id
                    ),
                    allow=(2,),  # overwritten between the poll and the read: poll again
                )
                if resp.isError():
                    break
                got.append(words_to_float32_block(resp.registers, len(chans), self.word_order))
                have += k
                avail -= k
        block = np.concatenate(got)[:n] if got else np.zeros((0, len(chans)))
        out = {"time": t0 + np.arange(len(block)) / rate}
        for j, c in enumerate(chans):
            out[c] = block[:, j]
        if "alpha" in chans:
            out["sweep"] = np.full(len(block), self._read_input_value("sweep"))
        if dynamic:
            out["q"] = out["alpha_dot"]  # pure pitch
        self.dropped += dropped
        out["_dropped"] = dropped
        return out

    def acquire_stream(self, duration: float, rate: float, layout: int = 1) -> xr.Dataset:
        """High-rate acquisition of the bridges: from the balance conditioner's serial stream
        when the rig file names ``transport.stream_port`` (at the stream's own rate), else
        through the Modbus sample window with the bridges-only layout. Bad readings (NaN,
        inf, a frozen bridge) are a RigFault as on every acquisition, then the loads are
        watched (``_watch_samples``)."""
        if self.stream is not None:
            n = max(1, int(round(duration * rate)))
            data = self.stream.acquire(n)
            where = self.stream.port
        else:
            data = self._record(duration, rate, layout=layout)
            where = self.where
        dropped = int(data.pop("_dropped"))
        self._watch_samples(data)  # readings, then loads on the raw fast samples
        return samples_to_dataset(data, {"rate": rate, "dropped": dropped, "rig": where})

    def move(
        self, trajectory: xr.Dataset | Mapping[str, Any], rate: float | None = None
    ) -> xr.Dataset:
        """Dynamic mode over Modbus: the trajectory is uploaded as points (holding registers
        from 1000, verified by reading back), started with the acquisition, and the buffered
        samples read back. Same result as ``SimRig.move``."""
        t, a = trajectory_arrays(trajectory)
        rate = float(rate or self.config.dynamic["sample_rate"])
        self.safety.check_trajectory(t, a, self._current_commands())
        dt = float(np.min(np.diff(t)))
        grid = np.arange(t[0], t[-1] + dt / 2, dt)
        if len(grid) > TRAJ_MAX:
            raise BadInput(f"trajectory: {len(grid)} points at dt {dt:g} s; at most {TRAJ_MAX}")
        pts = np.interp(grid, t, a)
        self.set({"alpha": float(pts[0])}).wait()
        words = np.ascontiguousarray(pts, dtype=">f4").view(">u2").reshape(-1, 2)
        if self.word_order == "little":
            words = words[:, ::-1]
        flat = words.astype(int).ravel().tolist()
        for i in range(0, len(flat), 120):
            chunk = flat[i : i + 120]
            back = self._write_words(TRAJ_BASE + i, chunk, "writing trajectory points", True)
            if back != chunk:
                raise RigFault(f"trajectory readback mismatch at {self.where} (point {i // 2})")
        n = max(2, int(round((grid[-1] - grid[0]) * rate)) + 1)
        self._write_values(
            {"traj_dt": dt, "traj_n": len(pts), "acq_rate": rate, "acq_count": n, "acq_layout": 0}
        )
        self._command("trajectory")
        data = self._collect(n, 0, dynamic=True)
        data.pop("_dropped")
        self.commanded["alpha"] = float(pts[-1])
        self._watch_samples(data)
        return samples_to_dataset(
            data,
            {
                "rate": rate,
                "rig": self.config.source,
                "mode": "dynamic",
                "l": self.config.dynamic["l"],
            },
        )
