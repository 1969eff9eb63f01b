"""The balance conditioner's ASCII stream over a pty, and Modbus RTU over a pty."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from tunnelsid.errors import RigFault
from tunnelsid.rig import open_rig, serve_in_background
from tunnelsid.rig.serial_line import BalanceStream, format_frame, parse_frame

sys.path.insert(0, str(Path(__file__).parent))
from test_rig_sim import linear_truth  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RIG = REPO / "rigs" / "sim-modbus.toml"
pytestmark = pytest.mark.network


def test_frames_round_trip_and_bad_checksums_are_refused():
    f = format_frame(42, 1.5, np.arange(6) * 0.1, 293.2)
    assert f.startswith(b"$BAL,42,") and f.endswith(b"\r\n")
    v = parse_frame(f)
    assert v[0] == 42 and v[1] == 1.5 and v[2:8] == pytest.approx(np.arange(6) * 0.1)
    assert parse_frame(f.replace(b",0.1000000,", b",0.1000001,")) is None
    assert parse_frame(b"$BAL,1,2*00\r\n") is None


def test_stream_resyncs_after_garbage_and_counts_drops():
    s = BalanceStream("loop://", timeout=0.5)
    s.open()
    frames = [format_frame(i, i * 1e-3, np.full(6, 0.01 * i), 293.0) for i in range(10)]
    blob = b"noise\x00\xff" + frames[0] + frames[1][:15] + b"\x13garbage" + frames[2]
    blob += b"".join(frames[3:5]) + b"".join(frames[7:10])  # 5 and 6 lost on the line
    s.serial.write(blob)
    got = s.read_frames(7)
    assert list(got[:, 0].astype(int)) == [0, 2, 3, 4, 7, 8, 9]
    st = s.stats()
    assert st["frames_bad"] == 1 and st["garbage_bytes"] >= 7
    assert st["dropped"] == 1 + 2  # frame 1 (cut) and frames 5, 6
    s.close()


def test_balance_stream_over_a_pty_at_1khz_with_corrupted_frames():
    with serve_in_background(RIG, port=0, stream_pty=True, truth=linear_truth, speed=1) as h:
        s = BalanceStream(h.stream_pty, timeout=2.0)
        s.open()
        d = s.acquire(300)
        assert d["_dropped"] == 0 and len(d["time"]) == 300
        assert np.allclose(np.diff(d["time"]), 1e-3, atol=1e-6)
        h.tunnel.inject("corrupt_frames", every=10)
        d = s.acquire(300)
        assert s.frames_bad >= 20  # every 10th of >= 300 frames
        assert len(d["time"]) == 300 and np.all(np.isfinite(d["bridge_NF"]))
        assert s.stats()["rate_hz"] == pytest.approx(1000.0, rel=0.01)
        h.tunnel.inject("corrupt_frames", every=2)
        with pytest.raises(RigFault, match="corrupted: .* bad frames"):
            s.acquire(200)
        s.close()


def test_serial_line_rig_reads_the_stream():
    with serve_in_background(RIG, port=0, stream_pty=True, truth=linear_truth, speed=1) as h:
        rig = open_rig(RIG, kind="serial-line", serial_port=h.stream_pty, timeout=2.0)
        ds = rig.acquire(0.2, 1000.0)
        assert ds.sizes["sample"] == 200 and ds.attrs["dropped"] == 0
        assert "bridge_PM" in ds and rig.health().ok
        h.tunnel.inject("frozen_readings", channel="bridge_PM")
        with pytest.raises(RigFault, match="bad readings from the balance stream .* bridge_PM"):
            rig.acquire(0.05, 1000.0)
        rig.close()


def test_a_silent_stream_is_a_rig_fault():
    s = BalanceStream("loop://", timeout=0.2)
    s.open()
    with pytest.raises(RigFault, match="went quiet"):
        s.read_frames(5)


def test_modbus_rtu_over_a_pty_pair():
    with serve_in_background(RIG, port=0, rtu_pty=True, truth=linear_truth, speed=50) as h:
        rig = open_rig(RIG, kind="modbus-rtu", serial_port=h.rtu_pty, timeout=3.0)
        rig.set({"alpha": -2.0}).wait()
        assert abs(rig.read()["alpha"] + 2.0) < 0.05
        rig.close()


def test_rig_serve_on_ptys_for_rtu_and_the_stream():
    import json
    import subprocess

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tunnelsid.cli",
            "rig",
            "serve",
            str(RIG),
            "--rtu-pty",
            "--stream-pty",
            "--json",
            "--duration",
            "30",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        info = json.loads(proc.stdout.readline())
        assert info["framer"] == "rtu" and info["rtu_pty"] and info["stream_pty"]
        s = BalanceStream(info["stream_pty"], timeout=3.0)
        s.open()
        assert len(s.acquire(50)["time"]) == 50
        s.close()
        rig = open_rig(RIG, kind="modbus-rtu", serial_port=info["rtu_pty"], timeout=3.0)
        assert abs(rig.read()["alpha"]) < 0.05
        rig.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_modbus_rig_takes_fast_balance_samples_from_the_stream():
    with serve_in_background(RIG, port=0, stream_pty=True, truth=linear_truth, speed=1) as h:
        rig = open_rig(RIG, port=h.port, stream_port=h.stream_pty, timeout=2.0)
        ds = rig.acquire_stream(0.3, 1000.0)
        assert ds.sizes["sample"] == 300 and ds.attrs["dropped"] == 0
        assert "T_balance" in ds and ds.attrs["rig"] == h.stream_pty
        h.tunnel.inject("balance_overload", component="YM", pct=140.0)
        with pytest.raises(Exception, match="YM at 1[34]\\d% of capacity"):
            rig.acquire_stream(0.05, 1000.0)
        rig.close()


@pytest.mark.parametrize("path", ["stream", "modbus window"])
@pytest.mark.parametrize(
    "fault, words",
    [
        ("nan_readings", "bridge_NF is not finite"),
        ("frozen_readings", r"bridge_NF reads .* on all \d+ samples"),
    ],
)
def test_fast_balance_samples_with_bad_readings_are_a_rig_fault(path, fault, words):
    """A failed or frozen conditioner is a rig fault on the high-rate acquisition too, as
    on every other one: its samples are never handed on as a measurement."""
    stream = path == "stream"
    with serve_in_background(RIG, port=0, stream_pty=stream, truth=linear_truth, speed=1) as h:
        link = {"stream_port": h.stream_pty} if stream else {}
        rig = open_rig(RIG, port=h.port, timeout=2.0, **link)
        assert rig.acquire_stream(0.05, 1000.0).sizes["sample"] == 50
        h.tunnel.inject(fault)
        with pytest.raises(RigFault, match=f"bad readings from the rig: {words}"):
            rig.acquire_stream(0.05, 1000.0)
        rig.close()
