"""The one TOML reader and the one JSON-plain converter: one wording for every file."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tunnelsid.errors import BadInput
from tunnelsid.terms import parse_term
from tunnelsid.validate import json_plain, parse_toml, read_toml


@pytest.fixture
def files(tmp_path):
    (tmp_path / "ok.toml").write_text('[a]\nx = 1.5\nname = "z"\n', encoding="utf-8")
    (tmp_path / "bad.toml").write_text("[a\nx = 1\n", encoding="utf-8")
    (tmp_path / "bin.toml").write_bytes(b"\x7fELF\x02\x01\x01\x00\xd0\xff" * 10)
    (tmp_path / "nul.toml").write_text("x = 1\x00\n", encoding="utf-8")
    (tmp_path / "dir.toml").mkdir()
    return tmp_path


@pytest.mark.parametrize(
    "name, message",
    [
        ("missing.toml", "no such file"),
        ("dir.toml", "is a directory, not a TOML file"),
        ("bin.toml", "not a UTF-8 text file"),
        ("nul.toml", "not a text file"),
        ("bad.toml", "not valid TOML (Expected ']'"),
    ],
)
def test_every_toml_failure_is_one_line_naming_the_file(files, name, message):
    with pytest.raises(BadInput) as info:
        read_toml(files / name, "rig file")
    text = str(info.value)
    assert text.startswith(f"rig file {files / name}: ") and message in text
    assert "\n" not in text


def test_a_good_toml_file_gives_its_tables_and_text(files):
    tables, text = read_toml(files / "ok.toml", "grid")
    assert tables == {"a": {"x": 1.5, "name": "z"}} and text.startswith("[a]")
    assert parse_toml("x = 2", "SPEC") == {"x": 2}


@pytest.mark.parametrize(
    "load, argument",
    [
        ("tunnelsid.rig:load_rig_file", "rig file"),
        ("tunnelsid.campaign:load_campaign", "campaign file"),
        ("tunnelsid.database.grid:load_grid", "grid"),
        ("tunnelsid.workflows.regeneration:load_spec", "regeneration spec"),
        ("tunnelsid.design:load_spec", "SPEC"),
    ],
)
def test_every_toml_reader_of_the_package_uses_the_one_wording(files, load, argument):
    import importlib

    module, name = load.split(":")
    reader = getattr(importlib.import_module(module), name)
    for bad, message in (("dir.toml", "is a directory"), ("bin.toml", "not a UTF-8 text file")):
        with pytest.raises(BadInput, match=f"^{argument} .*{bad}: {message}"):
            reader(str(files / bad))


def test_json_plain_gives_plain_json_types():
    obj = {
        1: np.float64(1.5),
        "a": np.arange(3),
        "t": (np.int32(2), np.bool_(True), None, "s"),
        "term": parse_term("alpha*beta"),
        "bad": [float("nan"), np.inf, -np.inf],
    }
    plain = json_plain(obj)
    assert plain == {
        "1": 1.5,
        "a": [0, 1, 2],
        "t": [2, True, None, "s"],
        "term": "alpha*beta",
        "bad": [None, None, None],
    }
    json.dumps(plain, allow_nan=False)  # strict JSON
    kept = json_plain(obj, nonfinite="keep")["bad"]
    assert math.isnan(kept[0]) and kept[1:] == [math.inf, -math.inf]
    assert type(json_plain(np.float32(0.5))) is float and type(json_plain(np.int64(3))) is int
