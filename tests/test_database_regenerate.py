"""Offline regeneration of many campaigns' models and databases on a dask cluster."""

from __future__ import annotations

import json
import re

import numpy as np
import pandas as pd
import pytest
import xarray as xr

from tunnelsid import data as tsdata
from tunnelsid.cli import main
from tunnelsid.database import build_database
from tunnelsid.errors import BadInput
from tunnelsid.model import fit_terms
from tunnelsid.outputs import check_output
from tunnelsid.workflows.regeneration import (
    campaign_folders,
    load_spec,
    local_cluster,
    regenerate,
)

pytest.importorskip("distributed")

MODELS = {"CL": ["1", "alpha", "alpha^2", "de"], "Cm": {"terms": ["1", "alpha", "de"]}}
GRID = {
    "grid": {"alpha": {"start": -4, "stop": 20, "step": 4}, "de": {"values": [-10, 0, 10]}},
    "evaluation": {"chunk_cells": 5},
}


def make_campaign(folder, seed: int, cl_alpha: float):
    """A campaign folder as the runner leaves it (points.nc) from a known truth."""
    rng = np.random.default_rng(seed)
    n = 60
    df = pd.DataFrame({"alpha": rng.uniform(-4, 20, n), "de": rng.uniform(-10, 10, n)})
    df["CL"] = 0.1 + cl_alpha * df.alpha - 0.001 * df.alpha**2 + 0.01 * df.de
    df["CL"] += rng.normal(0, 1e-3, n)
    df["Cm"] = 0.02 - 0.005 * df.alpha - 0.02 * df.de + rng.normal(0, 1e-3, n)
    folder.mkdir(parents=True)
    tsdata.write_table(df, folder / "points.nc")
    return df


@pytest.fixture
def campaigns(tmp_path):
    root = tmp_path / "campaigns"
    frames = {f"run{k}": make_campaign(root / f"run{k}", k, 0.07 + 0.01 * k) for k in range(3)}
    (root / "notes").mkdir()  # not a campaign folder: ignored
    return root, frames


def test_regenerate_rebuilds_every_campaign_on_a_two_worker_local_cluster(
    tmp_path, campaigns, capsys
):
    root, frames = campaigns
    out = tmp_path / "out"
    summary = regenerate(
        [root], out, models=MODELS, grid=GRID, n_workers=2, processes=False, progress=True
    )
    assert [c["name"] for c in summary["campaigns"]] == ["run0", "run1", "run2"]
    assert json.loads((out / "regeneration.json").read_text())["n_cells"] == 21
    for c in summary["campaigns"]:
        df = frames[c["name"]]
        expected = build_database(
            [fit_terms(df, "CL", MODELS["CL"]), fit_terms(df, "Cm", MODELS["Cm"]["terms"])],
            GRID,
            support=df,
        )
        with xr.open_dataset(c["database"]) as db:
            for name in expected.data_vars:
                np.testing.assert_allclose(db[name], expected[name], rtol=1e-12, err_msg=name)
            assert db.attrs["campaign"] == c["name"]
            assert db.attrs["data"].startswith("recorded point table")
        assert c["n_points"] == 60 and not c["blocks_on_all_workers"]  # netCDF: serial
    # each campaign's own truth shows through: CL slope 0.07, 0.08, 0.09
    slopes = []
    for c in summary["campaigns"]:
        m = json.loads((out / c["name"] / "model_CL.json").read_text())
        slopes.append(m["coefficients"][m["terms"].index("alpha")])
    np.testing.assert_allclose(slopes, [0.07, 0.08, 0.09], atol=5e-4)  # se ~1e-4 at 60 points
    assert "campaign" in capsys.readouterr().err  # tqdm progress on stderr


def test_regenerate_uses_a_given_scheduler_address(tmp_path, campaigns):
    from distributed import Client, LocalCluster

    root, _ = campaigns
    with LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None
    ) as cluster:
        summary = regenerate(
            root,
            tmp_path / "out",
            scheduler=cluster.scheduler_address,
            models=MODELS,
            grid=GRID,
            progress=False,
        )
        with Client(cluster) as client:
            assert client.scheduler_info()["workers"]  # the cluster outlived the call
    assert len(summary["campaigns"]) == 3


def test_regenerate_with_a_custom_reducer_rereduces_each_folder(tmp_path, campaigns):
    root, frames = campaigns
    summary = regenerate(
        root,
        tmp_path / "out",
        models={"CL": ["1", "alpha"]},
        grid=GRID,
        reducer=_halve_cl,
        n_workers=1,
        processes=False,
        progress=False,
        db_format="zarr",
    )
    for c in summary["campaigns"]:
        df = frames[c["name"]].assign(CL=frames[c["name"]].CL / 2)
        want = fit_terms(df, "CL", ["1", "alpha"]).coefficients
        got = json.loads((tmp_path / "out" / c["name"] / "model_CL.json").read_text())
        np.testing.assert_allclose(got["coefficients"], want, rtol=1e-12)
        assert c["source"] == "halved"
        with xr.open_zarr(c["database"]) as db:
            assert db.CL.shape == (7, 3) and db.attrs["data"] == "halved"


