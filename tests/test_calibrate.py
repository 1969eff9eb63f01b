"""Balance calibration: the schedule, the stand run through the journal, the fit in both
forms, the check loads, and the reduction with the fitted calibration.

The simulated balance is the repository's rigs/sim.toml: its own C1/C2, zeros and bridge
noise (4e-4 mV/V per raw sample), so every recovered number has a known truth.
"""

from __future__ import annotations

import json
import os
import sqlite3
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import SIM_RIG

from tunnelsid.balance import BRIDGES, COMPONENTS, Calibration
from tunnelsid.calibrate import build_schedule, calibrate, fit_calibration, schedule_from_dict
from tunnelsid.cli import main
from tunnelsid.errors import BadInput, RigFault, SafetyAbort
from tunnelsid.outputs import check_output
from tunnelsid.rig.base import SettleStatus
from tunnelsid.rig.config import load_rig_file
from tunnelsid.rig.stand import SimStand

#: a small classic schedule: 24 one-component, 60 two-component, 12 combined loadings
SMALL = """
[calibration]
name = "test calibration"
rig = "{rig}"
[schedule]
kind = "classic"
max_pct = 80.0
two_component = true
levels = 2
combined = 12
repeats = 4
zero_every = 12
seed = 2
[check]
loads = 8
tolerance_pct = 0.1
[acquisition]
duration = 0.25
rate = 200.0
hold = 0.2
[fit]
model = "quadratic"
"""


