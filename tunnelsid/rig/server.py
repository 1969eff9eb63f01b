"""The simulated tunnel as a Modbus server (TCP, or RTU over a TCP socket or a serial port).

``serve_in_background(rig, port=0)`` runs it in a thread and returns a handle with ``port``,
``tunnel`` (the ``SimTunnel``, for fault injection), ``restart()`` and ``stop()``. The register
map is ``tunnelsid.rig.registers`` (or the rig file's ``[[registers]]`` for the named
channels). The server is the tunnel's PLC: it refuses a setpoint outside the per-axis limits
with exception 3 (illegal value), the first safety layer.

Link faults act here: ``silent_peer`` (requests are never answered), ``modbus_exception``
(every request gets exception ``code``), ``drop_connection`` (every connection is closed and
the port stops listening until the fault is cleared: a server restart).
"""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import threading
import time as _time
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import BadInput
from .config import AXES, COMPONENTS, RigConfig, load_rig_file
from .registers import (
    COMMANDS,
    DEFAULT_MAP,
    LAYOUTS,
    SETPOINT_CHANNELS,
    STATUS_BITS,
    TRAJ_BASE,
    TRAJ_MAX,
    WINDOW_BASE,
    WINDOW_END,
    by_name,
    decode,
    encode,
    float32_block_to_words,
    stride,
    window_size,
    words_to_float32_block,
)
from .serial_line import format_frame
from .sim import Recorder, SimTunnel

try:  # pymodbus 3.x
    from pymodbus.constants import ExcCodes
    from pymodbus.datastore import ModbusServerContext
    from pymodbus.framer import FramerType
    from pymodbus.server import ModbusSerialServer, ModbusTcpServer
except ImportError as exc:  # pragma: no cover
    raise ImportError(f"tunnelsid rig serve needs pymodbus 3.x: {exc}") from exc


logging.getLogger("pymodbus").addHandler(logging.NullHandler())