def _halve_cl(folder):
    ds = tsdata.load(folder)
    return ds.assign(CL=ds.CL / 2), "halved"


def test_cli_regenerate_reads_the_spec_and_prints_json(tmp_path, campaigns, capsys):
    root, _ = campaigns
    (tmp_path / "GRID.toml").write_text("[grid.alpha]\nvalues = [0, 5, 10]\n[fixed]\nde = 0\n")
    spec = tmp_path / "REGEN.toml"
    spec.write_text('grid = "GRID.toml"\nlevel = 0.9\n[models.CL]\nterms = ["1", "alpha", "de"]\n')
    code = main(
        [
            "regenerate",
            str(root),
            "--spec",
            str(spec),
            "--out",
            str(tmp_path / "o"),
            "--in-process",
            "--json",
        ]
    )
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and len(out["campaigns"]) == 3 and out["n_cells"] == 3
    assert check_output(tmp_path / "o", "folder") == tmp_path / "o"  # marked as tunnelsid's
    with xr.open_dataset(out["campaigns"][0]["database"]) as db:
        assert db.CL_lower.attrs["level"] == 0.9


def test_bad_regeneration_inputs_are_refused(tmp_path, campaigns, capsys):
    root, _ = campaigns
    spec = tmp_path / "REGEN.toml"
    spec.write_text('[models.CL]\nterms = ["1"]\nfactors = ["alpha"]\n[grid.alpha]\nvalues=[0]\n')
    with pytest.raises(BadInput, match="exactly one of terms or factors"):
        load_spec(spec)
    with pytest.raises(BadInput, match="holds no campaign folder"):
        campaign_folders(root / "notes")
    spec.write_text('[models.CL]\nterms = ["1"]\n')
    assert main(["regenerate", str(root), "--spec", str(spec), "--out", str(tmp_path / "o")]) == 2
    assert "needs grid" in capsys.readouterr().err


def test_bad_input_in_a_worker_is_the_one_line_error_without_a_worker_traceback(
    tmp_path, campaigns, capfd
):
    """A BadInput raised inside a dask task (a model of a response the data lack) reaches
    the user as the command's one line, naming the campaign; the worker logs nothing."""
    root, _ = campaigns
    spec = tmp_path / "REGEN.toml"
    spec.write_text('[grid.alpha]\nvalues = [0, 5]\n[fixed]\nde = 0\n[models.CX]\nterms = ["1"]\n')
    argv = ["regenerate", str(root), "--spec", str(spec), "--out", str(tmp_path / "o")]
    code = main([*argv, "--in-process", "--json"])
    out, err = capfd.readouterr()  # file-descriptor level: the worker's log handler too
    assert code == 2 and out == ""
    assert re.fullmatch(
        r"tunnelsid regenerate: error: campaign run\d: data has no column 'CX'\n", err
    ), err


def test_the_local_cluster_listens_on_the_loopback_only():
    """Scheduler and workers, and their HTTP servers, bind 127.0.0.1 (threads: inproc://)."""
    with local_cluster(1, processes=False) as cluster:
        servers = [cluster.scheduler.http_server]
        servers += [w.http_server for w in cluster.workers.values()]
        hosts = {sock.getsockname()[0] for s in servers for sock in s._sockets.values()}
        assert hosts == {"127.0.0.1"}
        assert cluster.scheduler_address.startswith("inproc://")