def write_schedule(
    tmp_path: Path, text: str = SMALL, *, linear: bool = False, **replace: str
) -> Path:
    """The schedule file; ``linear``: one-component and combined loadings, linear model."""
    body = text.format(rig=SIM_RIG)
    if linear:
        body = body.replace("two_component = true", "two_component = false")
        body = body.replace('model = "quadratic"', 'model = "linear"')
    for old, new in replace.items():
        body = body.replace(old, new)
    path = tmp_path / "schedule.toml"
    path.write_text(body, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cal")
    result = calibrate(write_schedule(tmp), tmp / "out", seed=5)
    return result, load_rig_file(SIM_RIG)


def test_the_classic_schedule_loads_each_component_both_ways_and_holds_out_check_loads():
    spec = schedule_from_dict(tomllib.loads(SMALL.format(rig=SIM_RIG)))
    cap = np.array(load_rig_file(SIM_RIG).balance["capacity"])
    table = build_schedule(spec, cap)
    data = table[table.role == "calibration"]
    F = data[list(COMPONENTS)].to_numpy()
    # one-component series reach +-max on every component, negative loads included
    for i in range(6):
        alone = F[(np.count_nonzero(F, axis=1) == 1) & (F[:, i] != 0), i]
        assert np.isclose(alone.max(), 0.8 * cap[i]) and np.isclose(alone.min(), -0.8 * cap[i])
    assert (table.role == "check").sum() == 8
    assert table.role.iloc[0] == "zero" and table.role.iloc[-1] == "zero"
    # every load within max_pct of capacity and the combined limit
    pct = np.abs(table[list(COMPONENTS)].to_numpy()) / cap * 100
    assert pct.max() <= 80.0 + 1e-9 and pct.sum(axis=1).max() <= 160.0 + 1e-9
    # repeats: loadings taken twice
    assert data.round(9).duplicated(subset=list(COMPONENTS)).sum() >= 4


def test_the_stand_applies_known_loads_through_the_rig_protocol_and_refuses_overloads():
    cfg = load_rig_file(SIM_RIG)
    cal = Calibration.from_mapping(cfg.balance)
    with SimStand(cfg, seed=1, hold=0.1, max_pct=90) as stand:
        F = 0.5 * cal.capacity * np.array([1, -1, 0.5, 0, -0.3, 0.2])
        stand.set(dict(zip(COMPONENTS, F, strict=True))).wait()
        ds = stand.acquire(1.0, 400.0)
        R = np.array([float(ds[b].mean()) for b in BRIDGES]) - np.array(cfg.balance["zero"])
        # 400 samples of 4e-4 mV/V noise: the mean within 4 sigma of the forward model
        assert np.all(np.abs(R - cal.bridges(F)) < 4 * 4e-4 / np.sqrt(400))
        with pytest.raises(SafetyAbort, match="NF"):
            stand.set({"NF": 0.95 * cal.capacity[0]})
        assert np.allclose(stand.applied, F)  # the refused loading changed nothing
        stand.safe()
        assert not np.any(stand.applied)


def test_the_stand_settles_by_the_rigs_rule():
    """A loading's status is the rig's SettleStatus under the stand's SettleRule: the load
    cells within 6 sigma of their noise for the schedule's hold (stand clock), then the rig
    file's balance-stability window, RigFault after its settle timeout."""
    cfg = load_rig_file(SIM_RIG)
    with SimStand(cfg, seed=1, hold=0.5) as stand:
        rule = stand.settle_rule
        support = cfg.support
        assert (rule.hold, rule.timeout) == (0.5, support["settle_timeout"])
        assert rule.balance_stability == support["balance_stability"]
        status = stand.set({"NF": 100.0, "PM": -2.0})
        assert isinstance(status, SettleStatus) and status.rule is rule
        tolerance = status.describe()["tolerance"]
        assert set(tolerance) == set(COMPONENTS)
        assert tolerance["NF"] == pytest.approx(6 * stand.load_noise[0])
        t0 = stand.tunnel.now()
        status.wait()
        assert 0.5 <= stand.tunnel.now() - t0 < 0.5 + 2 * stand.poll_interval

    class Slipping(SimStand):  # a weight sliding off: the cells read 1 % short of NF
        def _read_readbacks(self):
            return {**super()._read_readbacks(), "NF": 0.99 * self.applied[0]}

    with Slipping(cfg, seed=1, hold=0.5) as stand:
        stand.settle_rule = stand.settle_rule.changed(timeout=1.0)
        with pytest.raises(RigFault, match=r"within 1 s .*NF at 99\.000 N, commanded 100 N"):
            stand.set({"NF": 100.0}).wait()

    # the stability window: bridge noise 4e-4 mV/V per sample gives a drift estimate of
    # ~3e-4 mV/V over 25 samples; 0.01 passes (after hold + window), 1e-6 never does
    raw = tomllib.loads(SIM_RIG.read_text(encoding="utf-8"))
    for stability in (0.01, 1e-6):
        raw["support"]["balance_stability"] = stability
        with SimStand(raw, seed=1, hold=0.5) as stand:
            stand.settle_rule = stand.settle_rule.changed(timeout=3.0)
            status = stand.set({"NF": 100.0})
            t0 = stand.tunnel.now()
            if stability > 1e-3:
                status.wait()
                # the hold, then the window: 25 samples at 50 Hz span 0.48 s
                assert stand.tunnel.now() - t0 == pytest.approx(0.5 + 0.48, abs=0.02)
            else:
                with pytest.raises(RigFault, match=r"bridge_\w+ drifts by .* \(stability 1e-06\)"):
                    status.wait()


def test_the_calibration_recovers_the_rigs_matrices_within_their_standard_errors(calibrated):
    result, cfg = calibrated
    fit = result.fit
    C1, C2 = np.array(cfg.balance["C1"]), np.array(cfg.balance["C2"])
    true = np.concatenate([C1.ravel(), C2.ravel()])
    got = np.concatenate([fit.calibration.C1.ravel(), fit.calibration.C2.ravel()])
    se = np.concatenate([fit.C1_std.ravel(), fit.C2_std.ravel()])
    real = true != 0
    assert np.all(se[real] > 0), "every term of the true calibration is selected"
    # the 36 C1 entries (the primary terms are always fitted) and the 8 true C2 terms
    judged = np.concatenate([np.ones(36, bool), real[36:]])
    z = (got[judged] - true[judged]) / se[judged]
    # 44 coefficients: with honest standard errors P(any |z| > 4) ~ 0.3 %, and about 95 %
    # fall within 2 (binomial: fewer than 80 % has probability < 1e-3)
    assert np.max(np.abs(z)) < 4.0
    assert np.mean(np.abs(z) < 2.0) >= 0.8
    # term selection keeps the spurious second-order terms few (118 zero C2 entries)
    assert np.sum((se[36:] > 0) & ~real[36:]) <= 4


def test_check_loads_are_within_a_tenth_of_a_percent_of_capacity(calibrated):
    result, _ = calibrated
    check = result.fit.check
    assert check.n == 8 and check.passed
    mx = check.max_error_pct
    assert max(mx.values()) < 0.1
    # and the stated 1-sigma load uncertainty is honest: check errors within 4 of it
    unc_pct = result.fit.residual_pct["uncertainty_pct"]
    for c in COMPONENTS:
        assert mx[c] < 4.5 * unc_pct[c]


def test_balance_toml_is_a_rig_file_balance_section_the_reduction_reads(calibrated, tmp_path):
    result, cfg = calibrated
    table = tomllib.loads(result.balance_file.read_text(encoding="utf-8"))["balance"]
    assert table["components"] == list(COMPONENTS)
    assert np.array(table["C1"]).shape == (6, 6) and np.array(table["C2"]).shape == (6, 21)
    rig = tomllib.loads(SIM_RIG.read_text(encoding="utf-8"))
    rig["balance"] = {**rig["balance"], **table}
    again = load_rig_file(rig)  # the rig file reader takes the section unchanged
    cal = Calibration.from_mapping(again.balance)
    assert np.allclose(cal.C1, result.fit.calibration.C1)
    assert np.allclose(cal.uncertainty, result.fit.calibration.uncertainty)


def test_a_campaign_reduced_with_the_fitted_calibration_matches_the_true_one(calibrated, tmp_path):
    from test_campaign import fast_rig, write_campaign

    from tunnelsid.campaign import reduce_campaign, run_campaign

    result, _ = calibrated
    out = tmp_path / "camp"
    run_campaign(write_campaign(tmp_path), out, rig=fast_rig(), progress=False)
    truth = reduce_campaign(out)
    table = tomllib.loads(result.balance_file.read_text(encoding="utf-8"))["balance"]
    fitted = reduce_campaign(out, reduction={"calibration": table})
    for c in ("CL", "CD", "Cm"):
        diff = fitted[c].values - truth[c].values
        # the calibration's own error budget bounds the difference (4 sigma), and it is
        # below the point noise of the campaign
        assert np.all(np.abs(diff) <= 4 * fitted[f"{c}_cal_std"].values), c
        assert np.sqrt(np.mean(diff**2)) < np.median(truth[f"{c}_std"].values), c


def test_calibrate_cli_prints_the_json_and_fails_a_model_that_misses_the_balance(tmp_path, capsys):
    # a linear model of a balance with second-order terms: the check loads show it
    schedule = write_schedule(tmp_path, linear=True)  # 24 one-component + 12 combined
    code = main(["calibrate", str(schedule), "--out", str(tmp_path / "o"), "--seed", "3", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 1 and out["check_loads"]["passed"] is False
    assert out["check_loads"]["n"] == 8
    worst = out["check_loads"]["max_error_pct_capacity"]
    assert set(worst) == set(COMPONENTS) and max(worst.values()) > 0.1
    assert set(out["terms"]) == set(BRIDGES)
    assert all(set(COMPONENTS) <= set(t) for t in out["terms"].values())
    assert (tmp_path / "o" / "calibration.html").stat().st_size > 10000
    assert (tmp_path / "o" / "balance.toml").is_file()
    # marked as tunnelsid's, and calibrate's alone: no other folder writer replaces it
    assert check_output(tmp_path / "o", "folder", owns_journal=True) == tmp_path / "o"
    with pytest.raises(BadInput, match="is the campaign folder"):
        check_output(tmp_path / "o", "folder")
    with sqlite3.connect(tmp_path / "o" / "journal.sqlite") as db:
        states = {s for (s,) in db.execute("SELECT DISTINCT state FROM steps")}
    assert states == {"reduced"}
    capsys.readouterr()
    assert main(["check", str(tmp_path / "o"), "--json"]) == 0  # verified as a campaign's
    report = json.loads(capsys.readouterr().out)
    assert report["status"] == "complete" and report["problems"] == []


def killed_after(spec, out: Path, n: int) -> None:
    """Run ``spec`` into ``out`` on a stand killed (KeyboardInterrupt) at its n+1-th
    acquisition: n loadings taken, the next one in flight."""
    from tunnelsid.calibrate import run_schedule

    class Dies(SimStand):
        taken = 0

        def acquire(self, duration, rate):
            if Dies.taken == n:
                raise KeyboardInterrupt("killed")
            Dies.taken += 1
            return super().acquire(duration, rate)

    with pytest.raises(KeyboardInterrupt), Dies(load_rig_file(SIM_RIG), seed=1, hold=0.1) as st:
        run_schedule(spec, out, st)


def test_a_killed_calibration_resumes_without_retaking_a_loading(tmp_path):
    from tunnelsid.calibrate import load_schedule, run_schedule

    spec = load_schedule(write_schedule(tmp_path, linear=True))
    cfg = load_rig_file(SIM_RIG)
    killed_after(spec, tmp_path / "o", 30)
    with SimStand(cfg, seed=2, hold=0.1) as stand:
        loadings = run_schedule(spec, tmp_path / "o", stand, resume=True)
    schedule = pd.read_csv(tmp_path / "o" / "schedule.csv")
    assert len(loadings) == (schedule.role != "zero").sum()
    with sqlite3.connect(tmp_path / "o" / "journal.sqlite") as db:
        attempts = [a for (a,) in db.execute("SELECT attempts FROM steps")]
    # only the loading the kill interrupted is taken a second time
    assert sorted(attempts)[-1] == 2 and attempts.count(2) == 1 and min(attempts) == 1


@pytest.mark.parametrize(
    "change, message",
    [
        ({'kind = "classic"': 'kind = "clasic"'}, "schedule.kind"),
        ({"max_pct = 80.0": "max_pct = 180.0"}, "beyond the balance's capacity"),
        ({"levels = 2": "levels = 0"}, "schedule.levels"),
        ({"duration = 0.25": 'duration = "long"'}, "acquisition.duration"),
        ({"[fit]": "[fit]\nsmoothing = 3"}, "fit.smoothing: unknown key"),
    ],
)
def test_bad_schedule_files_get_one_line_errors(tmp_path, capsys, change, message):
    path = write_schedule(tmp_path, **change)
    code = main(["calibrate", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_a_singular_schedule_is_refused_before_fitting(tmp_path):
    # one-component loadings alone cannot tell the cross products F_i F_j apart
    spec = schedule_from_dict(
        tomllib.loads(
            SMALL.format(rig=SIM_RIG)
            .replace("combined = 12", "combined = 0")
            .replace("two_component = true", "two_component = false")
            .replace("loads = 8", "loads = 0")
            .replace("levels = 2", "levels = 6")
        )
    )
    cap = np.array(load_rig_file(SIM_RIG).balance["capacity"])
    table = build_schedule(spec, cap)
    cal = Calibration.from_mapping(load_rig_file(SIM_RIG).balance)
    rows = table[table.role != "zero"].copy()
    bridges = cal.bridges(rows[list(COMPONENTS)].to_numpy())
    for j, b in enumerate(BRIDGES):
        rows[b] = bridges[:, j]
    with pytest.raises(BadInput, match="singular"):
        fit_calibration(rows, cap)


@pytest.mark.browser
def test_the_calibration_report_draws_its_check_loads_in_a_real_browser(calibrated, tmp_path):
    from conftest import render_in_chromium

    from tunnelsid.report.calibration import calibration_report

    result, _ = calibrated
    path = calibration_report(result.fit, result.loadings, tmp_path / "cal.html")
    text = path.read_text(encoding="utf-8")
    assert "Check loads" in text and "pass" in text
    page = render_in_chromium(path, tmp_path / "profile", 2)
    assert page.n_plots == page.n_rendered == 2
    assert page.errors == [], page.errors


def test_a_calibration_folder_is_taken_by_one_run_at_a_time_and_its_files_checksummed(tmp_path):
    """The stand's steps are journalled as a campaign's are: a second run on a folder that
    one holds is refused naming the holder before any loading is taken, and every raw file
    is recorded with its SHA-256 (what `tunnelsid check` and a resume verify)."""
    from tunnelsid.calibrate import load_schedule, run_schedule
    from tunnelsid.campaign.folder import FolderLock
    from tunnelsid.campaign.journal import file_sha256

    spec = load_schedule(write_schedule(tmp_path, linear=True))
    cfg = load_rig_file(SIM_RIG)
    out = tmp_path / "o"
    killed_after(spec, out, 0)  # stopped once the schedule was written

    def states():
        with sqlite3.connect(out / "journal.sqlite") as db:
            return db.execute("SELECT id, state, attempts FROM steps ORDER BY id").fetchall()

    before = states()
    with FolderLock(out), SimStand(cfg, seed=2, hold=0.1) as stand:  # another run holds it
        with pytest.raises(BadInput, match=f"pid {os.getpid()}"):
            run_schedule(spec, out, stand, resume=True)
    assert states() == before  # the refused run took nothing
    with SimStand(cfg, seed=2, hold=0.1) as stand:
        run_schedule(spec, out, stand, resume=True)
    with sqlite3.connect(out / "journal.sqlite") as db:
        rows = db.execute("SELECT raw, raw_sha256 FROM steps").fetchall()
    assert rows and all(sha == file_sha256(out / raw) for raw, sha in rows)


@pytest.mark.parametrize("damage", ["tampered", "truncated"])
def test_a_calibration_resume_refuses_a_raw_file_that_is_not_the_one_recorded(
    tmp_path, capsys, damage
):
    """As a campaign's resume does, a calibration's verifies its folder first: a raw file
    changed after the journal recorded its SHA-256 is refused with one line naming it, and
    the refused resume takes no loading and writes no file."""
    from tunnelsid.calibrate import load_schedule
    from tunnelsid.campaign.folder import folder_report, raw_name

    schedule = write_schedule(tmp_path, linear=True)
    spec = load_schedule(schedule)
    out = tmp_path / "o"
    killed_after(spec, out, 6)
    assert folder_report(out)["status"] == "resumable"  # `tunnelsid check` reads it too
    raw = out / raw_name(3)
    data = raw.read_bytes()
    if damage == "tampered":  # one byte of the samples changed, the size kept
        raw.write_bytes(data[:-100] + bytes([data[-100] ^ 0xFF]) + data[-99:])
    else:  # cut short, as a copy that stopped half-way leaves it
        raw.write_bytes(data[: len(data) // 2])

    def files():
        return {
            str(p.relative_to(out)): p.read_bytes()
            for p in sorted(out.rglob("*"))
            if p.is_file() and p.name != ".tunnelsid.lock"
        }

    before = files()
    report = folder_report(out)
    assert report["status"] == "inconsistent" and "raw/step_00003.nc" in report["problems"][0]
    argv = ["calibrate", str(schedule), "--out", str(out), "--resume", "--seed", "2"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "raw/step_00003.nc" in err, err
    assert "differs from the one the journal recorded" in err
    assert files() == before  # nothing taken, nothing written


def test_a_stand_that_reads_nan_or_a_frozen_bridge_is_a_rig_fault():
    """The stand's acquisitions are checked as every rig acquisition is: a failed or
    frozen conditioner gives no loading to fit."""
    raw = tomllib.loads(SIM_RIG.read_text(encoding="utf-8"))
    for fault, words in (("nan_readings", "is not finite"), ("frozen_readings", "reads")):
        raw["faults"] = {fault: {"channel": "bridge_PM"}}
        with SimStand(raw, seed=1, hold=0.1) as stand:
            stand.set({"NF": 100.0}).wait()
            with pytest.raises(RigFault, match=f"calibration stand: bridge_PM {words}"):
                stand.acquire(0.25, 200.0)


def test_a_new_calibration_folder_is_locked_before_anything_is_written_in_it(tmp_path):
    """Two runs started on one new folder: the one that locks it first keeps it. The other,
    which looked at the folder before the first created it, is refused naming the holder
    and writes nothing there (it once wrote its schedule and a second plan into the
    first's journal before it asked for the lock)."""
    from tunnelsid.calibrate import load_schedule, run_schedule
    from tunnelsid.campaign.folder import FolderLock

    spec = load_schedule(write_schedule(tmp_path, linear=True))
    out, other = tmp_path / "o", []

    class Raced(SimStand):  # the other run takes the folder while this one sizes its loads
        racing = False

        @property
        def capacity(self):
            if self.racing and not other:
                out.mkdir()
                other.append(FolderLock(out).acquire())
            return self.tunnel.capacity

        @capacity.setter
        def capacity(self, value):
            pass

    with Raced(load_rig_file(SIM_RIG), seed=1, hold=0.1) as stand:
        stand.racing = True
        with pytest.raises(BadInput, match=f"in use by another tunnelsid run \\(pid {os.getpid()}"):
            run_schedule(spec, out, stand)
    assert [p.name for p in out.iterdir()] == [".tunnelsid.lock"]
    other[0].release()


def test_the_loadings_table_is_written_while_the_folder_is_locked(tmp_path, monkeypatch):
    from tunnelsid import data as tsdata
    from tunnelsid.calibrate import load_schedule, run_schedule
    from tunnelsid.campaign.folder import lock_holder

    spec = load_schedule(write_schedule(tmp_path, linear=True))
    out, holders = tmp_path / "o", {}
    real = tsdata.write_text

    def write_text(path, text):
        holders[Path(path).name] = lock_holder(out)
        return real(path, text)

    monkeypatch.setattr(tsdata, "write_text", write_text)
    with SimStand(load_rig_file(SIM_RIG), seed=1, hold=0.1) as stand:
        run_schedule(spec, out, stand)
    pid = str(os.getpid())
    assert holders == {"schedule.toml": pid, "schedule.csv": pid, "loadings.csv": pid}
    assert lock_holder(out) is None  # released at the end


def edit_meta(out: Path, key: str) -> None:
    """Delete a meta key of the folder's journal, as an older version left it."""
    db = sqlite3.connect(out / "journal.sqlite")
    with db:
        db.execute("DELETE FROM meta WHERE key = ?", (key,))
    db.close()


@pytest.mark.parametrize("older", [False, True], ids=["checksummed", "older-folder"])
@pytest.mark.parametrize(
    "damage, words",
    [
        ("garbage", "not a readable CSV"),
        ("cut short", "steps, the journal's plan"),
        ("edited load", "row 4 is not step 3 of the journal's plan"),
    ],
)
def test_a_calibration_resume_refuses_a_schedule_csv_that_is_not_the_one_run(
    tmp_path, capsys, damage, words, older
):
    """schedule.csv is the plan as run (the loadings table reads its series): a resume
    refuses one that was damaged or edited, exit 2 with one line naming it, and takes and
    writes nothing. A folder with its SHA-256 in the journal says it differs; an older one,
    without it, is compared row by row with the journal's plan."""
    from tunnelsid.calibrate import load_schedule

    schedule = write_schedule(tmp_path, linear=True)
    out = tmp_path / "o"
    killed_after(load_schedule(schedule), out, 5)
    csv = out / "schedule.csv"
    text = csv.read_text(encoding="utf-8")
    lines = text.splitlines(keepends=True)
    if damage == "garbage":
        csv.write_bytes(b"\xff\xfe\x00garbage\n\x00\x01")
    elif damage == "cut short":
        csv.write_text("".join(lines[: len(lines) // 2]), encoding="utf-8")
    else:  # one load of step 3 changed by hand
        head, row = lines[0].rstrip("\n").split(","), lines[4].rstrip("\n").split(",")
        j = next(i for i, c in enumerate(head) if c in COMPONENTS and float(row[i]) != 0.0)
        row[j] = repr(float(row[j]) * 1.01)
        lines[4] = ",".join(row) + "\n"
        csv.write_text("".join(lines), encoding="utf-8")
    if older:
        edit_meta(out, "schedule_sha256")
    before = {str(p): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    argv = ["calibrate", str(schedule), "--out", str(out), "--resume", "--seed", "2"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "schedule.csv" in err, err
    if older:
        assert words in err, err
    else:
        assert "schedule.csv differs from the file the calibration was run with" in err, err
    after = {str(p): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    assert after == before  # nothing taken, nothing written


def test_a_disk_that_fills_during_a_calibration_stops_it_safely_and_resume_finishes_it(
    tmp_path, monkeypatch, capsys
):
    """A raw file that cannot be written (a full disk) stops the calibration as it stops
    a campaign: the stand unloaded, exit 3 naming the file, and a resume takes only the
    loading whose samples were lost."""
    import errno

    from tunnelsid import data as tsdata
    from tunnelsid.calibrate import load_schedule, run_schedule

    schedule = write_schedule(tmp_path, linear=True)
    out, real, calls = tmp_path / "o", tsdata.write_netcdf, []

    def write_netcdf(ds, path, **kw):
        calls.append(path)
        if len(calls) == 5:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(ds, path, **kw)

    monkeypatch.setattr(tsdata, "write_netcdf", write_netcdf)
    argv = ["calibrate", str(schedule), "--out", str(out), "--seed", "2"]
    assert main(argv) == 3
    err = capsys.readouterr().err.strip()
    assert err.splitlines()[-1].startswith("tunnelsid calibrate: error: writing the"), err
    assert "writing the calibration folder failed" in err and "raw/step_00004.nc" in err
    assert "No space left on device" in err and "resume with --resume" in err
    monkeypatch.setattr(tsdata, "write_netcdf", real)
    with SimStand(load_rig_file(SIM_RIG), seed=2, hold=0.1) as stand:
        loadings = run_schedule(load_schedule(schedule), out, stand, resume=True)
        assert not np.any(stand.applied)  # unloaded at the end
    assert len(loadings) == (pd.read_csv(out / "schedule.csv").role != "zero").sum()
    with sqlite3.connect(out / "journal.sqlite") as db:
        attempts = dict(db.execute("SELECT id, attempts FROM steps"))
    assert attempts[4] == 2 and all(a == 1 for sid, a in attempts.items() if sid != 4)


def test_a_calibration_stopped_before_its_plan_was_committed_starts_afresh_on_resume(
    tmp_path, monkeypatch
):
    """A disk that fills while the folder is being created (schedule.csv refused) leaves
    no journal: the exit-3 message's "resume with --resume" holds, the resume creating the
    folder afresh since nothing was measured."""
    import errno

    from tunnelsid import data as tsdata
    from tunnelsid.calibrate import load_schedule, run_schedule

    spec = load_schedule(write_schedule(tmp_path, linear=True))
    out, real = tmp_path / "o", tsdata.write_text

    def write_text(path, text):
        if Path(path).name == "schedule.csv":
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, text)

    monkeypatch.setattr(tsdata, "write_text", write_text)
    with SimStand(load_rig_file(SIM_RIG), seed=2, hold=0.1) as stand:
        with pytest.raises(RigFault, match="schedule.csv: OSError: .*No space left"):
            run_schedule(spec, out, stand)
    assert not (out / "journal.sqlite").exists()
    monkeypatch.setattr(tsdata, "write_text", real)
    with SimStand(load_rig_file(SIM_RIG), seed=2, hold=0.1) as stand:
        loadings = run_schedule(spec, out, stand, resume=True)
    assert len(loadings) == (pd.read_csv(out / "schedule.csv").role != "zero").sum()


def test_a_schedule_the_stand_cannot_take_leaves_no_folder(tmp_path):
    """The schedule is built for the stand's balance before the folder is made: bad input
    there (a balance without capacity) is refused with no folder left behind."""
    from tunnelsid.calibrate import load_schedule, run_schedule

    spec = load_schedule(write_schedule(tmp_path, linear=True))
    with SimStand(load_rig_file(SIM_RIG), seed=1, hold=0.1) as stand:
        stand.capacity = np.zeros(6)
        with pytest.raises(BadInput, match="balance capacity"):
            run_schedule(spec, tmp_path / "o", stand)
    assert not (tmp_path / "o").exists()


def test_the_fit_outputs_a_full_disk_refused_are_written_by_the_resume(
    tmp_path, monkeypatch, capsys
):
    """balance.toml and calibration.json derive from the journal: a write of them that
    fails names the file (exit 1: every loading is measured and recorded), and
    `calibrate --resume` takes no loading and writes them."""
    import errno

    from tunnelsid import data as tsdata

    schedule, out, real = write_schedule(tmp_path, linear=True), tmp_path / "o", tsdata.write_text

    def write_text(path, text):
        if Path(path).name == "balance.toml":
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, text)

    monkeypatch.setattr(tsdata, "write_text", write_text)
    argv = ["calibrate", str(schedule), "--out", str(out), "--seed", "2", "--json"]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert f"{out / 'balance.toml'}: OSError" in err and "No space left" in err, err
    monkeypatch.undo()
    with sqlite3.connect(out / "journal.sqlite") as db:
        before = db.execute("SELECT id, attempts FROM steps").fetchall()
    main([*argv, "--resume"])
    assert tomllib.loads((out / "balance.toml").read_text(encoding="utf-8"))["balance"]["C1"]
    assert json.loads((out / "calibration.json").read_text(encoding="utf-8"))["check_loads"]
    with sqlite3.connect(out / "journal.sqlite") as db:
        assert db.execute("SELECT id, attempts FROM steps").fetchall() == before
