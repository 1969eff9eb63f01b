"""Rig faults a campaign must survive: a failed or frozen sensor stops the run safely and
leaves the folder resumable, over the real links (Modbus TCP and Modbus RTU on a pty).

The defect these tests pin: a balance bridge or a qbar transducer that read NaN made every
later point of the campaign NaN, reduced and marked done (``status complete``): the tunnel
time was spent, the points were worthless and a resume would never take them again. A
frozen conditioner (the same value on every sample) gave points that looked right and were
wrong. Both are rig faults now: the safe sequence, a ``fault`` event, exit 3, and the step
taken again on resume.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import signal
import sqlite3
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import fast_rig_text
from test_campaign import SMALL, fast_rig, steps_table, truth, write_campaign

import tunnelsid as ts
from tunnelsid.campaign import run_campaign
from tunnelsid.errors import RigFault
from tunnelsid.rig import open_rig, serve_in_background
from tunnelsid.rig.base import reading_problem
from tunnelsid.rig.config import load_rig_file

REPO = Path(__file__).resolve().parents[1]
CLIENT_RIG = REPO / "rigs" / "sim-modbus.toml"  # same balance and model as rigs/sim.toml


@contextlib.contextmanager
def served(tmp_path: Path, transport: str):
    """The simulated tunnel served on ``transport`` and a function opening a link to it."""
    rig = tmp_path / "served.toml"
    rig.write_text(fast_rig_text(), encoding="utf-8")
    pty = transport == "rtu-pty"
    handle = serve_in_background(rig, port=0, truth=truth, speed=50.0, rtu_pty=pty)

    def link():
        if pty:
            return open_rig(CLIENT_RIG, kind="modbus-rtu", serial_port=handle.rtu_pty, timeout=3.0)
        return open_rig(CLIENT_RIG, port=handle.port, timeout=3.0, retries=2, backoff=0.01)

    try:
        yield handle, link
    finally:
        handle.stop()


def _client_campaign(tmp_path: Path, name: str) -> tuple[Path, Path]:
    """The small campaign, with its tares, run by ``tunnelsid run`` over the served rig
    (``CLIENT_RIG``), and its output folder."""
    campaign = write_campaign(
        tmp_path,
        SMALL,
        campaign=f'name = "{name}"\nrig = "{CLIENT_RIG}"',
        tares="alpha = [-4.0, 12.0]",
    )
    return campaign, tmp_path / "out"


def inject_after(rig, n: int, inject) -> object:
    """Call ``inject()`` right after the ``n``-th wind-on set of ``rig`` (the rig itself,
    so the campaign's settle rule and everything else stay the real rig's)."""
    real, count = rig.set, [0]

    def set_(setpoints):
        status = real(setpoints)
        if setpoints.get("qbar", 0) > 0:
            count[0] += 1
            if count[0] == n:
                inject()
        return status

    rig.set = set_
    return rig


@pytest.mark.network
@pytest.mark.parametrize(
    "transport, fault, channel, words",
    [
        ("tcp", "nan_readings", "bridge_NF", "bridge_NF is not finite"),
        ("rtu-pty", "nan_readings", "bridge_NF", "bridge_NF is not finite"),
        ("tcp", "frozen_readings", "bridge_NF", "bridge_NF reads"),
        ("tcp", "frozen_readings", "qbar", "qbar reads"),  # the rig file's documented example
    ],
)
def test_a_failed_or_frozen_sensor_stops_the_campaign_safely_and_resume_retakes_the_point(
    tmp_path, transport, fault, channel, words
):
    campaign = write_campaign(tmp_path, SMALL, tares="alpha = [-4.0, 12.0]")
    out = tmp_path / "out"
    with served(tmp_path, transport) as (handle, link):
        rig = inject_after(link(), 3, lambda: handle.tunnel.inject(fault, channel=channel))
        with pytest.raises(RigFault, match=words):
            run_campaign(campaign, out, rig=rig, progress=False)
        rig.close()  # a rig passed in stays open: ours, to close (a pty is locked while open)
        commands = handle.tunnel.commands  # the safe sequence ran: safe attitude, wind off
        assert commands["qbar"] == 0.0 and commands["alpha"] == 0.0
        events = [json.loads(line) for line in (out / "events.log").read_text().splitlines()]
        faults = [e for e in events if e["kind"] == "fault"]
        assert len(faults) == 1 and words in faults[0]["message"]
        safe = faults[0]["detail"]["safe_sequence"]
        if channel == "qbar":  # wind off commanded, which the frozen transducer cannot confirm
            assert safe.startswith("failed: RigFault: did not settle") and "qbar at" in safe
        else:
            assert safe == "done"
        partial = ts.load(out)
        assert 0 < partial.sizes["point"] < len(SMALL)
        assert np.isfinite(partial.CL.values).all()  # no worthless point was stored
        handle.tunnel.clear()  # the operator mends the sensor, then resumes
        with link() as rig:
            result = run_campaign(campaign, out, resume=True, rig=rig, progress=False)
    assert result.status == "complete"
    ds = ts.load(out)
    assert sorted(ds.run_order.values.tolist()) == SMALL.run_order.tolist()
    assert np.isfinite(ds.CL.values).all() and np.isfinite(ds.CD.values).all()
    steps = steps_table(out)
    assert (steps.acquisitions == 1).all() and (steps.attempts == 2).sum() == 1


def test_a_readback_that_is_not_a_number_is_named_when_the_rig_does_not_settle():
    rig = fast_rig(nan_readings={"channel": "alpha"})
    with pytest.raises(RigFault, match=r"alpha at nan deg, commanded 4 deg \(the readback is not"):
        rig.set({"alpha": 4.0}).wait(timeout=0.5)


def test_samples_lost_on_the_link_are_no_fault_but_all_lost_is():
    cfg = load_rig_file(REPO / "rigs" / "sim.toml")
    rng = np.random.default_rng(0)
    n = 40
    data = {"time": np.arange(n) * 0.01, "sweep": np.zeros(n), "qbar": 800 + rng.normal(0, 1, n)}
    for c in ("NF", "AF", "SF", "RM", "PM", "YM"):
        data[f"bridge_{c}"] = 0.1 + rng.normal(0, 4e-4, n)
    lost = {k: v.copy() for k, v in data.items()}
    for k in lost:
        if k not in ("time", "sweep"):
            lost[k][5:9] = np.nan  # a ring-buffer overrun: whole rows lost, time base kept
    assert reading_problem(data, cfg) is None and reading_problem(lost, cfg) is None
    gone = {k: (v if k in ("time", "sweep") else np.full(n, np.nan)) for k, v in data.items()}
    assert "all 40 samples lost" in reading_problem(gone, cfg)
    one = {**data, "qbar": np.where(np.arange(n) == 7, np.inf, data["qbar"])}
    assert "qbar is not finite (NaN or inf) on 1 of 40" in reading_problem(one, cfg)


def test_a_channel_is_frozen_only_where_the_rig_file_gives_it_noise():
    """A channel that reads one value on every sample is a frozen sensor where the rig
    file describes its noise (the bridges, the axes, qbar, T0, T_balance, p0), and is
    legitimately constant where it gives none, or a noise finer than the float32 the
    samples travel in."""
    cfg = load_rig_file(REPO / "rigs" / "sim.toml")
    rng = np.random.default_rng(1)
    n = 40
    data = {"time": np.arange(n) * 0.01, "sweep": np.zeros(n)}
    noise = {"qbar": 0.2, "T0": 0.02, "T_balance": 0.02, "p0": 2.0, "alpha": 0.003}
    level = {"qbar": 800.0, "T0": 293.0, "T_balance": 293.0, "p0": 101325.0, "alpha": 4.0}
    for name, sigma in noise.items():
        data[name] = level[name] + rng.normal(0.0, sigma, n)
    for c in ("NF", "AF", "SF", "RM", "PM", "YM"):
        data[f"bridge_{c}"] = 0.1 + rng.normal(0, 4e-4, n)
    assert reading_problem(data, cfg) is None
    for name, units in (("qbar", "Pa"), ("T0", "K"), ("p0", "Pa"), ("alpha", "deg")):
        frozen = {**data, name: np.full(n, data[name][0])}
        assert f"{name} reads {data[name][0]:.7g} {units} on all 40 samples" in reading_problem(
            frozen, cfg
        )
    raw = tomllib.loads((REPO / "rigs" / "sim.toml").read_text(encoding="utf-8"))
    raw["flow"].update(noise_qbar=0.0, noise_T=0.0, noise_p0=1e-4)  # p0: below float32's step
    quiet = load_rig_file(raw)
    still = {**data, "qbar": np.zeros(n), "T0": np.full(n, 293.15), "p0": np.full(n, 101325.0)}
    assert reading_problem(still, quiet) is None
    assert "qbar reads 0 Pa" in reading_problem(still, cfg)
    # a rig file that states no noise for them (a real rig's: a PT100 transmitter held
    # between updates, a stationary encoder) is never judged by the simulator's defaults
    for key in ("noise_qbar", "noise_T", "noise_p0"):
        del raw["flow"][key]
    del raw["axes"]["alpha"]["noise"]
    unstated = load_rig_file(raw)
    assert unstated.flow["noise_T"] > 0 and unstated.axes["alpha"].noise > 0  # the defaults
    held = {**still, "alpha": np.full(n, 4.0)}
    assert reading_problem(held, unstated) is None
    assert "bridge_NF reads" in reading_problem({**held, "bridge_NF": np.full(n, 0.1)}, unstated)


def test_the_simulators_frozen_flow_channels_are_rig_faults_and_quiet_ones_are_not():
    """The documented ``frozen_readings = {channel = "qbar"}`` (or T0) fault stops an
    acquisition; a simulated tunnel whose flow channels have no noise acquires at wind off
    (qbar exactly 0, T0 and p0 constant) without a fault."""
    for channel, units in (("qbar", "Pa"), ("T0", "K")):
        rig = fast_rig(frozen_readings={"channel": channel})
        with pytest.raises(
            RigFault, match=f"bad readings from the rig: {channel} reads .* {units}"
        ):
            rig.acquire(0.2, 250.0)
        rig.close()
    raw = tomllib.loads(fast_rig_text())
    raw["flow"].update(noise_qbar=0.0, turbulence=0.0, noise_T=0.0, noise_p0=0.0, heating=0.0)
    rig = open_rig(raw, truth=truth)
    ds = rig.acquire(0.2, 250.0)
    assert np.all(ds.qbar.values == 0.0) and np.ptp(ds.p0.values) == 0.0
    rig.close()


@pytest.mark.network
@pytest.mark.parametrize(
    "raw_error, words",
    [
        (OSError(errno.ENOSPC, "No space left on device"), "No space left on device"),
        (RuntimeError("NetCDF: HDF error"), "NetCDF: HDF error"),  # netCDF-C on a full disk
    ],
)
def test_a_disk_that_fills_mid_run_still_makes_the_served_tunnel_safe(
    tmp_path, monkeypatch, capsys, raw_error, words
):
    """A full disk refuses everything at once: the raw file, the journal, the event log.
    The safe sequence must run all the same (the rig's events of it cannot be recorded:
    they go to stderr), and the exit is 3 naming the write that failed."""
    from tunnelsid.campaign import runner as runner_module
    from tunnelsid.campaign.journal import Journal
    from tunnelsid.cli import main

    real_raw, real_tx, full = runner_module.write_raw, Journal._tx, []

    def write_raw(ds, path):
        if len([p for p in (tmp_path / "out" / "raw").iterdir()]) == 4:
            full.append(path)  # the disk is full from here on
        if full:
            raise raw_error
        real_raw(ds, path)

    def tx(self, statements):
        if full:
            raise sqlite3.OperationalError("database or disk is full")
        real_tx(self, statements)

    campaign, out = _client_campaign(tmp_path, "full")
    with served(tmp_path, "tcp") as (handle, link):
        monkeypatch.setattr(runner_module, "write_raw", write_raw)
        monkeypatch.setattr(Journal, "_tx", tx)
        code = main(["run", str(campaign), "--out", str(out), "--port", str(handle.port)])
        err = capsys.readouterr().err
        assert full and code == 3, err
        assert "writing the campaign folder failed" in err and words in err
        assert "safe sequence done" in err
        commands = handle.tunnel.commands
        assert commands["qbar"] == 0.0 and commands["alpha"] == 0.0 and commands["beta"] == 0.0
        monkeypatch.setattr(runner_module, "write_raw", real_raw)  # space freed: resume
        monkeypatch.setattr(Journal, "_tx", real_tx)
        with link() as rig:
            result = run_campaign(campaign, out, resume=True, rig=rig, progress=False)
    assert result.status == "complete"
    assert sorted(ts.load(out).run_order.values.tolist()) == SMALL.run_order.tolist()
    assert (steps_table(out).acquisitions == 1).all()


@pytest.mark.network
def test_a_stop_signal_during_a_write_of_the_folder_waits_for_the_write(
    tmp_path, monkeypatch, capsys
):
    """A SIGTERM raised inside the netCDF writer left its lock held: the clean-up waited on
    it for ever, the wind on. A stop signal now acts at once only while the run waits on the
    rig; one that comes during a write of the folder stops the run right after the write
    (the step's samples kept and recorded, not taken again)."""
    from tunnelsid.campaign import runner as runner_module
    from tunnelsid.cli import main

    real_raw, written = runner_module.write_raw, []

    def write_raw(ds, path):
        written.append(path)
        if len(written) == 4:
            os.kill(os.getpid(), signal.SIGTERM)  # arrives as the write begins
        real_raw(ds, path)

    campaign, out = _client_campaign(tmp_path, "sig")
    with served(tmp_path, "tcp") as (handle, link):
        monkeypatch.setattr(runner_module, "write_raw", write_raw)
        code = main(["run", str(campaign), "--out", str(out), "--port", str(handle.port)])
        err = capsys.readouterr().err
        assert code == 3 and "stopped by SIGTERM" in err and "safe sequence done" in err, err
        commands = handle.tunnel.commands
        assert commands["qbar"] == 0.0 and commands["alpha"] == 0.0
        steps = steps_table(out)
        interrupted = steps[steps.raw == f"raw/{written[3].name}"]
        assert len(interrupted) == 1 and interrupted.state.iloc[0] in ("acquired", "reduced")
        assert len(written) == 4  # and nothing was taken after it
        monkeypatch.setattr(runner_module, "write_raw", real_raw)
        with link() as rig:
            result = run_campaign(campaign, out, resume=True, rig=rig, progress=False)
    assert result.status == "complete"
    steps = steps_table(out)
    assert (steps.acquisitions == 1).all() and (steps.attempts == 1).all()  # none taken twice