class TunnelPLC:
    """Register images over a SimTunnel: what the server reads and writes."""

    def __init__(self, tunnel: SimTunnel, registers=None) -> None:
        self.tunnel = tunnel
        cfg = tunnel.config
        self.word_order = cfg.transport["word_order"]
        regs = tuple(registers or cfg.registers or DEFAULT_MAP)
        # channels the PLC needs that a custom map leaves out come from the default map
        names = {(r.name, r.table) for r in regs}
        regs = regs + tuple(r for r in DEFAULT_MAP if (r.name, r.table) not in names)
        self.holding_regs = by_name(regs, "holding")
        self.input_regs = by_name(regs, "input")
        self.coil_regs = by_name(regs, "coil")
        self.discrete_regs = by_name(regs, "discrete")
        self.holding = np.zeros(WINDOW_END + 1, dtype=np.uint16)
        self.coils = np.zeros(64, dtype=bool)
        self.cmd_ack = 0
        n = int(cfg.sim["buffer"])
        self.ring = np.zeros((n, stride(0)), dtype=np.uint16)
        self.buf_next = 0
        self.acq_first = 0
        self.acq_done = 0
        self.acq_t0 = 0.0
        self.acq_rate = 0.0
        self.acq_layout = 0
        self.acq_count = 0
        self.dynamic = False
        for name, value in tunnel.commands.items():
            self._store_holding(name, value)

    # ------------------------------------------------------------ helpers
    def _store_holding(self, name: str, value: float) -> None:
        r = self.holding_regs[name]
        self.holding[r.address : r.address + r.width] = encode(value, r, self.word_order)

    def _holding_value(self, name: str) -> float:
        r = self.holding_regs[name]
        return decode(self.holding[r.address : r.address + r.width].tolist(), r, self.word_order)

    def drain(self) -> None:
        """Move recorded samples from the tunnel into the sample ring."""
        tun = self.tunnel
        with tun.lock:
            if not tun.recording and not tun.pending():
                tun.sync()
                return
            data = tun.take_samples(dynamic=True)
        n = len(data["time"])
        if n == 0:
            return
        chans = LAYOUTS[self.acq_layout]
        block = np.stack([data[c] for c in chans], axis=1)
        words = float32_block_to_words(block, self.word_order)
        size = len(self.ring)
        idx = (self.buf_next + np.arange(n)) % size
        self.ring[idx, : words.shape[1]] = words
        self.buf_next += n
        self.acq_done += n

    # ------------------------------------------------------------ reads
    def status_word(self, st: Mapping[str, Any]) -> int:
        bits = {
            "moving": st["moving"],
            "flow_fault": st["flow_fault"],
            "actuator_fault": st["actuator_fault"],
            "recording": self.tunnel.recording,
            "trajectory": self.tunnel.trajectory is not None,
        }
        return sum(1 << STATUS_BITS[k] for k, v in bits.items() if v)

    def input_values(self) -> dict[str, float]:
        self.drain()
        v = self.tunnel.read_now()
        st = self.tunnel.status()
        v["status"] = float(self.status_word(st))
        v["cmd_ack"] = float(self.cmd_ack % 65536)
        v["acq_first"] = float(self.acq_first)
        v["acq_done"] = float(self.acq_done)
        v["buf_oldest"] = float(max(0, self.buf_next - len(self.ring)))
        v["buf_next"] = float(self.buf_next)
        v["acq_t0"] = self.acq_t0
        v["acq_rate"] = self.acq_rate
        v["acq_layout"] = float(self.acq_layout)
        v["moving"] = float(st["moving"])
        v["flow_fault"] = float(st["flow_fault"])
        v["actuator_fault"] = float(st["actuator_fault"])
        return v

    def read_input(self, address: int, count: int) -> list[int] | ExcCodes:
        if address >= WINDOW_BASE:
            return self.read_window(address, count)
        if address + count > WINDOW_BASE:
            return ExcCodes.ILLEGAL_ADDRESS
        values = self.input_values()
        image = np.zeros(WINDOW_BASE, dtype=np.uint16)
        for name, r in self.input_regs.items():
            if name in values and r.address + r.width <= WINDOW_BASE:
                image[r.address : r.address + r.width] = encode(values[name], r, self.word_order)
        return image[address : address + count].tolist()

    def read_window(self, address: int, count: int) -> list[int] | ExcCodes:
        self.drain()
        s = stride(self.acq_layout)
        win = int(self._holding_value("win_start"))
        first = (address - WINDOW_BASE) // s
        last = (address + count - 1 - WINDOW_BASE) // s
        if last >= window_size(self.acq_layout):
            return ExcCodes.ILLEGAL_ADDRESS
        seq0, seq1 = win + first, win + last
        oldest = max(0, self.buf_next - len(self.ring))
        if seq0 < oldest or seq1 >= self.buf_next:
            return ExcCodes.ILLEGAL_ADDRESS  # overwritten, or not recorded yet
        rows = self.ring[np.arange(seq0, seq1 + 1) % len(self.ring), :s].ravel()
        off = (address - WINDOW_BASE) - first * s
        return rows[off : off + count].tolist()

    def read_holding(self, address: int, count: int) -> list[int] | ExcCodes:
        if address + count > len(self.holding):
            return ExcCodes.ILLEGAL_ADDRESS
        return self.holding[address : address + count].tolist()

    def read_bits(self, table: str, address: int, count: int) -> list[bool] | ExcCodes:
        if table == "coil":
            if address + count > len(self.coils):
                return ExcCodes.ILLEGAL_ADDRESS
            return [bool(b) for b in self.coils[address : address + count]]
        values = self.input_values()
        out = [False] * count
        for name, r in self.discrete_regs.items():
            if address <= r.address < address + count:
                out[r.address - address] = bool(values.get(name, 0.0))
        return out

    # ------------------------------------------------------------ writes
    def write_holding(self, address: int, words: list[int]) -> ExcCodes | None:
        end = address + len(words)
        if end > TRAJ_BASE + 2 * TRAJ_MAX:
            return ExcCodes.ILLEGAL_ADDRESS
        old = self.holding[address:end].copy()
        self.holding[address:end] = words
        touched = [
            n
            for n, r in self.holding_regs.items()
            if r.address < end and address < r.address + r.width
        ]
        setpoints = {n: self._holding_value(n) for n in touched if n in SETPOINT_CHANNELS}
        cfg = self.tunnel.config
        for name, value in setpoints.items():
            lo, hi = cfg.flow["limits"] if name == "qbar" else cfg.axes[name].limits
            if not (np.isfinite(value) and lo <= value <= hi):
                self.holding[address:end] = old  # the PLC interlock: refused, nothing moves
                return ExcCodes.ILLEGAL_VALUE
        if setpoints:
            self.tunnel.command(setpoints)
        if "command" in touched:
            return self.execute(int(self._holding_value("command")))
        return None

    def write_coils(self, address: int, bits: list[bool]) -> ExcCodes | None:
        if address + len(bits) > len(self.coils):
            return ExcCodes.ILLEGAL_ADDRESS
        self.coils[address : address + len(bits)] = bits
        safe = self.coil_regs.get("safe")
        if (
            safe is not None
            and address <= safe.address < address + len(bits)
            and bits[safe.address - address]
        ):
            self.coils[safe.address] = False
            return self.execute(COMMANDS["safe"])
        return None

    def execute(self, command: int) -> ExcCodes | None:
        tun = self.tunnel
        cfg = tun.config
        if command == 0:
            return None
        if command == COMMANDS["stop"]:
            tun.stop()
        elif command == COMMANDS["safe"]:
            tun.stop()
            tun.command({**{a: cfg.axes[a].safe for a in AXES}})
            tun.command({"qbar": 0.0})
        elif command in (COMMANDS["acquire"], COMMANDS["trajectory"]):
            rate = self._holding_value("acq_rate")
            count = int(self._holding_value("acq_count"))
            layout = int(self._holding_value("acq_layout"))
            if not (np.isfinite(rate) and 0 < rate <= 20000) or layout not in LAYOUTS:
                return ExcCodes.ILLEGAL_VALUE
            with tun.lock:
                self.drain()
                if command == COMMANDS["trajectory"]:
                    dt = self._holding_value("traj_dt")
                    n = int(self._holding_value("traj_n"))
                    if not (2 <= n <= TRAJ_MAX and np.isfinite(dt) and dt > 0):
                        return ExcCodes.ILLEGAL_VALUE
                    words = self.holding[TRAJ_BASE : TRAJ_BASE + 2 * n]
                    alpha = words_to_float32_block(words, 1, self.word_order)[:, 0]
                    lo, hi = cfg.axes["alpha"].limits
                    if not (np.all(np.isfinite(alpha)) and lo <= alpha.min() and alpha.max() <= hi):
                        return ExcCodes.ILLEGAL_VALUE
                    tun.command_trajectory(np.arange(n) * dt, alpha)
                self.acq_layout = layout
                self.acq_rate = rate
                self.acq_count = count
                self.acq_first = self.buf_next
                self.acq_done = 0
                self.acq_t0 = tun.start_recording(
                    rate, count if count > 0 else -1, sync=command != COMMANDS["trajectory"]
                )
        elif command == COMMANDS["stop_acquisition"]:
            tun.stop_recording()
        else:
            return ExcCodes.ILLEGAL_VALUE
        for name, value in tun.commands.items():
            self._store_holding(name, value)
        self.cmd_ack += 1
        return None


