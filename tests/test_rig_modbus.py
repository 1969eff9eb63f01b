"""The Modbus driver against the simulated tunnel served on 127.0.0.1 (real sockets)."""

from __future__ import annotations

import json
import shutil
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tunnelsid.errors import RigFault, SafetyAbort
from tunnelsid.rig import open_rig, serve_in_background

sys.path.insert(0, str(Path(__file__).parent))
from test_rig_sim import expected_loads, linear_truth  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RIG = REPO / "rigs" / "sim-modbus.toml"
pytestmark = pytest.mark.network


@pytest.fixture
def served():
    h = serve_in_background(RIG, port=0, truth=linear_truth, speed=50, seed=5)
    yield h
    h.stop()


@pytest.fixture
def rig(served):
    # a generous timeout: the server shares two cores with the whole test run
    r = open_rig(RIG, port=served.port, timeout=3.0, retries=1, backoff=0.01)
    yield r
    r.close()


def test_set_settle_acquire_over_tcp_reproduces_the_balance_physics(rig):
    rig.set({"alpha": 5.0, "beta": -2.0, "de": 4.0, "qbar": 900.0}).wait()
    ds = rig.acquire(0.4, 500.0)
    assert ds.sizes["sample"] == 200 and ds.attrs["dropped"] == 0
    assert np.allclose(np.diff(ds["time"].values), 1 / 500.0, atol=1e-9)
    assert abs(float(ds["alpha"].mean()) - 5.0) < 0.02
    q = float(ds["qbar"].mean())
    loads = rig.safety.loads({k: ds[k].values for k in ds.data_vars}).mean(axis=0)
    want = expected_loads(rig.config, 5.0, -2.0, 4.0, q)
    cap = np.asarray(rig.config.balance["capacity"])
    assert np.all(np.abs(loads - want) < 0.01 * np.abs(want) + 0.002 * cap), (loads, want)
    assert float(ds["sweep"][0]) == 1.0


def test_every_setpoint_is_verified_by_reading_it_back(rig, served, monkeypatch):
    plc = served.server.plc
    real = plc.write_holding

    def sloppy(address, words):  # a PLC that stores something else than what was written
        rc = real(address, words)
        plc.holding[address] ^= 0x0100
        return rc

    monkeypatch.setattr(plc, "write_holding", sloppy)
    with pytest.raises(RigFault, match="readback mismatch"):
        rig.set({"alpha": 2.0})


def test_a_write_whose_reply_is_lost_is_not_sent_again_after_the_reconnect(
    rig, served, monkeypatch
):
    from pymodbus.exceptions import ConnectionException

    plc = served.server.plc
    writes = []
    real_write = plc.write_holding
    monkeypatch.setattr(plc, "write_holding", lambda a, w: writes.append(a) or real_write(a, w))
    client = rig.client
    real_client_write = client.readwrite_registers

    def lost_reply(**kw):
        real_client_write(**kw)  # lands on the server...
        raise ConnectionException("connection reset")  # ...but the reply never arrives

    monkeypatch.setattr(client, "readwrite_registers", lost_reply)
    rig.set({"alpha": 3.0})
    assert writes.count(0) == 1  # alpha written exactly once
    assert rig.reconnects == 1
    rig.set({"alpha": 3.0}).wait()


def test_modbus_exception_replies_are_rig_faults_naming_the_code(rig, served):
    served.tunnel.inject("modbus_exception", code=4)
    with pytest.raises(RigFault, match="exception 4 \\(server device failure\\)"):
        rig.read()
    served.tunnel.clear()
    assert "alpha" in rig.read()


def test_a_silent_peer_costs_timeout_times_tries_then_a_clear_fault(served):
    rig = open_rig(RIG, port=served.port, timeout=0.2, retries=1, backoff=0.01)
    served.tunnel.inject("silent_peer")
    t0 = time.monotonic()
    with pytest.raises(RigFault, match="no answer .* after 2 tries"):
        rig.read()
    assert 0.4 <= time.monotonic() - t0 < 3.0  # timeout x (retries + 1), plus the backoff
    served.tunnel.clear()
    rig.close()
    with open_rig(RIG, port=served.port) as again:
        assert "alpha" in again.read()


def test_server_restart_and_dropped_connection_are_recovered_by_reconnect(rig, served):
    rig.set({"alpha": 1.0}).wait()
    served.restart()
    assert abs(rig.read()["alpha"] - 1.0) < 0.05
    assert rig.reconnects >= 1
    served.tunnel.inject("drop_connection")
    time.sleep(0.1)
    with pytest.raises(RigFault, match="no answer"):
        rig.read()
    served.tunnel.clear()
    time.sleep(0.1)
    assert abs(rig.read()["alpha"] - 1.0) < 0.05


