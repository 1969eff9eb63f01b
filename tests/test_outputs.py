"""Outputs never destroy inputs: every writer refuses to replace what is not its own earlier
output (``--force`` overrides), option paths stay under ``-o``, a killed writer's temporary
files go at the next write, and a folder is replaced with no instant where neither exists."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tunnelsid import outputs
from tunnelsid.cli import main
from tunnelsid.errors import BadInput
from tunnelsid.outputs import MARKER, atomic_dir, check_output, child_path

GRID_TOML = """
[grid.alpha]
values = [-4.0, 0.0, 4.0, 8.0]
[grid.beta]
values = [-5.0, 0.0, 5.0]
[reference]
S = 0.5
b = 1.5
c = 0.35
"""


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Points, a model, a grid and a database on disk."""
    tmp = tmp_path_factory.mktemp("outputs")
    rng = np.random.default_rng(3)
    n = 60
    df = pd.DataFrame({"alpha": rng.uniform(-4, 8, n), "beta": rng.uniform(-5, 5, n)})
    df["CL"] = 0.1 + 0.08 * df.alpha + rng.normal(0, 1e-3, n)
    df.to_csv(tmp / "points.csv", index=False)
    assert (
        main(
            ["fit", str(tmp / "points.csv"), "--response", "CL", "--terms", "1,alpha"]
            + ["-o", str(tmp / "CL.json")]
        )
        == 0
    )
    (tmp / "grid.toml").write_text(GRID_TOML, encoding="utf-8")
    assert (
        main(
            ["database", str(tmp / "CL.json"), "--grid", str(tmp / "grid.toml")]
            + ["-o", str(tmp / "db.nc")]
        )
        == 0
    )
    return tmp


def campaign_like(folder: Path) -> dict[str, bytes]:
    """A folder with a journal and raw samples (what a typo must never delete)."""
    (folder / "raw").mkdir(parents=True)
    files = {"journal.sqlite": b"SQLite format 3\x00...", "raw/step_00000.nc": b"\x89HDF\r\n"}
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return files


def intact(folder: Path, files: dict[str, bytes]) -> bool:
    return all((folder / n).read_bytes() == data for n, data in files.items())


