"""The campaign runner on the simulated tunnel: sequencing, the campaign dataset, envelope,
faults, stop rules, re-reduction. SIGKILL/resume lives in test_campaign_durability.py.

The rig is the repository's rigs/sim.toml on a virtual clock (speed 0: no sleeping) with fast
servos and fan, and a smooth analytic truth defined here, so every expected coefficient is
known in closed form.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import sqlite3
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import SIM_RIG, fast_rig_text

import tunnelsid as ts
from tunnelsid.campaign import load_campaign, reduce_campaign, run_campaign
from tunnelsid.cli import main
from tunnelsid.errors import BadInput, RigFault
from tunnelsid.rig import load_rig_file

REPO = Path(__file__).resolve().parents[1]


def truth(state):
    """Body-axis coefficients of a smooth wing-body: CL = 0.1 + 4 a, CD = 0.02 + 0.5 a^2."""
    a = np.radians(np.asarray(state["alpha"], dtype=float))
    b = np.asarray(state.get("beta", 0.0), dtype=float) + 0.0 * a
    de = np.asarray(state.get("de", 0.0), dtype=float) + 0.0 * a
    CL = 0.1 + 4.0 * a
    CD = 0.02 + 0.5 * a**2
    return {
        "CX": CL * np.sin(a) - CD * np.cos(a),
        "CY": -0.01 * b,
        "CZ": -CL * np.cos(a) - CD * np.sin(a),
        "Cl": -0.002 * b,
        "Cm": -0.02 - 0.5 * a + 0.01 * de,
        "Cn": 0.003 * b,
    }


def expected(alpha_deg, beta_deg=0.0):
    """CL, CD (wind axes) and Cm of ``truth`` at an attitude."""
    a, b = np.radians(alpha_deg), np.radians(beta_deg)
    CL, CDs = 0.1 + 4.0 * a, 0.02 + 0.5 * a**2
    CY = -0.01 * beta_deg
    return CL, CDs * np.cos(b) - CY * np.sin(b), -0.02 - 0.5 * a


def fast_rig(**faults):
    from tunnelsid.rig import open_rig

    raw = tomllib.loads(fast_rig_text())
    raw["faults"] = faults
    return open_rig(raw, truth=truth)


MATRIX = pd.DataFrame(
    {
        "alpha": [0.0, 8.0, 16.0, 4.0, 8.0, -2.0],
        "beta": [0.0, 2.0, -4.0, 0.0, 2.0, 4.0],
        "run_order": [1, 2, 3, 4, 5, 6],
        "replicate": [0, 0, 0, 0, 1, 0],
    }
)


def write_campaign(tmp_path: Path, matrix: pd.DataFrame = MATRIX, **sections) -> Path:
    """A campaign file over ``matrix``; ``sections`` replace or add ``[name]`` bodies."""
    matrix.to_csv(tmp_path / "matrix.csv", index=False)
    body = {
        "campaign": f'name = "test"\nrig = "{SIM_RIG}"\nrig_overrides = {{ speed = 0 }}',
        "design": 'matrix = "matrix.csv"',
        "conditions": "qbar = 800.0",
        "acquisition": "samples = 50\nrate = 250.0\nhold = 0.2\nsettle_timeout = 5.0",
        "zeros": "every = 3",
        "tares": "alpha = [-4.0, 8.0, 20.0]",
        **sections,
    }
    path = tmp_path / "campaign.toml"
    path.write_text("".join(f"[{k}]\n{v}\n\n" for k, v in body.items()), encoding="utf-8")
    return path


@pytest.fixture
def campaign(tmp_path):
    return write_campaign(tmp_path)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One campaign run to the end, shared by the tests that only read its folder."""
    tmp = tmp_path_factory.mktemp("finished")
    path = write_campaign(tmp)
    out = tmp / "out"
    result = run_campaign(path, out, rig=fast_rig(), progress=False)
    return path, out, result


def steps_table(out: Path) -> pd.DataFrame:
    with contextlib.closing(sqlite3.connect(out / "journal.sqlite")) as db:
        return pd.read_sql_query("SELECT * FROM steps ORDER BY id", db)