def test_tunnel_faults_over_modbus_stuck_actuator_qbar_loss_overload(rig, served):
    served.tunnel.inject("stuck_actuator", axis="beta")
    with pytest.raises(RigFault, match="beta.*stuck actuator"):
        rig.set({"beta": 3.0}).wait(timeout=3.0)
    served.tunnel.clear()
    rig.set({"beta": 0.0, "qbar": 500.0}).wait()
    served.tunnel.inject("loss_of_qbar")
    with pytest.raises(RigFault, match="loss of dynamic pressure"):
        rig.acquire(0.2, 200.0)
    served.tunnel.clear()
    rig.set({"qbar": 500.0}).wait()
    served.tunnel.inject("balance_overload", component="NF", pct=120)
    with pytest.raises(SafetyAbort, match="NF at 1[12]\\d% of capacity.*safe sequence run"):
        rig.acquire(0.1, 500.0)
    assert [e["kind"] for e in rig.events][-2:] == ["trip", "safe"]
    assert rig.read()["qbar"] < 6.0


def test_the_plc_refuses_out_of_limit_setpoints_itself(served):
    from pymodbus.client import ModbusTcpClient

    c = ModbusTcpClient("127.0.0.1", port=served.port, timeout=1)
    assert c.connect()
    regs = c.convert_to_registers(45.0, c.DATATYPE.FLOAT32)
    resp = c.write_registers(0, regs, device_id=1)
    assert resp.isError() and resp.exception_code == 3
    c.close()
    assert served.tunnel.commands["alpha"] == 0.0


def test_modbus_rtu_over_a_tcp_socket(tmp_path):
    with serve_in_background(RIG, port=0, framer="rtu", truth=linear_truth, speed=50) as h:
        rig = open_rig(
            RIG, kind="modbus-rtu", serial_port=f"socket://127.0.0.1:{h.port}", timeout=3.0
        )
        rig.set({"alpha": 2.0}).wait()
        ds = rig.acquire(0.1, 200.0)
        assert abs(float(ds["alpha"].mean()) - 2.0) < 0.02
        rig.close()


def test_dynamic_mode_over_modbus_follows_a_forced_oscillation(rig):
    t = np.arange(0, 2.0, 0.005)
    alpha = 8.0 + 4.0 * np.sin(2 * np.pi * 1.5 * t)
    ds = rig.move({"time": t, "alpha": alpha}, rate=200.0)
    assert ds.sizes["sample"] == 400  # 0 .. 1.995 s at 200 Hz
    want = 8.0 + 4.0 * np.sin(2 * np.pi * 1.5 * (ds["time"].values - ds["time"].values[0]))
    err = (ds["alpha"].values - want)[40:]  # after the start transient (velocity step), 0.2 s
    assert np.sqrt(np.mean(err**2)) < 0.05
    peak_rate = 4.0 * 2 * np.pi * 1.5
    assert abs(float(np.max(ds["alpha_dot"][40:])) - peak_rate) < 0.05 * peak_rate
    with pytest.raises(SafetyAbort, match="rate"):
        rig.move({"time": t, "alpha": 8.0 + 4.0 * np.sin(2 * np.pi * 8.0 * t)})


# ---------------------------------------------------------------- independent peers


def _mbap(tid: int, pdu: bytes, unit: int = 1) -> bytes:
    return struct.pack(">HHHB", tid, 0, len(pdu) + 1, unit) + pdu


def _exchange(sock: socket.socket, frame: bytes) -> bytes:
    sock.sendall(frame)
    head = sock.recv(7, socket.MSG_WAITALL)
    (length,) = struct.unpack(">H", head[4:6])
    return head + sock.recv(length - 1, socket.MSG_WAITALL)


def test_modbus_tcp_frames_built_byte_by_byte(served):
    with socket.create_connection(("127.0.0.1", served.port), timeout=2) as s:
        # FC16: write alpha = 4.5 deg (float32, big-endian words) to holding 0..1
        value = struct.pack(">f", 4.5)
        pdu = struct.pack(">BHHB", 16, 0, 2, 4) + value
        reply = _exchange(s, _mbap(7, pdu))
        assert reply[:2] == b"\x00\x07" and reply[7] == 16
        assert struct.unpack(">HH", reply[8:12]) == (0, 2)
        # FC3: read it back from the holding registers
        reply = _exchange(s, _mbap(8, struct.pack(">BHH", 3, 0, 2)))
        assert reply[7] == 3 and reply[8] == 4 and struct.unpack(">f", reply[9:13])[0] == 4.5
        # FC4: the alpha readback (input 0..1) moves towards it
        time.sleep(0.2)
        reply = _exchange(s, _mbap(9, struct.pack(">BHH", 4, 0, 2)))
        assert reply[7] == 4 and 0.5 < struct.unpack(">f", reply[9:13])[0] < 6.0
        # an illegal address gives exception 2
        reply = _exchange(s, _mbap(10, struct.pack(">BHH", 4, 990, 20)))
        assert reply[7] == 0x84 and reply[8] == 2