class _Context(ModbusServerContext):
    """What pymodbus calls for every request (an "old simulator" context: no SimDevice)."""

    def __init__(self, server: RigServer) -> None:  # noqa: D107 - no super(): no deprecation
        self.old_simulator = True
        self.simdevices = []
        self.server = server

    def device_ids(self):
        return [self.server.device_id]

    async def _gate(self) -> ExcCodes | None:
        faults = self.server.plc.tunnel.faults
        if "silent_peer" in faults:
            await asyncio.sleep(3600)
        exc = faults.get("modbus_exception")
        if exc is not None:
            return ExcCodes(int(exc.get("code", 4)))
        return None

    async def async_getValues(self, device_id, func_code, address, count=1):
        exc = await self._gate()
        if exc is not None:
            return exc
        plc = self.server.plc
        with plc.tunnel.lock:
            if func_code == 4:
                return plc.read_input(address, count)
            if func_code in (3, 6, 16, 22, 23):
                return plc.read_holding(address, count)
            if func_code in (1, 5, 15):
                return plc.read_bits("coil", address, count)
            if func_code == 2:
                return plc.read_bits("discrete", address, count)
        return ExcCodes.ILLEGAL_FUNCTION

    async def async_setValues(self, device_id, func_code, address, values):
        exc = await self._gate()
        if exc is not None:
            return exc
        plc = self.server.plc
        with plc.tunnel.lock:
            if func_code in (6, 16, 22, 23):
                return plc.write_holding(address, [int(v) for v in values])
            if func_code in (5, 15):
                return plc.write_coils(address, [bool(v) for v in values])
        return ExcCodes.ILLEGAL_FUNCTION


