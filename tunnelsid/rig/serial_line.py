"""A line-oriented instrument on a serial line: the balance conditioner's ASCII stream.

Frame (one line, NMEA-like)::

    $BAL,<seq>,<time s>,<NF>,<AF>,<SF>,<RM>,<PM>,<YM>,<T_balance K>*<XX>\\r\\n

``seq`` counts frames (gaps are dropped frames), bridges in mV/V, ``XX`` the two hex digits of
the XOR of every byte between ``$`` and ``*``. ``BalanceStream`` (pyserial: a device path, a
pty, ``socket://host:port`` or ``loop://``) frames the bytes, checks the checksum, resyncs on
the next ``$`` after garbage and counts good, bad and dropped frames and the rate reached.
The simulated conditioner that writes the stream (``StreamServer``) is in
:mod:`tunnelsid.rig.server`.
"""

from __future__ import annotations

import time as _time
from typing import Any

import numpy as np
import xarray as xr

from ..errors import BadInput, RigFault
from .base import DoneStatus, bad_readings, samples_to_dataset
from .config import COMPONENTS, RigConfig
from .protocol import ChannelInfo, Health

FIELDS = ("seq", "time", *(f"bridge_{c}" for c in COMPONENTS), "T_balance")


def checksum(body: bytes) -> int:
    c = 0
    for b in body:
        c ^= b
    return c


def format_frame(seq: int, t: float, bridges: np.ndarray, T_balance: float) -> bytes:
    body = f"BAL,{seq},{t:.6f}," + ",".join(f"{x:.7f}" for x in bridges) + f",{T_balance:.3f}"
    raw = body.encode("ascii")
    return b"$" + raw + b"*" + f"{checksum(raw):02X}".encode() + b"\r\n"


def parse_frame(line: bytes) -> tuple[float, ...] | None:
    """The numbers of one frame (``$`` .. ``\\n``), or None when it is not a valid frame."""
    line = line.strip()
    if len(line) < 8 or line[:1] != b"$" or line[-3:-2] != b"*":
        return None
    body = line[1:-3]
    try:
        if int(line[-2:], 16) != checksum(body):
            return None
        parts = body.split(b",")
        if parts[0] != b"BAL" or len(parts) != 1 + len(FIELDS):
            return None
        return (float(int(parts[1])), *(float(p) for p in parts[2:]))
    except ValueError:
        return None