@pytest.mark.skipif(shutil.which("mbpoll") is None, reason="mbpoll (Debian) not installed")
def test_mbpoll_reads_and_writes_the_simulated_rig(served):
    base = ["mbpoll", "-m", "tcp", "-p", str(served.port), "-a", "1", "-0", "-B", "-1", "-o", "2"]
    out = subprocess.run(
        [*base, "-t", "4:float", "-r", "0", "127.0.0.1", "3.25"],
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert served.tunnel.commands["alpha"] == 3.25
    time.sleep(0.3)
    out = subprocess.run(
        [*base, "-t", "3:float", "-r", "0", "-c", "1", "127.0.0.1"],
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    line = [x for x in out.stdout.splitlines() if x.startswith("[0]")][0]
    assert abs(float(line.split(":")[1]) - 3.25) < 0.1
    out = subprocess.run(  # a write outside the limits: the PLC answers exception 3
        [*base, "-t", "4:float", "-r", "0", "127.0.0.1", "45"],
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert out.returncode != 0 and served.tunnel.commands["alpha"] == 3.25


def test_rig_serve_command_serves_until_stopped():
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tunnelsid.cli",
            "rig",
            "serve",
            str(RIG),
            "--port",
            "0",
            "--json",
            "--duration",
            "20",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        info = json.loads(proc.stdout.readline())
        assert info["host"] == "127.0.0.1" and info["port"] > 0
        rig = open_rig(RIG, port=info["port"])
        assert abs(rig.read()["alpha"]) < 0.05
        rig.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_little_endian_word_order_end_to_end(tmp_path):
    text = RIG.read_text().replace('word_order = "big"', 'word_order = "little"')
    path = tmp_path / "cdab.toml"
    path.write_text(text)
    with serve_in_background(path, port=0, truth=linear_truth, speed=50) as h:
        rig = open_rig(path, port=h.port)
        rig.set({"alpha": 7.5}).wait()
        v = rig.read()
        assert abs(v["alpha"] - 7.5) < 0.05 and "cmd_ack" not in v
        from pymodbus.client import ModbusTcpClient

        c = ModbusTcpClient("127.0.0.1", port=h.port)
        c.connect()
        words = c.read_holding_registers(0, count=2, device_id=1).registers
        assert c.convert_from_registers(words, c.DATATYPE.FLOAT32, word_order="little") == 7.5
        c.close()
        rig.close()


def test_samples_lost_in_an_overrun_ring_are_counted_and_keep_the_time_base():
    with serve_in_background(RIG, port=0, truth=linear_truth, speed=50, buffer=300) as h:
        rig = open_rig(RIG, port=h.port, timeout=3.0)
        ds = rig.acquire(2.0, 1000.0)  # 50 000 samples/s of wall time: more than a link reads
        lost = int(ds.attrs["dropped"])
        assert ds.sizes["sample"] == 2000 and lost > 0
        assert int(np.isnan(ds["bridge_NF"].values).sum()) == lost
        assert np.allclose(np.diff(ds["time"].values), 1e-3)
        rig.close()


def test_a_custom_register_map_with_scaled_int16_readbacks_and_bits(tmp_path):
    text = RIG.read_text()
    old = 'name = "alpha"\ntable = "input"\naddress = 0\ntype = "float32"\n'
    assert old in text
    path = tmp_path / "int16.toml"
    path.write_text(
        text.replace(
            old, 'name = "alpha"\ntable = "input"\naddress = 60\ntype = "int16"\nscale = 0.01\n'
        )
    )
    with serve_in_background(path, port=0, truth=linear_truth, speed=50) as h:
        rig = open_rig(path, port=h.port)
        rig.set({"alpha": -3.21, "qbar": 400.0})
        assert rig.read_bits()["moving"] is True
        rig.set({"alpha": -3.21, "qbar": 400.0}).wait()
        assert abs(rig.read()["alpha"] + 3.21) <= 0.01 + 0.01  # int16 counts of 0.01 deg
        from pymodbus.client import ModbusTcpClient

        c = ModbusTcpClient("127.0.0.1", port=h.port)
        c.connect()
        raw = c.read_input_registers(60, count=1, device_id=1).registers[0]
        assert abs(c.convert_from_registers([raw], c.DATATYPE.INT16) + 321) <= 2
        c.close()
        rig.safe().wait()  # through the safe coil
        assert rig.read()["qbar"] < 6.0 and rig.read_bits()["safe"] is False
        rig.close()