def test_campaign_takes_every_design_point_once_and_recovers_the_truth(finished):
    _, out, result = finished
    assert result.status == "complete"
    ds = ts.load(out)
    assert ds.sizes["point"] == len(MATRIX)
    assert sorted(ds.run_order.values.tolist()) == MATRIX.run_order.tolist()
    np.testing.assert_array_equal(ds.alpha_set.values, MATRIX.alpha.values)
    CL, CD, Cm = expected(ds.alpha.values, ds.beta.values)
    # Noise: 4e-4 mV/V per sample on NF (0.00267 mV/V/N) = 0.15 N, /sqrt(50) = 0.02 N of
    # q S = 99 N -> 2e-4 in CL; the weight-tare fit error adds a few 1e-4. 3e-3 is ~10 sigma.
    np.testing.assert_allclose(ds.CL.values, CL, atol=3e-3)
    np.testing.assert_allclose(ds.CD.values, CD, atol=3e-3)
    np.testing.assert_allclose(ds.Cm.values, Cm, atol=3e-3)
    # factors are measured means, the commanded values ride beside them
    assert np.all(np.abs(ds.alpha.values - ds.alpha_set.values) < 0.05)
    assert np.all(ds.CL_std.values > 0)
    # covariates and labels
    for name in ("time", "T_balance", "T0", "p0", "sweep", "block", "replicate", "point"):
        assert name in ds, name
    assert np.all(np.diff(ds.time.values) > 0)
    assert ds.sweep.values.tolist()[:3] == [-1, 1, 1]  # 0 after the 20 deg tare; then up, up
    assert ds.CL.attrs["units"] == "1" and ds.alpha.attrs["units"] == "degree"
    assert ds.T0.attrs["units"] == "K" and ds.NF.attrs["units"] == "N"
    assert ds.attrs["reduction_tares"] == "on" and ds.attrs["reduction_blockage"] == "off"
    # every column says what it is, so no stage explains one response by another
    roles = {name: ds[name].attrs["role"] for name in ds.variables}
    assert roles["alpha"] == roles["beta"] == "factor"
    assert roles["qbar"] == roles["T0"] == roles["time"] == "covariate"  # qbar held, measured
    assert roles["CL"] == roles["NF"] == roles["bridge_NF"] == "response"
    assert roles["alpha_set"] == "setpoint" and roles["CL_std"] == "spread"
    tare = json.loads(ds.attrs["tare_fits"])[0]
    assert tare["W"] == pytest.approx(58.9, rel=0.01)  # the rig file's metric weight
    # the folder
    for name in ("campaign.toml", "rig.toml", "matrix.csv", "journal.sqlite", "points.csv"):
        assert (out / name).exists(), name
    steps = steps_table(out)
    assert set(steps.state) == {"reduced"}
    assert (steps.acquisitions == 1).all()
    # zeros at the start, every 3 data points and at the end; one tare polar of 3 angles
    assert steps.kind.tolist() == (
        ["zero", "tare", "tare", "tare", "data", "data", "data", "zero"]
        + ["data", "data", "data", "zero"]
    )
    with contextlib.closing(sqlite3.connect(out / "journal.sqlite")) as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    csv = pd.read_csv(out / "points.csv")
    np.testing.assert_allclose(csv.CL.values, ds.CL.values)


def test_re_reduction_from_raw_samples_equals_the_live_reduction(finished):
    _, out, _ = finished
    stored = ts.load(out)
    again = reduce_campaign(out)
    assert set(stored.data_vars) == set(again.data_vars)
    for name in stored.data_vars:
        np.testing.assert_array_equal(stored[name].values, again[name].values, err_msg=name)
    # and with other settings: the blockage correction lowers every coefficient by (1+eps)^2
    corrected = reduce_campaign(
        out, reduction={"blockage": True, "eps_solid": 0.01, "tunnel_area": 2.0}
    )
    np.testing.assert_allclose(corrected.CL.values, stored.CL.values / 1.01**2, rtol=1e-9)
    assert corrected.attrs["reduction_blockage"] == "on"


