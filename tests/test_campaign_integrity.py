"""Nothing lost, ever: the journal is checked against the folder, one process per folder,
and every way a run can stop leaves the tunnel safe and the folder resumable.

The defects these tests pin: a journal emptied to 0 bytes or rolled back by a lost ``-wal``
file made ``run --resume`` start over and overwrite measured points; two processes could run
one folder; SIGTERM, a full disk or a bug left the tunnel at its last attitude with the wind
on. Stops are tested on the simulated tunnel served over Modbus TCP (loopback).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import fast_rig_text
from test_campaign import SMALL, fast_rig, steps_table, truth, write_campaign

import tunnelsid as ts
from tunnelsid.campaign import reduce_campaign, run_campaign
from tunnelsid.campaign import runner as runner_module
from tunnelsid.campaign.folder import FolderLock, folder_report, raw_name
from tunnelsid.campaign.journal import SCHEMA_VERSION, file_sha256
from tunnelsid.cli import main
from tunnelsid.errors import BadInput, RigFault
from tunnelsid.outputs import temp_prefix

REPO = Path(__file__).resolve().parents[1]
CLIENT_RIG = REPO / "rigs" / "sim-modbus.toml"  # same balance and model as rigs/sim.toml


class Interrupt:
    """Raises ``exc`` right after the ``n``-th wind-on set (test double around a rig)."""

    def __init__(self, rig, n, exc=None, before=None):
        self.rig, self.n, self.exc, self.before, self.count = rig, n, exc, before, 0

    def set(self, setpoints):
        status = self.rig.set(setpoints)
        if setpoints.get("qbar", 0) > 0:
            self.count += 1
            if self.count == self.n:
                if self.before:
                    self.before()
                if self.exc:
                    raise self.exc
        return status

    def __getattr__(self, name):
        return getattr(self.rig, name)


def _digests(out: Path) -> dict[str, str]:
    return {p.name: file_sha256(p) for p in sorted((out / "raw").iterdir())}


def _half_run(tmp_path: Path, before=None) -> tuple[Path, Path]:
    """A campaign stopped by a rig fault after two of its five points."""
    campaign = write_campaign(tmp_path, SMALL, tares="alpha = [-4.0, 12.0]")
    out = tmp_path / "out"
    with pytest.raises(RigFault):
        run_campaign(
            campaign,
            out,
            rig=Interrupt(fast_rig(), 3, RigFault("injected"), before=before),
            progress=False,
        )
    assert 0 < ts.load(out).sizes["point"] < len(SMALL)
    return campaign, out


def _resume_cli(campaign: Path, out: Path, capsys) -> tuple[int, str]:
    rig = campaign.with_name("fast.toml")
    rig.write_text(fast_rig_text(), encoding="utf-8")
    code = main(["run", str(campaign), "--out", str(out), "--resume", "--rig", str(rig)])
    return code, capsys.readouterr().err


# ------------------------------------------------------------------ the journal is checked


def test_a_journal_emptied_to_zero_bytes_is_refused_and_no_raw_file_is_touched(tmp_path, capsys):
    campaign, out = _half_run(tmp_path)
    before = _digests(out)
    points = file_sha256(out / "points.nc")
    (out / "journal.sqlite").write_bytes(b"")
    code, err = _resume_cli(campaign, out, capsys)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "journal.sqlite" in err and "0 bytes" in err
    assert _digests(out) == before and file_sha256(out / "points.nc") == points


@pytest.mark.parametrize(
    "key, value",
    [
        ("factors", '"alpha"'),  # a name where a list of names goes
        ("augment_rounds", '"two"'),
        ("ranges", "[-4, 12]"),
        ("candidates", '{"alpha": 1}'),
        ("candidates", "[[1.0, 2.0, 3.0]]"),  # a row of three numbers for two factors
        ("schema_version", '"x"'),
    ],
)
def test_a_journal_meta_value_of_the_wrong_type_is_refused_naming_the_key(
    tmp_path, capsys, key, value
):
    """A meta value edited by hand to the wrong type was an internal error (exit 1, a
    traceback's last line) on resume; it is bad input, one line naming the journal, the
    key and the value, and nothing is taken or written."""
    campaign, out = _half_run(tmp_path)
    db = sqlite3.connect(out / "journal.sqlite")
    with db:
        db.execute("UPDATE meta SET value = ? WHERE key = ?", (value, key))
    db.close()
    before, points = _digests(out), file_sha256(out / "points.nc")
    code, err = _resume_cli(campaign, out, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert _digests(out) == before and file_sha256(out / "points.nc") == points
    if value.startswith("[["):  # the type is right, the shape is not: the run says so
        assert "journal.sqlite: meta candidates holds the row [1.0, 2.0, 3.0]" in err, err
        return
    assert f"journal.sqlite: meta {key} = {value}: expected" in err, err
    assert main(["check", str(out)]) == 2  # `tunnelsid check` says the same
    assert f"meta {key} = {value}" in capsys.readouterr().err


def test_a_garbage_points_table_is_kept_aside_and_rebuilt_from_the_journal(tmp_path, capsys):
    """points.nc is derived (the journal's reduced rows, the raw files): an unreadable one
    made resume refuse a folder it can rebuild. `tunnelsid check` says a resume mends it,
    the resume renames it to points.unreadable-<UTC time>.nc (never deleted), writes
    points.nc again before the tunnel moves, records a repair event and finishes; no point
    is taken again."""
    campaign, out = _half_run(tmp_path)
    n_before = len(steps_table(out).query("kind == 'data' and state == 'reduced'"))
    garbage = b"\x89HDF\r\n\x1a\n" + b"\x00cut short by a bad copy" * 10
    (out / "points.nc").write_bytes(garbage)
    assert main(["check", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["status"] == "resumable" and report["problems"] == []
    assert "unreadable point table" in report["repairs"][0] and "--resume" in report["repairs"][0]
    code, err = _resume_cli(campaign, out, capsys)
    assert code == 0, err
    aside = sorted(out.glob("points.unreadable-*.nc"))
    assert len(aside) == 1 and aside[0].read_bytes() == garbage
    assert sorted(ts.load(out).run_order.values.tolist()) == SMALL.run_order.tolist()
    events = [json.loads(line) for line in (out / "events.log").read_text().splitlines()]
    repairs = [e for e in events if e["kind"] == "repair"]
    assert len(repairs) == 1 and aside[0].name in repairs[0]["message"]
    steps = steps_table(out)
    assert (steps.acquisitions == 1).all() and n_before > 0
    assert folder_report(out)["status"] == "complete"


def test_a_lost_wal_file_is_refused_naming_what_disagrees(tmp_path, capsys):
    """The main file alone, copied while the run held its transactions in the WAL, is what
    a lost -wal file leaves: a journal older than the raw files and points.nc."""
    snapshot = tmp_path / "main-only.sqlite"

    def copy_main_file():
        shutil.copyfile(tmp_path / "out" / "journal.sqlite", snapshot)

    campaign, out = _half_run(tmp_path, before=copy_main_file)
    before = _digests(out)
    for suffix in ("-wal", "-shm"):
        (out / f"journal.sqlite{suffix}").unlink(missing_ok=True)
    shutil.copyfile(snapshot, out / "journal.sqlite")
    code, err = _resume_cli(campaign, out, capsys)
    assert code == 2 and "Traceback" not in err
    assert "raw" in err or "points.nc" in err  # names what the journal disagrees with
    assert "refusing to resume" in err
    assert _digests(out) == before


def test_a_raw_file_that_differs_from_its_recorded_checksum_is_refused(tmp_path, capsys):
    campaign, out = _half_run(tmp_path)
    raws = sorted((out / "raw").iterdir())
    shutil.copyfile(raws[0], raws[1])  # another step's samples in place of these
    code, err = _resume_cli(campaign, out, capsys)
    assert code == 2 and f"raw/{raws[1].name}" in err and "differs" in err
    report = folder_report(out)
    assert report["status"] == "inconsistent" and len(report["problems"]) == 1
    assert main(["reduce", str(out)]) == 2  # the re-reduction, in the same words, as itself
    err = capsys.readouterr().err.strip()
    assert err.startswith("tunnelsid reduce: error: reduce: the journal") and "differs" in err
    assert err.endswith(f"refusing to re-reduce: see tunnelsid check {out}")


def test_a_missing_raw_file_of_an_acquired_step_is_refused(tmp_path, capsys):
    campaign, out = _half_run(tmp_path)
    victim = sorted((out / "raw").iterdir())[2]
    victim.unlink()
    code, err = _resume_cli(campaign, out, capsys)
    assert code == 2 and victim.name in err and "missing" in err


def test_a_journal_that_is_not_sqlite_is_refused(tmp_path, capsys):
    campaign, out = _half_run(tmp_path)
    (out / "journal.sqlite").write_bytes(b"\x00garbage" * 100)
    for suffix in ("-wal", "-shm"):
        (out / f"journal.sqlite{suffix}").unlink(missing_ok=True)
    code, err = _resume_cli(campaign, out, capsys)
    assert code == 2 and "not an SQLite journal" in err
    assert main(["reduce", str(out)]) == 2  # the re-reduction refuses it the same way


def test_a_consistent_folder_resumes_and_the_journal_records_every_checksum(tmp_path):
    campaign, out = _half_run(tmp_path)
    result = run_campaign(campaign, out, resume=True, rig=fast_rig(), progress=False)
    assert result.status == "complete"
    with contextlib.closing(sqlite3.connect(out / "journal.sqlite")) as db:
        rows = db.execute("SELECT raw, raw_sha256 FROM steps").fetchall()
        version = json.loads(
            db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0]
        )
    assert version == SCHEMA_VERSION
    assert all(sha == file_sha256(out / raw) for raw, sha in rows)
    assert not (out / "journal.sqlite-wal").exists() or (
        (out / "journal.sqlite-wal").stat().st_size == 0
    )  # checkpointed at close: the main file alone holds the journal


def test_resume_of_a_missing_folder_is_bad_input(tmp_path, capsys):
    campaign = write_campaign(tmp_path, SMALL)
    code = main(["run", str(campaign), "--out", str(tmp_path / "nowhere"), "--resume"])
    err = capsys.readouterr().err
    assert code == 2 and "no such campaign folder" in err and "nowhere" in err
    assert not (tmp_path / "nowhere").exists()


# ------------------------------------------------------------------ tunnelsid check


def test_check_reports_a_complete_folder_as_json(tmp_path, capsys):
    campaign = write_campaign(tmp_path, SMALL, tares="alpha = [-4.0, 12.0]")
    run_campaign(campaign, tmp_path / "out", rig=fast_rig(), progress=False)
    assert main(["check", str(tmp_path / "out"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["status"] == "complete" and report["problems"] == []
    assert report["points"] == len(SMALL) and report["reduced"]["data"] == len(SMALL)
    assert report["journal"]["schema_version"] == SCHEMA_VERSION
    assert report["locked_by"] is None


def test_check_reports_a_resumable_and_an_inconsistent_folder(tmp_path, capsys):
    campaign, out = _half_run(tmp_path)
    # a kill mid-write leaves the writer's temporary name (tunnelsid.outputs.temp_prefix)
    partial = out / "raw" / f"{temp_prefix(out / raw_name(9))}k1ll.nc"
    partial.write_bytes(b"partial")
    assert main(["check", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["status"] == "resumable"
    assert report["temporary_files"] == [str(partial.relative_to(out))]
    (out / "journal.sqlite").write_bytes(b"")
    assert main(["check", str(out)]) == 2
    captured = capsys.readouterr()
    assert "inconsistent" in captured.out and "0 bytes" in captured.err
    assert main(["check", str(tmp_path / "missing")]) == 2


def test_check_reads_the_point_table_once(tmp_path, monkeypatch):
    """A folder's report opens points.nc once, with a usable journal or an unusable one."""
    import xarray as xr

    campaign, out = _half_run(tmp_path)
    opened = []
    real_open = xr.open_dataset

    def counting_open(path, *args, **kwargs):
        opened.append(Path(path).name)
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(xr, "open_dataset", counting_open)
    assert folder_report(out)["status"] == "resumable" and opened == ["points.nc"]
    (out / "journal.sqlite").write_bytes(b"")
    opened.clear()
    assert folder_report(out)["status"] == "inconsistent" and opened == ["points.nc"]


def test_a_resume_removes_temporary_files_a_kill_left(tmp_path):
    campaign, out = _half_run(tmp_path)
    leftovers = [out / "raw" / f"{temp_prefix(out / raw_name(9))}k1ll.nc"]
    leftovers.append(out / f"{temp_prefix(out / 'points.nc')}k1ll.nc")
    for p in leftovers:
        p.write_bytes(b"partial")
    run_campaign(campaign, out, resume=True, rig=fast_rig(), progress=False)
    assert not any(p.exists() for p in leftovers)
    assert folder_report(out)["temporary_files"] == []


def test_the_temporary_files_of_a_folder_are_removed_with_one_listing_of_it(tmp_path, monkeypatch):
    """remove_partial_writes lists the folder and raw/ once each, however many temporary
    files a crashing loop left (it listed the folder again for every one of them), and
    puts back an old copy that a replacement killed between its renames had set aside."""
    from tunnelsid.campaign.folder import partial_writes, remove_partial_writes

    out = tmp_path / "out"
    (out / "raw").mkdir(parents=True)
    for i in range(300):
        (out / "raw" / f"{temp_prefix(out / raw_name(i))}k1ll.nc").write_bytes(b"partial")
    (out / "points.csv").write_text("a,b\n1,2\n", encoding="utf-8")
    (out / f"{temp_prefix(out / 'points.csv')}k1ll.csv").write_bytes(b"a,")
    (out / f".points.nc.old-{os.getpid()}").write_bytes(b"the points before")
    listed = []
    real = Path.iterdir

    def iterdir(self):
        listed.append(self.name)
        return real(self)

    monkeypatch.setattr(Path, "iterdir", iterdir)
    remove_partial_writes(out)
    monkeypatch.undo()
    assert sorted(listed) == ["out", "raw"]
    assert partial_writes(out) == [] and sorted(p.name for p in out.iterdir()) == [
        "points.csv",
        "points.nc",
        "raw",
    ]
    assert (out / "points.nc").read_bytes() == b"the points before"


# ------------------------------------------------------------------ one process per folder


def test_a_second_process_on_a_locked_folder_gets_exit_2_naming_the_holder(tmp_path):
    campaign, out = _half_run(tmp_path)
    with FolderLock(out):
        proc = subprocess.run(
            [sys.executable, "-m", "tunnelsid.cli", "run", str(campaign), "--out", str(out)]
            + ["--resume"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 2, proc.stderr
        assert f"pid {os.getpid()}" in proc.stderr and len(proc.stderr.splitlines()) == 1
        assert folder_report(out)["status"] == "running"
        with pytest.raises(BadInput, match=f"pid {os.getpid()}"):  # in-process too
            run_campaign(campaign, out, resume=True, rig=fast_rig(), progress=False)
    steps = steps_table(out)
    assert (steps.acquisitions <= 1).all()  # the refused runs took nothing


def test_the_kernel_releases_the_lock_of_a_killed_process(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    code = (
        "import sys, time; from tunnelsid.campaign.folder import FolderLock;"
        f" FolderLock({str(out)!r}).acquire(); print('locked', flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        with pytest.raises(BadInput, match=f"pid {proc.pid}"):
            FolderLock(out).acquire()
    finally:
        proc.kill()
        proc.wait(timeout=30)
    FolderLock(out).acquire().release()  # free again once the holder is gone


# ------------------------------------------------------------------ every stop is safe


@contextlib.contextmanager
def served_tunnel(tmp_path: Path):
    from tunnelsid.rig import serve_in_background

    served = tmp_path / "served.toml"
    served.write_text(fast_rig_text(), encoding="utf-8")
    handle = serve_in_background(served, port=0, truth=truth, speed=50.0)
    try:
        yield handle
    finally:
        handle.stop()


def _modbus_campaign(tmp_path: Path) -> Path:
    return write_campaign(
        tmp_path,
        SMALL,
        campaign=f'name = "stops"\nrig = "{CLIENT_RIG}"',
        tares="alpha = [-4.0, 12.0]",
    )


def _link(handle):
    from tunnelsid.rig import open_rig

    return open_rig(CLIENT_RIG, port=handle.port, timeout=3.0, retries=2, backoff=0.01)


def _assert_safe(handle, out: Path, words: str) -> None:
    """The served tunnel commanded to the safe attitude with the wind off, the stop
    recorded in the journal and the event log."""
    commands = handle.tunnel.commands
    assert commands["qbar"] == 0.0 and commands["alpha"] == 0.0 and commands["beta"] == 0.0
    events = [json.loads(line) for line in (out / "events.log").read_text().splitlines()]
    stops = [e for e in events if e["kind"] == "stop"]
    assert len(stops) == 1 and words in stops[0]["message"], stops
    assert stops[0]["detail"]["safe_sequence"] == "done"


def _finish(campaign: Path, out: Path, handle) -> None:
    result = run_campaign(campaign, out, resume=True, rig=_link(handle), progress=False)
    assert result.status == "complete"
    assert sorted(ts.load(out).run_order.values.tolist()) == SMALL.run_order.tolist()
    assert (steps_table(out).acquisitions == 1).all()  # nothing taken twice


@pytest.mark.network
@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_a_stop_signal_makes_the_served_tunnel_safe_exits_3_and_resumes(tmp_path, signum):
    campaign = _modbus_campaign(tmp_path)
    out = tmp_path / "out"
    with served_tunnel(tmp_path) as handle:
        cmd = [sys.executable, "-m", "tunnelsid.cli", "run", str(campaign), "--out", str(out)]
        cmd += ["--port", str(handle.port), "--json"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        t0 = time.monotonic()
        while proc.poll() is None and time.monotonic() - t0 < 60:
            if handle.tunnel.commands["qbar"] > 0 and _reduced(out) >= 3:
                break
            time.sleep(0.005)
        assert handle.tunnel.commands["qbar"] > 0  # mid-run: wind on
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 3, err
        assert signal.Signals(signum).name in err and "Traceback" not in err
        _assert_safe(handle, out, f"stopped by {signal.Signals(signum).name}")
        _finish(campaign, out, handle)


#: A `tunnelsid run` that sends itself SIGTERM while it plans the campaign (the folder not
#: written yet) or while it reaches the rig.
STARTUP_STOP = """
import os, signal, sys, time
from tunnelsid.campaign import runner
from tunnelsid.cli import main

def stop_here(real, then_work=0.0):
    def call(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(then_work)  # a long optimal-design search goes on after the signal
        return real(*args, **kwargs)
    return call

if sys.argv[1] == "planning":
    runner.load_test_matrix = stop_here(runner.load_test_matrix, then_work=300.0)
elif sys.argv[1] == "reaching the rig":
    runner._Runner._open_rig = stop_here(runner._Runner._open_rig)
else:  # creating the folder: its files written, its journal not yet
    runner.tare_groups = stop_here(runner.tare_groups)
sys.exit(main(sys.argv[2:]))
"""


@pytest.mark.parametrize("where", ["planning", "reaching the rig", "creating the folder"])
def test_a_stop_signal_during_start_up_exits_3_with_nothing_half_written(tmp_path, where):
    """A SIGTERM before the tunnel moves once met the default handler (the process gone,
    exit -15, whatever the folder held). It stops the run as any stop signal does: exit 3
    and one line. One that comes while the campaign is planned or the rig reached stops it
    at once, before the folder is written (the new folder removed; a planning that would
    go on for 300 s more is cut short, within the subprocess's 120 s); one that comes while
    the folder is written stops it once its journal holds the plan (a stop event, every
    step pending, and the resume takes every point once)."""
    campaign = write_campaign(tmp_path, SMALL, tares="alpha = [-4.0, 12.0]")
    out = tmp_path / "out"
    argv = [where, "run", str(campaign), "--out", str(out), "--json"]
    proc = subprocess.run(
        [sys.executable, "-c", STARTUP_STOP, *argv],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    err = proc.stderr.strip()
    assert proc.returncode == 3 and len(err.splitlines()) == 1, err
    assert "stopped by SIGTERM" in err and proc.stdout == ""
    if where != "creating the folder":
        assert "before the tunnel moved" in err and not out.exists()
        return
    assert "resume with --resume" in err
    steps = steps_table(out)
    assert (steps.state == "pending").all() and (steps.attempts == 0).all()
    events = [json.loads(line) for line in (out / "events.log").read_text().splitlines()]
    assert [e["kind"] for e in events] == ["rig-safe", "stop"]  # the safe sequence, then
    assert "stopped by SIGTERM" in events[1]["message"]  # the stop, and nothing else
    result = run_campaign(campaign, out, resume=True, rig=fast_rig(), progress=False)
    assert result.status == "complete" and (steps_table(out).acquisitions == 1).all()


def _reduced(out: Path) -> int:
    """Steps the journal has reduced so far (0 before it exists)."""
    try:
        uri = f"file:{out / 'journal.sqlite'}?mode=ro"
        with contextlib.closing(sqlite3.connect(uri, uri=True)) as db:
            return db.execute("SELECT COUNT(*) FROM steps WHERE state='reduced'").fetchone()[0]
    except sqlite3.Error:
        return 0


@pytest.mark.network
def test_a_full_disk_mid_run_makes_the_served_tunnel_safe_and_exits_3(
    tmp_path, monkeypatch, capsys
):
    campaign = _modbus_campaign(tmp_path)
    out = tmp_path / "out"
    real, calls = runner_module.write_raw, []

    def write_raw(ds, path):
        calls.append(path)
        if len(calls) == 4:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(ds, path)

    with served_tunnel(tmp_path) as handle:
        monkeypatch.setattr(runner_module, "write_raw", write_raw)
        code = main(["run", str(campaign), "--out", str(out), "--port", str(handle.port)])
        err = capsys.readouterr().err
        assert code == 3, err
        assert "writing the campaign folder failed" in err and "No space left" in err
        _assert_safe(handle, out, "No space left on device")
        monkeypatch.setattr(runner_module, "write_raw", real)
        _finish(campaign, out, handle)


@pytest.mark.network
def test_an_unexpected_exception_makes_the_served_tunnel_safe_and_exits_1(
    tmp_path, monkeypatch, capsys
):
    campaign = _modbus_campaign(tmp_path)
    out = tmp_path / "out"
    real, calls = runner_module.run_step_reduction, []

    def reduction(ctx, step, raw):
        calls.append(step.id)
        if len(calls) == 5:
            raise ZeroDivisionError("a bug in the reduction")
        return real(ctx, step, raw)

    with served_tunnel(tmp_path) as handle:
        monkeypatch.setattr(runner_module, "run_step_reduction", reduction)
        code = main(["run", str(campaign), "--out", str(out), "--port", str(handle.port)])
        err = capsys.readouterr().err
        assert code == 1 and "internal error: ZeroDivisionError" in err
        _assert_safe(handle, out, "internal error: ZeroDivisionError")
        monkeypatch.setattr(runner_module, "run_step_reduction", real)
        _finish(campaign, out, handle)
    assert reduce_campaign(out).sizes["point"] == len(SMALL)


def test_a_run_that_loses_the_lock_race_leaves_the_winners_folder(tmp_path, monkeypatch):
    """Two runs start on a new folder at once: both create it, one takes the lock. The
    other stops with the holder named and touches nothing: the folder and its lock file
    are the winner's (removing them would let a third run lock a fresh copy)."""
    from tunnelsid.campaign.folder import LOCK_FILE

    class HeldByTheOtherRun:
        def __init__(self, folder):
            self.folder = Path(folder)

        def acquire(self):
            (self.folder / LOCK_FILE).write_text("4242\n")  # the winner's lock file
            raise BadInput(f"--out {self.folder}: in use by pid 4242")

    monkeypatch.setattr(runner_module, "FolderLock", HeldByTheOtherRun)
    out = tmp_path / "new"
    with pytest.raises(BadInput, match="pid 4242"):
        run_campaign(write_campaign(tmp_path, SMALL), out, rig=fast_rig(), progress=False)
    assert (out / LOCK_FILE).read_text() == "4242\n"


def test_an_out_folder_that_cannot_be_made_is_bad_input(tmp_path):
    (tmp_path / "a-file").write_text("not a folder\n")
    out = tmp_path / "a-file" / "campaign"
    with pytest.raises(BadInput, match="cannot create the folder"):
        run_campaign(write_campaign(tmp_path, SMALL), out, rig=fast_rig(), progress=False)
    assert (tmp_path / "a-file").read_text() == "not a folder\n"