class BalanceStream:
    """Reader of the conditioner's stream (pyserial)."""

    def __init__(
        self, port: str, baudrate: int = 921600, timeout: float = 1.0, max_bad: float = 0.2
    ) -> None:
        self.port = port
        self.max_bad = float(max_bad)
        self.rate = float("nan")
        self.baudrate = int(baudrate)
        self.timeout = float(timeout)
        self.serial = None
        self._buf = b""
        self.frames_ok = 0
        self.frames_bad = 0
        self.garbage_bytes = 0
        self.dropped = 0
        self._last_seq: int | None = None

    def open(self) -> None:
        import serial

        try:
            self.serial = serial.serial_for_url(
                self.port, baudrate=self.baudrate, timeout=min(self.timeout, 0.05)
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise RigFault(f"cannot open the balance stream at {self.port}: {exc}") from None

    def close(self) -> None:
        if self.serial is not None:
            self.serial.close()
            self.serial = None

    def flush(self) -> None:
        """Forget what is buffered: the next frames are fresh ones."""
        self.serial.reset_input_buffer()
        self._buf = b""
        self._last_seq = None

    def _frames_from_buffer(self) -> list[tuple[float, ...]]:
        out = []
        buf = self._buf
        while True:
            start = buf.find(b"$")
            if start < 0:
                self.garbage_bytes += len(buf)
                buf = b""
                break
            if start > 0:
                self.garbage_bytes += start
                buf = buf[start:]
            end = buf.find(b"\n")
            if end < 0:
                break
            nxt = buf.find(b"$", 1)
            if 0 < nxt < end:  # a frame cut short by garbage: resync at the next '$'
                self.frames_bad += 1
                buf = buf[nxt:]
                continue
            frame = parse_frame(buf[: end + 1])
            buf = buf[end + 1 :]
            if frame is None:
                self.frames_bad += 1
                continue
            seq = int(frame[0])
            if self._last_seq is not None and seq > self._last_seq + 1:
                self.dropped += seq - self._last_seq - 1
            self._last_seq = seq
            self.frames_ok += 1
            out.append(frame)
        self._buf = buf
        return out

    def read_frames(self, n: int) -> np.ndarray:
        """The next ``n`` good frames as an (n, len(FIELDS)) array; RigFault when the stream
        goes quiet for ``timeout`` s."""
        if self.serial is None:
            raise RigFault(f"balance stream at {self.port} is not open")
        got: list[tuple[float, ...]] = []
        last = _time.monotonic()
        while len(got) < n:
            chunk = self.serial.read(max(1, self.serial.in_waiting or 1))
            if chunk:
                self._buf += chunk
                frames = self._frames_from_buffer()
                if frames:
                    got.extend(frames)
                    last = _time.monotonic()
            if _time.monotonic() - last > self.timeout:
                raise RigFault(
                    f"the balance stream at {self.port} went quiet: {len(got)} of {n} frames "
                    f"in {self.timeout:g} s ({self.frames_bad} bad frames)"
                )
        return np.asarray(got[:n], dtype=float)

    def stats(self) -> dict[str, float]:
        """Counts since opening, and ``rate_hz``: the instrument's frame rate over the last
        acquisition (sequence numbers over time stamps, so bad frames do not lower it)."""
        return {
            "frames_ok": self.frames_ok,
            "frames_bad": self.frames_bad,
            "garbage_bytes": self.garbage_bytes,
            "dropped": self.dropped,
            "rate_hz": self.rate,
        }

    def acquire(self, n: int) -> dict[str, np.ndarray]:
        """``n`` fresh frames; RigFault when more than ``max_bad`` of them were corrupted."""
        self.flush()
        d0, b0 = self.dropped, self.frames_bad
        arr = self.read_frames(n)
        bad = self.frames_bad - b0
        if bad > self.max_bad * n:
            raise RigFault(
                f"the balance stream at {self.port} is corrupted: {bad} bad frames (checksum or "
                f"framing) for {n} good ones, more than {self.max_bad:.0%}"
            )
        seq, t = arr[:, 0], arr[:, 1]
        span = t[-1] - t[0] if len(t) > 1 else 0.0
        self.rate = (seq[-1] - seq[0]) / span if span > 0 else float("nan")
        out = {name: arr[:, j] for j, name in enumerate(FIELDS) if name != "seq"}
        out["_dropped"] = self.dropped - d0
        return out


class SerialRig:
    """``transport.kind = "serial-line"``: the balance conditioner alone, read through
    ``BalanceStream`` (``transport.serial_port``). It measures; it has no setpoints."""

    def __init__(self, config: RigConfig) -> None:
        t = config.transport
        self.config = config
        self.stream = BalanceStream(t["serial_port"], t["baudrate"], t["timeout"])
        self.events: list[dict[str, Any]] = []

    def connect(self) -> None:
        self.stream.open()

    def close(self) -> None:
        self.stream.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def describe(self) -> dict[str, ChannelInfo]:
        out = {}
        for i, c in enumerate(COMPONENTS):
            cap = self.config.balance["capacity"][i]
            out[f"bridge_{c}"] = ChannelInfo(f"bridge_{c}", "mV/V", "measurement", (-cap, cap))
        out["T_balance"] = ChannelInfo("T_balance", "K", "measurement")
        return out

    def set(self, setpoints):
        raise BadInput(f"{self.config.source}: a serial-line instrument has no setpoints")

    def read(self) -> dict[str, float]:
        arr = self.stream.read_frames(1)[0]
        return {name: float(arr[j]) for j, name in enumerate(FIELDS) if name != "seq"}

    def acquire(self, duration: float, rate: float | None = None) -> xr.Dataset:
        """``duration`` s of frames at the stream's own rate (``rate``, if given, only sizes
        the request: n = duration * rate). Bad readings (NaN, inf, a frozen bridge) are a
        RigFault (``base.bad_readings``)."""
        rate = float(rate or self.config.sim["stream_rate"])
        n = max(1, int(round(duration * rate)))
        data = self.stream.acquire(n)
        dropped = int(data.pop("_dropped"))
        if message := bad_readings(data, self.config, f"the balance stream at {self.stream.port}"):
            raise RigFault(message)
        return samples_to_dataset(
            data,
            {"rate": rate, "dropped": dropped, "rig": self.config.source, **self.stream.stats()},
        )

    def safe(self):
        return DoneStatus()

    def health(self) -> Health:
        s = self.stream.stats()
        faults = []
        if s["frames_bad"]:
            faults.append(f"{s['frames_bad']} corrupted frames")
        if s["dropped"]:
            faults.append(f"{s['dropped']} dropped frames")
        return Health(
            ok=not faults, state="streaming" if self.stream.serial else "closed", faults=faults
        )