def test_tunnelsid_reduce_cli_reports_no_difference(finished, capsys):
    _, out, _ = finished
    assert main(["reduce", str(out), "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["n_points"] == len(MATRIX)
    assert max(payload["max_abs_difference"].values()) == 0.0


class SpyRig:
    """Wraps a rig and records every set() it is asked for (test double)."""

    def __init__(self, rig):
        self.rig = rig
        self.sets = []

    def set(self, setpoints):
        self.sets.append(dict(setpoints))
        return self.rig.set(setpoints)

    def __getattr__(self, name):
        return getattr(self.rig, name)


@pytest.mark.parametrize(
    "alpha, beta, why",
    [
        (40.0, 0.0, "alpha = 40"),
        (25.0, 12.0, r"alpha\+beta: 1\*alpha"),
    ],  # per-axis and combined limit
)
def test_out_of_envelope_point_is_refused_before_the_tunnel_moves(tmp_path, alpha, beta, why):
    bad = pd.concat([MATRIX, pd.DataFrame({"alpha": [alpha], "beta": [beta], "run_order": [7]})])
    path = write_campaign(tmp_path, bad.fillna(0))
    rig = SpyRig(fast_rig())
    with pytest.raises(BadInput, match=why):
        run_campaign(path, tmp_path / "out", rig=rig, progress=False)
    assert rig.sets == []
    assert not (tmp_path / "out").exists()


BAD_FILES = [
    ("[campaign]\nname = 'x'\n", "campaign.rig: missing"),
    (f"[campaign]\nrig = '{SIM_RIG}'\n[design]\nmatrix = 'nope.csv'\n", "design.matrix"),
    (
        f"[campaign]\nrig = '{SIM_RIG}'\n[design]\nmatrix = 'matrix.csv'\n[acquistion]\n",
        "acquistion",
    ),
    (
        f"[campaign]\nrig = '{SIM_RIG}'\n[design]\nmatrix = 'matrix.csv'\n"
        "[acquisition]\nsamples = 'many'\n",
        "acquisition.samples",
    ),
    (
        f"[campaign]\nrig = '{SIM_RIG}'\n[design]\nmatrix = 'matrix.csv'\n"
        "[tares]\nmode = 'guess'\n",
        "tares.mode",
    ),
    ("[campaign\n", "not valid TOML"),
    (f"[campaign]\nrig = '{SIM_RIG}'\n", "design: missing"),
    ("[campaign]\nrig = 'no-such-rig.toml'\n[design]\nmatrix = 'matrix.csv'\n", "campaign.rig"),
]


@pytest.mark.parametrize("text, field", BAD_FILES)
def test_bad_campaign_file_exits_2_with_one_line_naming_the_field(tmp_path, capsys, text, field):
    MATRIX.to_csv(tmp_path / "matrix.csv", index=False)
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    code = main(["run", str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1
    assert field in err


def test_campaign_paths_are_relative_to_the_campaign_file(tmp_path):
    path = write_campaign(tmp_path)
    cfg = load_campaign(path)
    assert cfg.design["matrix"] == (tmp_path / "matrix.csv").resolve()


def test_out_dir_of_another_campaign_is_refused_without_resume(finished):
    campaign, out, _ = finished
    with pytest.raises(BadInput, match="--resume"):
        run_campaign(campaign, out, rig=fast_rig(), progress=False)


class FaultAfter:
    """Injects a rig fault right after the ``n``-th wind-on set (test double): data points
    1..n-1 are complete, point n is interrupted. ``tunnel``: where to inject (the in-process
    rig, or a served tunnel)."""

    def __init__(self, rig, n, fault, tunnel=None, **params):
        self.rig, self.n, self.fault, self.params = rig, n, fault, params
        self.tunnel = tunnel if tunnel is not None else rig
        self.count = 0

    def set(self, setpoints):
        status = self.rig.set(setpoints)
        if setpoints.get("qbar", 0) > 0:
            self.count += 1
            if self.count == self.n:
                self.tunnel.inject(self.fault, **self.params)
        return status

    def __getattr__(self, name):
        return getattr(self.rig, name)


@pytest.mark.parametrize(
    "fault, params",
    [
        ("stuck_actuator", {"axis": "alpha"}),
        ("balance_overload", {"component": "NF", "pct": 150.0}),
        ("loss_of_qbar", {}),
    ],
)
def test_rig_fault_gives_exit_3_a_recorded_event_and_a_resumable_folder(
    campaign, tmp_path, fault, params
):
    out = tmp_path / "out"
    with pytest.raises(RigFault, match="--resume"):
        run_campaign(campaign, out, rig=FaultAfter(fast_rig(), 3, fault, **params), progress=False)
    events = [json.loads(line) for line in (out / "events.log").read_text().splitlines()]
    faults = [e for e in events if e["kind"] == "fault"]
    assert len(faults) == 1
    # the safe sequence ran; with a stuck support it cannot reach the safe attitude and says so
    safe = faults[0]["detail"]["safe_sequence"]
    assert safe == "done" if fault != "stuck_actuator" else safe.startswith("failed")
    # the rig's own record of the trip and its safe sequence is campaign data too
    assert any(e["kind"] == "rig-safe" for e in events)
    if fault == "balance_overload":
        assert any(e["kind"] == "rig-trip" for e in events)
    partial = ts.load(out)  # the folder of a faulted run is readable
    assert 0 < partial.sizes["point"] < len(MATRIX)
    # cleared (a healthy rig), resumed: every point exactly once, none taken twice
    result = run_campaign(campaign, out, resume=True, rig=fast_rig(), progress=False)
    assert result.status == "complete"
    ds = ts.load(out)
    assert sorted(ds.run_order.values.tolist()) == MATRIX.run_order.tolist()
    steps = steps_table(out)
    assert (steps.acquisitions == 1).all()
    # only the interrupted step (if the fault came after it was commanded) was commanded again
    assert steps.attempts.max() <= 2 and (steps.attempts == 2).sum() <= 1


def test_cli_exit_code_3_on_a_fault_present_from_the_start(tmp_path, capsys):
    path = write_campaign(tmp_path)
    rig = tmp_path / "stuck.toml"
    rig.write_text(fast_rig_text('stuck_actuator = { axis = "alpha" }'), encoding="utf-8")
    # the stuck alpha never reaches the first tare angle; the real sim truth may be absent
    code = main(["run", str(path), "--out", str(tmp_path / "out"), "--rig", str(rig), "--json"])
    captured = capsys.readouterr()
    if "truth" in captured.err and code == 2:
        pytest.skip("the rig's built-in truth is not available in this checkout")
    assert code == 3
    assert captured.out == ""
    assert "stuck" in captured.err or "did not settle" in captured.err


def test_stop_rule_ends_the_campaign_when_the_pse_target_is_met(tmp_path):
    path = write_campaign(
        tmp_path,
        live="every = 3\nresponses = ['CL']\nmodel = ['1', 'alpha', 'beta']",
        stop="pse_target = { CL = 1e-3 }\nmin_points = 3",
    )
    out = tmp_path / "out"
    result = run_campaign(path, out, rig=fast_rig(), progress=False)
    # CL is linear in alpha here: three points already give PSE ~ noise^2 << 1e-3
    assert result.status == "stopped: PSE target met"
    assert ts.load(out).sizes["point"] == 3
    steps = steps_table(out)
    assert (steps[steps.kind == "data"].state == "skipped").sum() == 3
    report = result.live[-1]
    assert report["models"]["CL"]["pse"] <= 1e-3
    assert set(report["max_variance"]["where"]) == {"alpha", "beta"}


def test_run_json_prints_one_object_and_no_progress(tmp_path, capsys):
    # the campaign's own rig file (no --rig): in-process, the rig's own (F-16) truth
    rig = tmp_path / "fast.toml"
    rig.write_text(fast_rig_text(), encoding="utf-8")
    campaign = write_campaign(
        tmp_path, MATRIX.head(2), tares="mode = 'off'", campaign=f'name = "test"\nrig = "{rig}"'
    )
    code = main(["run", str(campaign), "--out", str(tmp_path / "out"), "--json"])
    captured = capsys.readouterr()
    if code == 2 and "truth" in captured.err:
        pytest.skip("the rig's built-in truth is not available in this checkout")
    assert code == 0, captured.err
    payload = json.loads(captured.out)
    assert payload["status"] == "complete" and payload["n_points"] == 2
    assert "campaign test" not in captured.err  # no progress bar with --json


# ------------------------------------------------------------------ SIGKILL and resume

SMALL = MATRIX.head(5)


def _campaign_child(campaign: str, out: str, rig: str, resume: bool) -> None:
    """The runner in a forked child (the parent's imports are already there: no start-up)."""
    try:
        run_campaign(campaign, out, resume=resume, rig=rig, progress=False)
    except BaseException:  # noqa: BLE001 - the exit code says it, the log says why
        import traceback

        Path(campaign).with_name("child-error.txt").write_text(traceback.format_exc())
        os._exit(1)
    os._exit(0)


def _wait_for_progress(out: Path, changes: int, proc, timeout: float = 60.0) -> None:
    """Until the journal holds ``changes`` more committed state changes than now (or the
    process ends): commanded, settled, acquired and reduced each count one."""

    def count() -> int:
        try:
            uri = f"file:{out / 'journal.sqlite'}?mode=ro"
            # closed at once: a forked child must not inherit an open WAL mapping
            with contextlib.closing(sqlite3.connect(uri, uri=True)) as db:
                row = db.execute(
                    "SELECT SUM(CASE state WHEN 'commanded' THEN 1 WHEN 'settled' THEN 2"
                    " WHEN 'acquired' THEN 3 WHEN 'reduced' THEN 4 ELSE 0 END) FROM steps"
                ).fetchone()
            return int(row[0] or 0)
        except sqlite3.Error:
            return 0

    start, t0 = count(), time.monotonic()
    while proc.is_alive() and count() < start + changes and time.monotonic() - t0 < timeout:
        time.sleep(0.005)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_sigkill_at_a_random_instant_then_resume_loses_and_repeats_nothing(tmp_path, seed):
    """SIGKILL the runner process at a random instant, twice, resume until done: every design
    point lands exactly once and every step was acquired exactly once."""
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    campaign = write_campaign(tmp_path, SMALL, tares="alpha = [-4.0, 12.0]")
    rig = tmp_path / "fast.toml"
    rig.write_text(fast_rig_text(), encoding="utf-8")
    out = tmp_path / "out"
    rng = random.Random(seed)
    kills = 0
    for attempt in range(6):  # bounded: up to two kills, then it runs to the end
        proc = ctx.Process(
            target=_campaign_child, args=(str(campaign), str(out), str(rig), attempt > 0)
        )
        proc.start()
        if attempt < 2:
            # a random instant inside the campaign: after a random number of committed
            # state changes, plus a random fraction of a step
            _wait_for_progress(out, rng.randint(1, 30), proc)
            time.sleep(rng.uniform(0.0, 0.08))
            if proc.is_alive():
                os.kill(proc.pid, signal.SIGKILL)
                kills += 1
        proc.join(timeout=120)
        error = tmp_path / "child-error.txt"
        assert proc.exitcode in (0, -signal.SIGKILL), error.exists() and error.read_text()
        if (out / "points.nc").exists():
            ts.load(out)  # the folder of a crashed run is readable
        if proc.exitcode == 0 and attempt >= 2:
            break
    else:
        pytest.fail("the campaign did not finish after the kills")
    assert kills >= 1
    ds = ts.load(out)
    assert sorted(ds.run_order.values.tolist()) == SMALL.run_order.tolist()
    steps = steps_table(out)
    assert set(steps.state) == {"reduced"}
    assert (steps.acquisitions == 1).all()  # nothing acquired twice, nothing lost
    assert (steps.attempts >= 1).all() and (steps.attempts == 2).sum() <= kills
    # the final table is exactly what the raw samples give
    again = reduce_campaign(out)
    np.testing.assert_array_equal(again.CL.values, ds.CL.values)


def write_augmenting_campaign(tmp_path: Path) -> Path:
    """A 2-level factorial whose PSE target is out of reach: CD is quadratic in alpha here
    and an interaction model never reaches 1e-12, so one D-optimal round of 3 is added."""
    design = (
        'kind = "full-factorial"\nmodel = "linear"\nlevels = 2\ncenter_points = 1\nseed = 3\n'
        "[design.factors.alpha]\nrange = [-4.0, 16.0]\n[design.factors.beta]\nrange = [-6.0, 6.0]"
    )
    return write_campaign(
        tmp_path,
        design=design,
        zeros="every = 0",
        live="every = 5\nresponses = ['CD']\nmodel = 'interaction'",
        stop="pse_target = { CD = 1e-12 }\naugment = 3\naugment_rounds = 1\ncriterion = 'd'",
    )


def test_augmentation_adds_points_where_variance_is_highest_when_the_target_is_not_met(tmp_path):
    path = write_augmenting_campaign(tmp_path)
    out = tmp_path / "out"
    result = run_campaign(path, out, rig=fast_rig(), progress=False)
    assert result.status == "complete: PSE target not met"
    ds = ts.load(out)
    assert ds.sizes["point"] == 5 + 3
    steps = steps_table(out)
    added = steps[(steps.kind == "data") & (steps.origin == "augment-1")]
    assert len(added) == 3 and (added.state == "reduced").all()
    events = [json.loads(line) for line in (out / "events.log").read_text().splitlines()]
    aug = [e for e in events if e["kind"] == "augment"]
    assert len(aug) == 1 and len(aug[0]["detail"]["points"]) == 3
    # D-augmentation of a 2^2 + centre design for alpha*beta goes to the corners of the box
    new = pd.DataFrame(aug[0]["detail"]["points"])
    assert np.all(np.isin(new.alpha.round(6), [-4.0, 16.0]))
    assert np.all(np.isin(new.beta.round(6), [-6.0, 6.0]))


def test_the_demo_campaign_plans_inside_the_envelope():
    from tunnelsid.campaign.plan import load_test_matrix, plan_steps
    from tunnelsid.rig.safety import Safety

    cfg = load_campaign(REPO / "designs" / "demo.toml")
    matrix, factors, design = load_test_matrix(cfg)
    assert factors == ["alpha", "beta", "de"]
    assert matrix.check_standard.sum() >= 2 and matrix.replicate.max() >= 1
    steps = plan_steps(cfg, matrix, factors)
    assert [s["kind"] for s in steps].count("data") == len(matrix)
    assert steps[0]["kind"] == "zero" and steps[-1]["kind"] == "zero"
    safety = Safety(load_rig_file(cfg.rig))
    state = {}
    for s in steps:
        state.update(s["setpoints"])
        assert safety.violations(state) == [], s


@pytest.mark.network
@pytest.mark.parametrize("fault", ["silent_peer", "drop_connection", "modbus_exception"])
def test_link_fault_over_modbus_gives_a_rig_fault_and_a_resumable_folder(tmp_path, fault):
    from tunnelsid.rig import open_rig, serve_in_background

    served = tmp_path / "served.toml"
    served.write_text(fast_rig_text(), encoding="utf-8")
    client = REPO / "rigs" / "sim-modbus.toml"  # same balance and model as rigs/sim.toml
    campaign = write_campaign(tmp_path, SMALL, tares="alpha = [-4.0, 12.0]")
    out = tmp_path / "out"
    handle = serve_in_background(served, port=0, truth=truth, speed=50.0)
    try:

        def link():
            return open_rig(client, port=handle.port, timeout=0.2, retries=1, backoff=0.01)

        with pytest.raises(RigFault):
            run_campaign(
                campaign,
                out,
                rig=FaultAfter(link(), 3, fault, tunnel=handle.tunnel),
                progress=False,
            )
        events = [json.loads(line) for line in (out / "events.log").read_text().splitlines()]
        assert [e["kind"] for e in events].count("fault") == 1
        assert 0 < ts.load(out).sizes["point"] < len(SMALL)
        handle.tunnel.clear()  # the operator clears the fault, then resumes
        result = run_campaign(campaign, out, resume=True, rig=link(), progress=False)
    finally:
        handle.stop()
    assert result.status == "complete"
    ds = ts.load(out)
    assert sorted(ds.run_order.values.tolist()) == SMALL.run_order.tolist()
    assert (steps_table(out).acquisitions == 1).all()


def test_live_model_from_sufficient_statistics_finds_the_lift_slope(tmp_path):
    path = write_campaign(
        tmp_path,
        live="every = 6\nresponses = ['CL']\nmethod = 'mof'\nmax_order = 2",
    )
    result = run_campaign(path, tmp_path / "out", rig=fast_rig(), progress=False)
    report = result.live[-1]
    assert report["method"] == "mof" and report["n_points"] == len(MATRIX)
    model = report["models"]["CL"]
    # the truth is CL = 0.1 + 4 alpha(rad): MOF keeps alpha, and the fit error is at the
    # noise level (2e-4 per point, see the first test), far below the CL spread (~0.5)
    assert "alpha" in model["terms"]
    assert model["rms_fit"] < 2e-3


def test_a_raw_link_error_from_a_driver_is_a_rig_fault_with_a_resumable_folder(campaign, tmp_path):
    class DeadLink:  # the driver's socket dies: an OSError, not a RigFault
        def inject(self, name, **params):
            raise ConnectionResetError("connection reset by peer")

    out = tmp_path / "out"
    with pytest.raises(RigFault, match="rig link error: ConnectionResetError"):
        run_campaign(
            campaign, out, rig=FaultAfter(fast_rig(), 2, "-", tunnel=DeadLink()), progress=False
        )
    result = run_campaign(campaign, out, resume=True, rig=fast_rig(), progress=False)
    assert result.status == "complete"
    assert sorted(ts.load(out).run_order.values.tolist()) == MATRIX.run_order.tolist()


@pytest.mark.network
def test_a_rig_that_cannot_be_reached_leaves_no_campaign_folder(campaign, tmp_path, capsys):
    import socket

    with socket.socket() as sock:  # a free port with nobody listening
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    rig = REPO / "rigs" / "sim-modbus.toml"
    out = tmp_path / "out"
    code = main(["run", str(campaign), "--out", str(out), "--rig", str(rig), "--port", str(port)])
    assert code == 3, capsys.readouterr().err
    assert not out.exists()


def test_reduction_recovers_the_simulated_tunnels_own_f16_truth(tmp_path):
    """End to end against an independent implementation: the rig simulates balance loads from
    its truth (transfer to the BMC, weight, C1/C2 bridges, noise); the chain must give back
    the truth's body-axis coefficients at the measured attitudes."""
    from tunnelsid.rig import open_rig
    from tunnelsid.rig.truth import load_truth

    matrix = pd.DataFrame(
        {
            "alpha": [-4.0, 4.0, 12.0, 20.0, 8.0, 16.0],
            "beta": [0.0, 6.0, -6.0, 3.0, -3.0, 0.0],
            "de": [5.0, -5.0, 0.0, 10.0, -10.0, 0.0],
            "run_order": [1, 2, 3, 4, 5, 6],
        }
    )
    path = write_campaign(tmp_path, matrix, tares="alpha = [-4.0, 4.0, 12.0, 20.0]")
    raw = tomllib.loads(fast_rig_text())
    result = run_campaign(path, tmp_path / "out", rig=open_rig(raw), progress=False)
    ds = result.dataset
    truth_of = load_truth(load_rig_file(SIM_RIG).truth)
    state = {k: ds[k].values for k in ("alpha", "beta", "de", "da", "dr")}
    expected_body = truth_of(state)
    n = 50  # samples per point
    for name in ("CX", "CZ", "Cm", "Cl", "Cn"):
        err = ds[name].values - np.asarray(expected_body[name])
        sigma = ds[f"{name}_std"].values / np.sqrt(n)  # noise of the point mean
        # 6 sigma of the mean, plus 2e-4 for the weight-tare fit and the sim's settling lag
        assert np.all(np.abs(err) < 6 * sigma + 2e-4), (name, err, sigma)


def test_max_points_is_a_hard_cap(tmp_path):
    path = write_campaign(tmp_path, stop="max_points = 2")
    result = run_campaign(path, tmp_path / "out", rig=fast_rig(), progress=False)
    assert result.status == "stopped: max_points 2 reached"
    assert ts.load(tmp_path / "out").sizes["point"] == 2
    # the wind-off zero at the end is still taken: the balance ends the campaign zeroed
    steps = steps_table(tmp_path / "out")
    assert steps.kind.iloc[-1] == "zero" and steps.state.iloc[-1] == "reduced"


class RecordingRig:
    """A rig (test double) that keeps every status its ``set`` returned and counts connects."""

    def __init__(self, rig):
        self.__dict__["rig"] = rig
        self.__dict__["statuses"] = []
        self.__dict__["connects"] = 0

    def connect(self):
        self.__dict__["connects"] += 1
        self.rig.connect()

    def set(self, setpoints):
        status = self.rig.set(setpoints)
        self.statuses.append(status)
        return status

    def __getattr__(self, name):
        return getattr(self.rig, name)

    def __setattr__(self, name, value):  # settle_rule and the like land on the rig itself
        setattr(self.rig, name, value)


def test_the_settle_rule_the_runner_uses_is_the_rigs_with_the_campaigns_changes(tmp_path):
    from tunnelsid.rig.base import SettleRule, SettleStatus

    rig = RecordingRig(fast_rig())
    own = rig.settle_rule
    assert own == SettleRule.from_config(rig.config)
    path = write_campaign(tmp_path, acquisition="samples = 50\nrate = 250.0\nhold = 0.2")
    run_campaign(path, tmp_path / "out", rig=rig, progress=False)
    # every step settled through the rig's own Status, by the rig's rule with the campaign's
    # hold; tolerances and timeout stay the rig file's (the campaign gave none)
    assert rig.statuses and all(isinstance(s, SettleStatus) and s.done for s in rig.statuses)
    used = own.changed(hold=0.2)
    assert all(s.rule == used for s in rig.statuses)
    status = rig.statuses[-1]
    assert status.describe()["tolerance"] == {
        k: used.tolerance_of(k, v) for k, v in status.targets.items()
    }
    meta = sqlite3.connect(tmp_path / "out" / "journal.sqlite").execute(
        "SELECT value FROM meta WHERE key = 'settle_rule'"
    )
    assert json.loads(meta.fetchone()[0]) == used.describe()
    assert rig.settle_rule == own  # a rig passed in gets its own rule back
    assert rig.connects == 0  # ... and is used as it came: connected by open_rig


def test_a_campaign_connects_the_rig_it_opens_once(tmp_path, monkeypatch):
    from tunnelsid.rig.inproc import SimRig

    connects = []
    real = SimRig.connect
    monkeypatch.setattr(SimRig, "connect", lambda self: connects.append(self) or real(self))
    rig_file = tmp_path / "fast.toml"
    rig_file.write_text(fast_rig_text(), encoding="utf-8")
    path = write_campaign(tmp_path)
    result = run_campaign(path, tmp_path / "out", rig=rig_file, progress=False)
    assert result.status == "complete"
    assert len(connects) == 1


@pytest.mark.parametrize("where", ["final points write", "augment decision"])
def test_a_stop_signal_at_the_end_of_a_campaign_stops_it_and_resume_finishes_it(
    tmp_path, monkeypatch, where
):
    """A SIGTERM that comes while the run writes its last points.nc, or while it decides
    that no more points are to be added, waits for that work (a signal acts at once only
    in a rig wait) and then stops the run as any stop signal does: it once set a flag that
    nothing read, and the run reported complete. The resume finishes the campaign, takes
    no point again and gives the verdict on the PSE target an uninterrupted run gives."""
    import signal

    from tunnelsid.campaign import runner as runner_module
    from tunnelsid.campaign.folder import folder_report
    from tunnelsid.errors import RigFault

    path = write_augmenting_campaign(tmp_path)
    out, sent = tmp_path / "out", []

    def send_once():
        if not sent:
            sent.append(True)
            os.kill(os.getpid(), signal.SIGTERM)

    if where == "final points write":
        real = runner_module.write_points

        def write_points(folder, journal, *args):
            if all(s.done for s in journal.steps()):
                send_once()
            return real(folder, journal, *args)

        monkeypatch.setattr(runner_module, "write_points", write_points)
    else:
        real = runner_module._Runner._maybe_augment

        def maybe_augment(self):
            added = real(self)
            if not added:  # the design and its round are done: nothing more to add
                send_once()
            return added

        monkeypatch.setattr(runner_module._Runner, "_maybe_augment", maybe_augment)
    with pytest.raises(RigFault, match="stopped by SIGTERM - safe sequence done"):
        run_campaign(path, out, rig=fast_rig(), progress=False)
    assert sent
    events = [json.loads(line) for line in (out / "events.log").read_text().splitlines()]
    assert events[-1]["kind"] == "stop" and "stopped by SIGTERM" in events[-1]["message"]
    assert not any("session ended" in e["message"] for e in events)
    assert folder_report(out)["status"] == "resumable"  # every step taken, the run not ended
    monkeypatch.undo()
    result = run_campaign(path, out, resume=True, rig=fast_rig(), progress=False)
    assert result.status == "complete: PSE target not met" and result.taken == 0
    assert folder_report(out)["status"] == "complete"
    assert ts.load(out).sizes["point"] == 5 + 3
    assert (steps_table(out).acquisitions == 1).all()
