"""The demo's output folder: an earlier demo is replaced only by a finished one, and a
folder that is not a demo's is never touched (the whole job is replaced by a stand-in)."""

from __future__ import annotations

import os

import pytest

from tunnelsid.errors import BadInput
from tunnelsid.outputs import MARKER
from tunnelsid.workflows import demo as demo_module


def earlier_demo(path):
    path.mkdir()
    (path / MARKER).write_text("tunnelsid demo\n")
    (path / "demo.json").write_text("{}\n")
    (path / "points.nc").write_text("the earlier demo's points\n")
    return path


def leftovers(path):
    return sorted(p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}."))


def test_a_failed_demo_puts_the_earlier_one_back(tmp_path, monkeypatch):
    out = earlier_demo(tmp_path / "demo")
    seen = {}

    def fails(folder, progress, start):
        seen["fresh"] = sorted(p.name for p in folder.iterdir())
        (folder / "partial.txt").write_text("half a demo\n")
        raise RuntimeError("the rig tripped")

    monkeypatch.setattr(demo_module, "_run_into", fails)
    with pytest.raises(RuntimeError, match="the rig tripped"):
        demo_module.run_demo(out, progress=False)
    assert seen["fresh"] == [MARKER]  # the new demo started in an empty, marked folder
    assert (out / "points.nc").read_text() == "the earlier demo's points\n"
    assert not (out / "partial.txt").exists()
    assert leftovers(out) == []


def test_a_finished_demo_replaces_the_earlier_one(tmp_path, monkeypatch):
    out = earlier_demo(tmp_path / "demo")

    def finishes(folder, progress, start):
        (folder / "points.nc").write_text("the new points\n")
        return "result"

    monkeypatch.setattr(demo_module, "_run_into", finishes)
    assert demo_module.run_demo(out, progress=False) == "result"
    assert (out / "points.nc").read_text() == "the new points\n"
    assert not (out / "demo.json").exists()
    assert leftovers(out) == []


def test_a_demo_killed_midway_leaves_its_folder_and_the_next_run_cleans_up(tmp_path, monkeypatch):
    out = earlier_demo(tmp_path / "demo")
    # what a kill between the rename and the end leaves: the partial new demo and the old
    # one aside under a dead writer's pid
    dead = 2**22 + 12345
    os.replace(out, tmp_path / f".demo.old-{dead}")
    out.mkdir()
    (out / MARKER).write_text("tunnelsid demo\n")
    monkeypatch.setattr(demo_module, "_run_into", lambda folder, progress, start: "result")
    assert demo_module.run_demo(out, progress=False) == "result"
    assert leftovers(out) == []


def test_a_folder_that_is_not_a_demos_is_refused_untouched(tmp_path, monkeypatch):
    out = tmp_path / "measurements"
    out.mkdir()
    (out / "run42.csv").write_text("alpha,CL\n0,0.1\n")
    monkeypatch.setattr(demo_module, "_run_into", lambda *a: pytest.fail("ran"))
    with pytest.raises(BadInput, match="not an earlier demo's folder"):
        demo_module.run_demo(out, progress=False)
    assert (out / "run42.csv").read_text() == "alpha,CL\n0,0.1\n"
    assert leftovers(out) == []


def test_another_commands_marked_folder_is_not_an_earlier_demo(tmp_path, monkeypatch):
    """A calibration (or regeneration) folder carries the same marker file, with its own
    command in it: the demo refuses it rather than replace measured stand data."""
    out = tmp_path / "calibration"
    out.mkdir()
    (out / MARKER).write_text("tunnelsid calibrate\n")
    (out / "journal.sqlite").write_bytes(b"the stand's measurements")
    monkeypatch.setattr(demo_module, "_run_into", lambda *a: pytest.fail("ran"))
    with pytest.raises(BadInput, match="not an earlier demo's folder"):
        demo_module.run_demo(out, progress=False)
    assert (out / "journal.sqlite").read_bytes() == b"the stand's measurements"
    assert leftovers(out) == []