class RigServer:
    """The simulated tunnel behind a Modbus server; ``run()`` is a coroutine."""

    def __init__(
        self,
        config: RigConfig,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        framer: str = "socket",
        serial_port: str | None = None,
        truth: Any = None,
        tunnel: SimTunnel | None = None,
    ) -> None:
        self.config = config
        self.host = host
        self.port = int(port)
        self.framer = {"socket": FramerType.SOCKET, "rtu": FramerType.RTU}[framer]
        self.serial_port = serial_port
        self.device_id = int(config.transport["device_id"])
        self.tunnel = tunnel if tunnel is not None else SimTunnel(config, truth=truth)
        self.plc = TunnelPLC(self.tunnel)
        self.tunnel.fault_listeners.append(self._faults_changed)
        self._server = None
        self._stopping: asyncio.Event | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self.restarts = 0
        self._switch: asyncio.Lock | None = None

    async def _start(self) -> None:
        ctx = _Context(self)
        if self.serial_port:
            par = self.config.transport["parity"]
            self._server = ModbusSerialServer(
                ctx,
                framer=self.framer,
                port=self.serial_port,
                baudrate=self.config.transport["baudrate"],
                parity=par,
            )
        else:
            self._server = ModbusTcpServer(ctx, framer=self.framer, address=(self.host, self.port))
        await self._server.serve_forever(background=True)
        if not self.serial_port and self.port == 0:
            self.port = self._server.transport.sockets[0].getsockname()[1]

    async def _halt(self) -> None:
        if self._server is not None:
            await self._server.shutdown()
            self._server = None

    async def run(self) -> None:
        self.loop = asyncio.get_running_loop()
        self._stopping = asyncio.Event()
        self._switch = asyncio.Lock()
        try:
            await self._start()
        except BaseException as exc:  # noqa: BLE001 - reported to the starting thread
            self.error = exc
            self.ready.set()
            return
        self.ready.set()
        try:
            while not self._stopping.is_set():
                await self._follow_faults()
                with self.tunnel.lock:
                    self.plc.drain()
                try:
                    await asyncio.wait_for(self._stopping.wait(), 0.005)
                except TimeoutError:
                    pass
        finally:
            await self._halt()

    async def _follow_faults(self) -> None:
        """Listen or not, as the drop_connection fault says."""
        dropped = "drop_connection" in self.tunnel.faults
        async with self._switch:
            if dropped and self._server is not None:
                await self._halt()
            elif not dropped and self._server is None:
                await self._start()
                self.restarts += 1

    def _faults_changed(self, faults) -> None:
        """Called by the tunnel on inject/clear: apply a drop or a restore before returning,
        so a client connecting right after ``clear()`` finds the server listening."""
        loop = self.loop
        if loop is None or not loop.is_running() or self._switch is None:
            return
        try:
            if asyncio.get_running_loop() is loop:
                return  # called from the server itself: the loop applies it on its next turn
        except RuntimeError:
            pass
        asyncio.run_coroutine_threadsafe(self._follow_faults(), loop).result(timeout=10)

    async def restart_async(self) -> None:
        async with self._switch:
            await self._halt()
            await self._start()
            self.restarts += 1

    def stop_soon(self) -> None:
        if self.loop is not None and self._stopping is not None:
            self.loop.call_soon_threadsafe(self._stopping.set)