def test_regenerate_re_reduces_real_campaign_folders_from_their_raw_samples(tmp_path):
    """A campaign run on the simulated tunnel, regenerated: with its own reduction settings
    the database equals one built from its points.nc; with the blockage correction switched
    on every coefficient drops by (1 + eps)^2 (q_c = q_u (1 + eps)^2)."""
    runner = pytest.importorskip("tunnelsid.campaign.runner")
    rig_mod = pytest.importorskip("tunnelsid.rig")
    import re
    import tomllib
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    rig_file = repo / "rigs" / "sim.toml"
    if not rig_file.exists():
        pytest.skip("rigs/sim.toml is absent")
    # the simulated rig on a virtual clock with fast servos and fan (no waiting)
    fast = {
        ("flow", "rate"): "20000.0",
        ("flow", "tau"): "0.05",
        ("axes", "rate"): "200.0",
        ("axes", "wn"): "40.0",
        ("sim", "speed"): "0.0",
    }
    lines, section = [], ""
    for line in rig_file.read_text(encoding="utf-8").splitlines():
        head = re.match(r"^\s*\[+\s*([\w.]+)\s*\]+", line)
        section = head.group(1).split(".")[0] if head else section
        key = re.match(r"^\s*(\w+)\s*=", line)
        if key and (section, key.group(1)) in fast:
            line = f"{key.group(1)} = {fast[(section, key.group(1))]}"
        lines.append(line)
    rig = rig_mod.open_rig(tomllib.loads("\n".join(lines)))
    matrix = pd.DataFrame({"alpha": [0.0, 4, 8, 12, -2, 6], "beta": 0.0})
    matrix["run_order"], matrix["replicate"] = range(1, 7), 0
    camp = tmp_path / "setup"
    camp.mkdir()
    matrix.to_csv(camp / "matrix.csv", index=False)
    sections = {
        "campaign": f'name = "wt1"\nrig = "{rig_file}"\nrig_overrides = {{ speed = 0 }}',
        "design": 'matrix = "matrix.csv"',
        "conditions": "qbar = 800.0",
        "acquisition": "samples = 40\nrate = 250.0\nhold = 0.2\nsettle_timeout = 5.0",
        "zeros": "every = 6",
        "tares": "alpha = [-4.0, 8.0, 16.0]",
    }
    (camp / "campaign.toml").write_text("".join(f"[{k}]\n{v}\n\n" for k, v in sections.items()))
    folder = tmp_path / "campaigns" / "wt1"
    assert runner.run_campaign(camp / "campaign.toml", folder, rig=rig, progress=False).status == (
        "complete"
    )
    models, grid = {"CL": ["1", "alpha"]}, {"grid": {"alpha": {"values": [0.0, 5.0, 10.0]}}}
    plain = regenerate(
        folder,
        tmp_path / "a",
        models=models,
        grid=grid,
        n_workers=1,
        processes=False,
        progress=False,
    )
    blocked = regenerate(
        folder,
        tmp_path / "b",
        models=models,
        grid=grid,
        n_workers=1,
        processes=False,
        progress=False,
        reduction={"blockage": True, "eps_solid": 0.01, "tunnel_area": 2.0},
    )
    assert plain["campaigns"][0]["source"] == "re-reduced from the raw samples"
    assert "blockage=True" in blocked["campaigns"][0]["source"]
    recorded = tsdata.load(folder)
    direct = build_database([fit_terms(recorded, "CL", ["1", "alpha"])], grid)
    with (
        xr.open_dataset(plain["campaigns"][0]["database"]) as a,
        xr.open_dataset(blocked["campaigns"][0]["database"]) as b,
    ):
        np.testing.assert_allclose(a.CL, direct.CL, rtol=1e-12)  # re-reduction == recorded
        np.testing.assert_allclose(b.CL, a.CL / 1.01**2, rtol=1e-9)


def test_a_zarr_database_is_filled_by_the_cluster_workers_in_parallel(tmp_path):
    from distributed import Client, LocalCluster

    from tunnelsid.database import write_database

    df = make_campaign(tmp_path / "c", 0, 0.08)
    models = [fit_terms(df, "CL", MODELS["CL"]), fit_terms(df, "Cm", ["1", "alpha", "de"])]
    grid = {
        "grid": {
            "alpha": {"start": -4, "stop": 20, "num": 25},
            "de": {"start": -10, "stop": 10, "num": 21},
        },
        "evaluation": {"chunk_cells": 42},
    }  # 25 blocks of 2 x 21 cells (one short)
    seen = []
    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None
        ) as cluster,
        Client(cluster) as client,
    ):
        path = write_database(
            models,
            grid,
            tmp_path / "db.zarr",
            client=client,
            support=df,
            progress=lambda done, total: seen.append((done, total)),
        )
    serial = build_database(models, grid, support=df)
    with xr.open_zarr(path) as db:
        for name in serial.data_vars:
            np.testing.assert_array_equal(db[name].values, serial[name].values, err_msg=name)
    assert seen[-1] == (525, 525) and len(seen) > 1
    with pytest.raises(BadInput, match="need a .zarr store"):
        write_database(models, grid, tmp_path / "db.nc", client=object())


def test_regenerate_shares_a_big_zarr_grid_among_the_workers(tmp_path, campaigns):
    root, frames = campaigns
    grid = {
        "grid": {
            "alpha": {"start": -4, "stop": 20, "num": 30},
            "de": {"start": -10, "stop": 10, "num": 10},
        },
        "evaluation": {"chunk_cells": 20},
    }  # 15 blocks per campaign: fanned out
    summary = regenerate(
        root,
        tmp_path / "out",
        models={"CL": ["1", "alpha", "de"]},
        grid=grid,
        n_workers=2,
        processes=False,
        progress=False,
        db_format="zarr",
    )
    for c in summary["campaigns"]:
        assert c["blocks_on_all_workers"]
        df = frames[c["name"]]
        expected = build_database([fit_terms(df, "CL", ["1", "alpha", "de"])], grid, support=df)
        with xr.open_zarr(c["database"]) as db:
            np.testing.assert_allclose(db.CL, expected.CL, rtol=1e-12)
            np.testing.assert_array_equal(db.extrapolated, expected.extrapolated)
