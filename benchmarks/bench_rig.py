"""Rig benchmarks (targets of issue 4), on loopback against the simulated tunnel:

1. per-point overhead of our Modbus driver (set with envelope check and readback
   verification, then read every readback) over a bare pymodbus loop doing the least a point
   needs (write the six setpoints, read the readback block): target ratio <= 1.2;
2. sustained acquisition over Modbus TCP (bridges layout, the sample window) and over the
   serial balance stream (a pty): target 1 kHz x 6 channels with no dropped samples.

    python benchmarks/bench_rig.py [--points 300] [--seconds 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tunnelsid.rig import open_rig, serve_in_background  # noqa: E402
from tunnelsid.rig.registers import DEFAULT_MAP, encode  # noqa: E402
from tunnelsid.rig.serial_line import BalanceStream  # noqa: E402

RIG = REPO / "rigs" / "sim-modbus.toml"


def flat_truth(state):
    import numpy as np

    a = np.asarray(state["alpha"], dtype=float)
    z = np.zeros_like(a)
    return {"CX": z - 0.03, "CY": z, "CZ": -0.08 * a, "Cl": z, "Cm": -0.01 * a, "Cn": z}


def points(n: int) -> list[dict[str, float]]:
    return [
        {
            "alpha": 2.0 + (i % 7),
            "beta": -1.0 + (i % 3),
            "de": 0.5 * (i % 5),
            "da": 0.0,
            "dr": 0.0,
            "qbar": 800.0 + 10 * (i % 4),
        }
        for i in range(n)
    ]


def bench_overhead(port: int, n: int, rounds: int = 7) -> tuple[float, float]:
    """Best of ``rounds`` interleaved runs of each loop (the machine's load drifts)."""
    from pymodbus.client import ModbusTcpClient

    regs = {r.name: r for r in DEFAULT_MAP if r.table == "holding"}
    pts = points(n)
    c = ModbusTcpClient("127.0.0.1", port=port, timeout=1.0)
    c.connect()
    rig = open_rig(RIG, port=port)
    bare, ours = [], []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for p in pts:
            words = []
            for name in ("alpha", "beta", "de", "da", "dr", "qbar"):
                words += encode(p[name], regs[name])
            c.write_registers(0, words, device_id=1)
            c.read_input_registers(0, count=56, device_id=1)
        bare.append((time.perf_counter() - t0) / n)
        t0 = time.perf_counter()
        for p in pts:
            rig.set(p)
            rig.read()
        ours.append((time.perf_counter() - t0) / n)
    c.close()
    rig.close()
    return min(bare), min(ours)


def bench_tcp_stream(port: int, seconds: float, rate: float) -> tuple[float, int, int]:
    rig = open_rig(RIG, port=port)
    rig.acquire_stream(0.05, rate)  # warm up (imports, first Dataset)
    t0 = time.perf_counter()
    ds = rig.acquire_stream(seconds, rate)
    wall = time.perf_counter() - t0
    rig.close()
    return ds.sizes["sample"] / wall, ds.sizes["sample"], int(ds.attrs["dropped"])


def bench_serial(path: str, seconds: float, rate: float) -> tuple[float, int, int]:
    s = BalanceStream(path, timeout=2.0)
    s.open()
    n = int(seconds * rate)
    t0 = time.perf_counter()
    d = s.acquire(n)
    wall = time.perf_counter() - t0
    s.close()
    return n / wall, n, int(d["_dropped"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--points", type=int, default=300)
    ap.add_argument("--seconds", type=float, default=3.0)
    args = ap.parse_args()

    with serve_in_background(RIG, port=0, truth=flat_truth, speed=1.0) as h:
        bare, ours = bench_overhead(h.port, args.points)
        ratio = ours / bare
        print(
            f"per-point: bare pymodbus {bare * 1e3:.3f} ms, tunnelsid driver {ours * 1e3:.3f} ms,"
            f" ratio {ratio:.2f} (target <= 1.2: {'met' if ratio <= 1.2 else 'NOT met'})"
        )
        for rate in (1000.0, 2000.0):
            got, n, dropped = bench_tcp_stream(h.port, args.seconds, rate)
            ok = got >= 0.95 * rate and dropped == 0
            print(
                f"modbus-tcp stream: asked {rate:.0f} Hz x 6 ch, reached {got:.0f} Hz "
                f"({n} samples, {dropped} dropped), ratio to 1 kHz target {got / 1000:.2f}"
                f" ({'met' if ok else 'NOT met'})"
            )
    for rate in (1000.0, 2000.0):
        with serve_in_background(
            RIG, port=0, truth=flat_truth, speed=1.0, stream_pty=True, stream_rate=rate
        ) as h:
            got, n, dropped = bench_serial(h.stream_pty, args.seconds, rate)
            ok = got >= 0.95 * rate and dropped == 0
            print(
                f"serial stream (pty): {rate:.0f} Hz x 6 ch, reached {got:.0f} frames/s "
                f"({n} frames, {dropped} dropped), ratio to 1 kHz target {got / 1000:.2f}"
                f" ({'met' if ok else 'NOT met'})"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