class ServerHandle:
    """A server running in a background thread: ``port``, ``tunnel``, ``restart()``, ``stop()``;
    ``rtu_pty`` / ``stream_pty``: the device paths clients open, when served on ptys."""

    def __init__(self, server: RigServer, thread: threading.Thread) -> None:
        self.server = server
        self.thread = thread
        self.rtu_link = None
        self.stream = None
        self.stream_pty: str | None = None
        self._stream_fds: tuple[int, int] | None = None

    @property
    def rtu_pty(self) -> str | None:
        return self.rtu_link.client_path if self.rtu_link is not None else None

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def host(self) -> str:
        return self.server.host

    @property
    def tunnel(self) -> SimTunnel:
        return self.server.tunnel

    def restart(self) -> None:
        """Close every connection and the listening socket, then listen again on the same port."""
        fut = asyncio.run_coroutine_threadsafe(self.server.restart_async(), self.server.loop)
        fut.result(timeout=10)

    def stop(self) -> None:
        if self.stream is not None:
            self.stream.stop()
        self.server.stop_soon()
        self.thread.join(timeout=10)
        if self.rtu_link is not None:
            self.rtu_link.close()
        import os

        for fd in self._stream_fds or ():
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def serve_in_background(
    rig_file_or_config: Any = None,
    port: int = 0,
    *,
    host: str = "127.0.0.1",
    framer: str = "socket",
    serial_port: str | None = None,
    rtu_pty: bool = False,
    stream_pty: bool = False,
    truth: Any = None,
    **overrides: Any,
) -> ServerHandle:
    """Start the simulated tunnel as a Modbus server in a daemon thread (a free port when 0).

    ``framer="rtu"`` serves RTU frames (over the TCP socket: clients use
    ``socket://host:port``; or over ``serial_port``; or, with ``rtu_pty``, over a new pty
    pair whose client end is ``handle.rtu_pty``). ``stream_pty`` adds the balance
    conditioner's ASCII stream on a new pty (``handle.stream_pty``). ``overrides`` as for
    ``open_rig`` (speed, seed, faults, ...)."""
    from .config import default_rig_path

    if rig_file_or_config is None:
        rig_file_or_config = default_rig_path("sim.toml")

    cfg = load_rig_file(rig_file_or_config)
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if overrides:
        cfg = cfg.with_overrides(**overrides)
    if cfg.sim["speed"] <= 0:
        raise BadInput(
            f"{cfg.source}: sim.speed = 0 (a virtual clock) cannot be served: a served tunnel "
            "runs on wall time; give a speed > 0"
        )
    link = PtyLink() if rtu_pty else None
    if link is not None:
        framer, serial_port = "rtu", link.server_path
    server = RigServer(
        cfg, host=host, port=port, framer=framer, serial_port=serial_port, truth=truth
    )
    thread = threading.Thread(
        target=lambda: asyncio.run(server.run()), name="tunnelsid-rig-server", daemon=True
    )
    thread.start()
    if not server.ready.wait(timeout=10):
        raise RuntimeError("rig server did not start within 10 s")
    if server.error is not None:
        if link is not None:
            link.close()
        raise BadInput(f"rig server: cannot listen on {host}:{port}: {server.error}")
    handle = ServerHandle(server, thread)
    handle.rtu_link = link
    if stream_pty:
        master, slave, path = make_pty()
        handle._stream_fds = (master, slave)
        handle.stream_pty = path
        handle.stream = StreamServer(server.tunnel, master)
        handle.stream.start()
    return handle


