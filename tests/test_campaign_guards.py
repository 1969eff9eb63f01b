"""A campaign folder's measured data cannot be written over by the other commands, nor
re-reduced or resumed from files the journal does not vouch for.

The defects these tests pin: ``tunnelsid reduce DIR -o DIR/raw/step_00003.nc`` (a netCDF
file, so "the same kind of thing") replaced the raw samples of a measured step with a point
table, exit 0, without ``--force``; ``design -o DIR/matrix.csv`` replaced the
folder's test matrix. And ``tunnelsid reduce DIR`` re-reduced from raw files whose SHA-256
no longer matched the journal's, with exit 0; an edited rig.toml in the folder (another
calibration) was resumed and re-reduced with, and a journal row that is not JSON was an
internal error.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sqlite3
import stat
import tomllib
from pathlib import Path

import pytest
from test_campaign import SMALL, fast_rig, write_campaign
from test_campaign_integrity import _half_run, _resume_cli

from tunnelsid.campaign import reduce_campaign, run_campaign
from tunnelsid.campaign.journal import Journal, file_sha256
from tunnelsid.cli import main
from tunnelsid.errors import BadInput
from tunnelsid.outputs import JOURNAL, check_output

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    """A finished campaign folder (shared: the tests below must leave it as it is)."""
    tmp = tmp_path_factory.mktemp("guards")
    out = tmp / "out"
    run_campaign(
        write_campaign(tmp, SMALL, tares="alpha = [-4.0, 12.0]"),
        out,
        rig=fast_rig(),
        progress=False,
    )
    return out


def _digests(out: Path) -> dict[str, str]:
    files = [*sorted((out / "raw").iterdir()), out / "matrix.csv", out / "points.nc"]
    return {p.name: file_sha256(p) for p in files}


@pytest.mark.parametrize(
    "argv",
    [
        ["reduce", "{out}", "-o", "{out}/raw/step_00003.nc"],
        ["reduce", "{out}", "-o", "{out}/points.nc", "--zeros", "interpolate"],
        ["design", str(REPO / "designs" / "ccd_alpha_beta.toml"), "-o", "{out}/matrix.csv"],
        ["fit", "{out}", "--response", "CL", "--factors", "alpha", "-o", "{out}/raw/m.json"],
    ],
)
def test_no_command_writes_into_a_campaign_folder_without_force(folder, capsys, argv):
    before = _digests(folder)
    code = main([a.format(out=folder) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and f"campaign folder {folder}" in err
    assert _digests(folder) == before
    assert sorted(p.name for p in (folder / "raw").iterdir()) == sorted(
        n for n in before if n.startswith("step_")
    )


def test_outputs_beside_a_campaign_folder_are_written(folder, tmp_path):
    assert check_output(folder.parent / "model.json", "json") == folder.parent / "model.json"
    assert main(["reduce", str(folder), "-o", str(tmp_path / "re.nc")]) == 0
    assert Journal.FILE == JOURNAL  # the one name outputs recognises a campaign folder by
    with pytest.raises(BadInput, match="is the campaign folder"):
        check_output(folder, "zarr")  # a store swapped in for it
    inside = folder / "raw" / "step_00003.nc"
    assert check_output(inside, "netcdf", force=True) == inside  # the operator insists


def test_reduce_refuses_raw_files_the_journal_does_not_vouch_for(folder, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    raws = sorted((copy / "raw").iterdir())
    shutil.copyfile(raws[0], raws[3])  # another step's samples in place of these
    assert main(["reduce", str(copy)]) == 2
    err = capsys.readouterr().err
    assert f"raw/{raws[3].name}" in err and "differs" in err and "refusing" in err
    with pytest.raises(BadInput, match="disagrees with the folder"):
        reduce_campaign(copy)
    raws[2].unlink()
    with pytest.raises(BadInput, match="missing"):
        reduce_campaign(copy)


def test_a_journal_value_that_is_not_json_is_refused_with_one_line(tmp_path, capsys):
    """Cut short by a few bytes, a journal can still pass SQLite's quick_check with a row
    of garbage; edited by hand, likewise. Both are bad input naming the journal and step."""
    campaign, out = _half_run(tmp_path)
    with contextlib.closing(sqlite3.connect(out / "journal.sqlite")) as db:
        db.execute("UPDATE steps SET reduced = 'not json' WHERE id = 1")
        db.commit()
    code, err = _resume_cli(campaign, out, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "journal.sqlite" in err and "step 1 reduced row is not valid JSON" in err
    assert main(["check", str(out)]) == 2


@pytest.mark.parametrize("name", ["rig.toml", "campaign.toml"])
def test_an_edited_copy_of_the_files_as_run_is_refused_by_resume_and_reduce(tmp_path, capsys, name):
    """The folder's campaign.toml and rig.toml are what the re-reduction reads (the
    calibration, the geometry): edited between runs, they would change the points."""
    campaign, out = _half_run(tmp_path)
    copy = out / name
    copy.write_text(copy.read_text().replace("S = 0.1239", "S = 0.2"), encoding="utf-8")
    if name == "campaign.toml":
        copy.write_text(copy.read_text() + "\n[reduction]\nS = 0.2\n", encoding="utf-8")
    code, err = _resume_cli(campaign, out, capsys)
    assert code == 2 and f"{name} differs from the file the campaign was run with" in err
    with pytest.raises(BadInput, match=f"{name} differs"):
        reduce_campaign(out)
    copy.unlink()
    code, err = _resume_cli(campaign, out, capsys)
    assert code == 2 and f"{name} (the file the campaign was run with) is missing" in err


def test_a_loss_threshold_that_is_not_a_fraction_is_bad_input():
    from conftest import fast_rig_text

    from tunnelsid.rig.config import load_rig_file

    text = fast_rig_text().replace("loss_threshold = 0.5", "loss_threshold = 5")
    with pytest.raises(BadInput, match=r"flow.loss_threshold: 5\.0 must be below 1"):
        load_rig_file(tomllib.loads(text))


def test_an_atomic_write_syncs_its_folder_after_the_rename(tmp_path, monkeypatch):
    """A power cut after the journal records a raw file must find the file: its data is
    synced before the rename, and the rename (the folder's entry) after it."""
    from tunnelsid import data as tsdata

    real, synced = os.fsync, []

    def fsync(fd):
        st = os.fstat(fd)
        synced.append((stat.S_ISDIR(st.st_mode), st.st_ino, (tmp_path / "raw.nc").exists()))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    tsdata.write_text(tmp_path / "raw.nc", "samples\n")
    folder = os.stat(tmp_path).st_ino
    data = (False, os.stat(tmp_path / "raw.nc").st_ino, False)  # the file, before the rename
    assert synced.index(data) < synced.index((True, folder, True))  # the folder, after it