@pytest.mark.parametrize("argv", [["export", "{db}", "--format", "zarr"], ["database"]])
def test_zarr_output_onto_a_campaign_folder_is_refused_and_the_folder_survives(
    inputs, tmp_path, capsys, argv
):
    target = tmp_path / "campaign.zarr"
    files = campaign_like(target)
    if argv[0] == "database":
        argv = ["database", str(inputs / "CL.json"), "--grid", str(inputs / "grid.toml")]
    argv = [a.format(db=inputs / "db.nc") for a in argv] + ["-o", str(target)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and str(target) in err and "--force" in err
    assert intact(target, files)
    assert main([*argv, "--force"]) == 0  # the operator insists: replaced by the store
    assert (target / MARKER).exists() and not (target / "journal.sqlite").exists()


@pytest.mark.parametrize(
    "argv", [["calibrate", "SCHEDULE.toml"], ["regenerate", "DIR", "--spec", "REGEN.toml"]]
)
def test_a_command_writing_a_folder_never_writes_into_one_that_is_not_its_own(
    tmp_path, capsys, argv
):
    """calibrate --out and regenerate --out are checked before any work (their inputs are
    not even read): another program's folder and a file are refused in one line."""
    target = tmp_path / "campaign"
    files = campaign_like(target)
    assert main([*argv, "--out", str(target)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and str(target) in err and "--force" in err
    assert intact(target, files)
    notes = tmp_path / "notes.txt"
    notes.write_text("mine", encoding="utf-8")
    assert main([*argv, "--out", str(notes)]) == 2
    assert "is a file, not a tunnelsid output folder" in capsys.readouterr().err
    assert notes.read_text(encoding="utf-8") == "mine"
    if argv[0] == "calibrate":  # --resume: calibrate checks the folder it continues itself
        assert main([*argv, "--out", str(target), "--resume"]) == 2
        err = capsys.readouterr().err
        assert "SCHEDULE.toml" in err and "--out" not in err


def test_a_calibration_folder_is_replaced_by_no_other_writer(tmp_path, capsys):
    """A calibration folder carries the output marker and a journal: the marker made it
    look like any tunnelsid output folder, so an atomic folder writer given it (or
    ``regenerate --out``) replaced it, measured samples and all. Only the command that owns
    the journal (``calibrate``, which checks the folder by it) is let past the check."""
    target = tmp_path / "cal"
    files = campaign_like(target)
    (target / MARKER).write_text("tunnelsid calibrate\n", encoding="utf-8")
    with pytest.raises(BadInput, match="is the campaign folder"):
        check_output(target, "folder")
    with pytest.raises(BadInput, match="is the campaign folder"):
        with atomic_dir(target) as tmp:
            (tmp / "new.txt").write_text("replacement", encoding="utf-8")
    assert intact(target, files) and not (target / "new.txt").exists()
    argv = ["regenerate", "DIR", "--spec", "REGEN.toml", "--out", str(target)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "is the campaign folder" in err
    assert intact(target, files)
    assert check_output(target, "folder", owns_journal=True) == target


def test_a_zarr_export_replaces_its_own_earlier_store(inputs, tmp_path):
    target = tmp_path / "db.zarr"
    for _ in range(2):
        assert main(["export", str(inputs / "db.nc"), "-o", str(target)]) == 0
    assert (target / MARKER).exists() and (target / ".zgroup").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db.zarr"]  # no leftovers


@pytest.mark.parametrize(
    "argv, kind",
    [
        (["fit", "{points}", "--response", "CL", "--terms", "1,alpha", "-o"], "a directory"),
        (["export", "{db}", "--format", "csv", "-o"], "a directory"),
        (["design", "{repo}/designs/ccd_alpha_beta.toml", "-o"], "a directory"),
    ],
)
def test_an_output_naming_a_directory_is_bad_input(inputs, tmp_path, capsys, argv, kind):
    target = tmp_path / ("x.csv" if "design" in argv else "x.json")
    target.mkdir()
    repo = Path(__file__).resolve().parents[1]
    argv = [a.format(points=inputs / "points.csv", db=inputs / "db.nc", repo=repo) for a in argv]
    assert main([*argv, str(target)]) == 2
    err = capsys.readouterr().err
    assert "is a directory" in err and str(target) in err and "Traceback" not in err


def test_a_model_is_not_written_over_a_netcdf_file(inputs, tmp_path, capsys):
    data = tmp_path / "points.nc"
    data.write_bytes((inputs / "db.nc").read_bytes())
    argv = ["fit", str(inputs / "points.csv"), "--response", "CL", "--terms", "1,alpha"]
    assert main([*argv, "-o", str(data)]) == 2
    assert "not a JSON file written by tunnelsid" in capsys.readouterr().err
    assert data.read_bytes() == (inputs / "db.nc").read_bytes()
    assert main([*argv, "-o", str(inputs / "CL.json")]) == 0  # its own earlier output is fine


def test_aircraft_name_cannot_leave_the_output_folder(inputs, tmp_path, capsys):
    root = tmp_path / "deep" / "er"
    for name in ("../../..", "a/b", "..", "/etc"):
        argv = ["export", str(inputs / "db.nc"), "--format", "jsbsim", "--aircraft", name]
        assert main([*argv, "-o", str(root)]) == 2
        assert repr(name) in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.rglob("*")) == []
    with pytest.raises(BadInput):
        child_path(tmp_path, "../x", "--aircraft")
    assert child_path(tmp_path, "my_plane.v2", "--aircraft") == tmp_path / "my_plane.v2"


def test_a_killed_writers_temporary_files_go_at_the_next_write(inputs, tmp_path):
    target = tmp_path / "db.zarr"
    dead = 2**22 + 12345  # above pid_max's default: no such process
    while True:
        try:
            os.kill(dead, 0)
            dead += 1
        except ProcessLookupError:
            break
    stale_dir = tmp_path / f".db.zarr.tmp-{dead}-abc"
    stale_dir.mkdir()
    (stale_dir / "chunk").write_bytes(b"x")
    stale_file = tmp_path / f".out.csv.tmp-{dead}-xyz.csv"
    stale_file.write_text("partial", encoding="utf-8")
    live = tmp_path / f".db.zarr.tmp-{os.getpid()}-live"  # a writer still at work
    live.mkdir()
    assert main(["export", str(inputs / "db.nc"), "-o", str(target)]) == 0
    assert not stale_dir.exists() and live.exists()
    assert main(["export", str(inputs / "db.nc"), "-o", str(tmp_path / "out.csv")]) == 0
    assert not stale_file.exists()


def test_a_replacement_killed_between_its_renames_is_repaired_by_the_next_write(tmp_path):
    """Where the filesystem cannot exchange two names, the old folder is renamed aside
    first; the next writer finds it there without the new one and puts it back."""
    target = tmp_path / "store"
    dead = 2**22 + 54321
    aside = tmp_path / f".store.old-{dead}"
    aside.mkdir()
    (aside / MARKER).write_text("tunnelsid\n", encoding="utf-8")
    (aside / "data").write_text("old", encoding="utf-8")
    outputs.remove_stale_temps(target)
    assert (target / "data").read_text() == "old" and not aside.exists()


def test_a_folder_is_replaced_by_an_exchange_with_no_instant_without_it(tmp_path, monkeypatch):
    target = tmp_path / "store"
    with atomic_dir(target) as tmp:
        (tmp / "v").write_text("1", encoding="utf-8")
    seen = []
    real = os.replace

    def replace(src, dst):  # the fallback's two renames would leave a gap: never used here
        seen.append((src, dst))
        return real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with atomic_dir(target) as tmp:
        (tmp / "v").write_text("2", encoding="utf-8")
    assert (target / "v").read_text() == "2"
    assert not [s for s in seen if Path(s[0]) == target]  # the old one was never moved away
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]


CSV_TABLES = {
    "points": "alpha,beta,CL\n0.0,1.0,0.1\n4.0,-1.0,0.42\n",
    "header only": "alpha,CL\n",
    "windows lines and a byte-order mark": "\ufeffalpha,CL\r\n1,2\r\n\r\n3,4\r\n",
    "quoted names and cells": '"alpha, deg",note\n1,"a, b"\n2,"two\nlines"\n',
    "longer than the head read (its cut last line not judged)": "alpha,CL\n"
    + "".join(f"{i * 0.1:.6f},{i * 0.01:.6f}\n" for i in range(800)),
}
NOT_CSV_TABLES = {
    "prose": "Notes on the test.\nWe ran alpha sweeps, then beta ones, and looked.\n",
    "one column": "alpha\n1\n2\n",
    "ragged rows": "alpha,CL\n1,2\n3,4,5\n",
    "a column named twice": "alpha,CL,alpha\n1,2,3\n",
    "an unnamed column (a written index)": ",alpha,CL\n0,1,2\n",
    "TOML": '[design]\nkind = "ccd"\nruns = 12\n',
    "a JSON model": json.dumps({"response": "CL", "terms": ["1", "alpha"]}, indent=1),
}


@pytest.mark.parametrize("name", CSV_TABLES)
def test_a_csv_table_is_replaced_by_a_csv_output(tmp_path, name):
    path = tmp_path / "t.csv"
    path.write_text(CSV_TABLES[name], encoding="utf-8")
    assert outputs.has_signature(path, "csv")
    assert check_output(path, "csv") == path


@pytest.mark.parametrize("name", NOT_CSV_TABLES)
def test_a_text_file_that_is_no_csv_table_is_not_replaced_by_one(tmp_path, name):
    path = tmp_path / "t.csv"
    path.write_text(NOT_CSV_TABLES[name], encoding="utf-8")
    assert not outputs.has_signature(path, "csv")
    with pytest.raises(BadInput, match="not a CSV file written by tunnelsid"):
        check_output(path, "csv")
    assert check_output(path, "csv", force=True) == path


def test_the_csv_files_tunnelsid_writes_are_its_own_to_replace(inputs, tmp_path):
    """The design matrix and the database's tidy CSV pass the signature they are checked by
    when written again."""
    repo = Path(__file__).resolve().parents[1]
    matrix, tidy = tmp_path / "m.csv", tmp_path / "db.csv"
    for _ in range(2):
        assert (
            main(["design", str(repo / "designs" / "ccd_alpha_beta.toml"), "-o", str(matrix)]) == 0
        )
        assert main(["export", str(inputs / "db.nc"), "-o", str(tidy)]) == 0
    assert outputs.has_signature(matrix, "csv") and outputs.has_signature(tidy, "csv")


def test_check_output_signatures():
    """What each kind accepts to replace: its format, an empty file, nothing else."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        (d / "m.json").write_text(json.dumps({"response": "CL"}), encoding="utf-8")
        (d / "t.csv").write_text("alpha,CL\n1,2\n", encoding="utf-8")
        (d / "b.bin").write_bytes(bytes(range(256)))
        (d / "e.nc").write_bytes(b"")
        assert check_output(d / "m.json", "json") == d / "m.json"
        assert check_output(d / "t.csv", "csv") == d / "t.csv"
        assert check_output(d / "e.nc", "netcdf") == d / "e.nc"
        assert check_output(d / "new" / "x.nc", "netcdf") == d / "new" / "x.nc"
        for name, kind in (("t.csv", "json"), ("b.bin", "csv"), ("m.json", "netcdf")):
            with pytest.raises(BadInput, match="refusing to replace"):
                check_output(d / name, kind)
            check_output(d / name, kind, force=True)
        with pytest.raises(BadInput, match="is a file, not a folder"):
            check_output(d / "m.json" / "x.csv", "csv")