# --------------------------------------------------------------------------------------
# the simulated balance conditioner's serial stream, and pty links


class StreamServer:
    """The simulated conditioner: frames at ``rate`` Hz from a SimTunnel to a file descriptor
    (a pty master), in a thread. ``corrupt_frames`` (fault) damages every Nth frame."""

    def __init__(self, tunnel, fd: int, rate: float | None = None) -> None:
        self.tunnel = tunnel
        self.fd = fd
        self.rate = float(rate or tunnel.config.sim["stream_rate"])
        self.recorder = Recorder()
        self.seq = 0
        self.overruns = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(
            target=self._run, name="tunnelsid-balance-stream", daemon=True
        )
        os.set_blocking(fd, False)

    def start(self) -> None:
        self.tunnel.start_recording(self.rate, -1, recorder=self.recorder)
        self.thread.start()

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5)
        self.tunnel.stop_recording(self.recorder)

    def _run(self) -> None:
        pending = b""
        while not self._stop.is_set():
            data = self.tunnel.take_samples(recorder=self.recorder)
            n = len(data["time"])
            corrupt = self.tunnel.faults.get("corrupt_frames")
            parts = []
            for k in range(n):
                frame = format_frame(
                    self.seq,
                    float(data["time"][k]),
                    np.array([data[f"bridge_{c}"][k] for c in COMPONENTS]),
                    float(data["T_balance"][k]),
                )
                if corrupt and self.seq % max(1, int(corrupt.get("every", 5))) == 0:
                    i = 5 + self.seq % (len(frame) - 10)
                    frame = frame[:i] + b"#\x07garbage" + frame[i + 2 :]
                parts.append(frame)
                self.seq += 1
            # like a real conditioner, no backlog: what the line cannot take now is lost
            # (only the rest of a frame already started is kept, so frames are never cut)
            for frame in parts:
                if pending:
                    self.overruns += 1
                    continue
                pending = frame
                try:
                    pending = pending[os.write(self.fd, pending) :]
                except BlockingIOError:
                    if len(pending) == len(frame):
                        pending = b""  # not started: drop it whole
                        self.overruns += 1
                except OSError as exc:
                    if exc.errno not in (errno.EIO, errno.EAGAIN):
                        raise
                    pending = b""
            if pending:
                try:
                    pending = pending[os.write(self.fd, pending) :]
                except (BlockingIOError, OSError):
                    pass
            _time.sleep(0.002)


def make_pty() -> tuple[int, int, str]:
    """A raw pty pair: (master fd, slave fd, slave path)."""
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    tty.setraw(master)
    return master, slave, os.ttyname(slave)


class PtyLink:
    """Two raw ptys joined by a relay thread, like ``socat pty pty``: one end for a server
    that opens a device path (pymodbus), the other for the client."""

    def __init__(self) -> None:
        self.ma, self._sa, self.server_path = make_pty()
        self.mb, self._sb, self.client_path = make_pty()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._relay, name="tunnelsid-pty-link", daemon=True)
        self.thread.start()

    def _relay(self) -> None:
        import select

        pair = {self.ma: self.mb, self.mb: self.ma}
        while not self._stop.is_set():
            ready, _, _ = select.select(list(pair), [], [], 0.05)
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                if data:
                    os.write(pair[fd], data)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5)
        for fd in (self.ma, self._sa, self.mb, self._sb):
            try:
                os.close(fd)
            except OSError:
                pass
