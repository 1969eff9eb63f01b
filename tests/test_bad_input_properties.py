"""Property: whatever one field of an input file is changed to, tunnelsid either accepts it
or refuses it by the contract (exit 2, one line on stderr, no traceback, no RuntimeWarning)
- never an internal error, a hang or a crash.

Each property starts from a valid file (design spec, campaign file, rig file, grid, point
table, model JSON), replaces, deletes or adds one field with hypothesis, writes the file and
runs the command (or the reader) that takes it. Bounded: few examples, small documents.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import tempfile
import tomllib
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import tomli_w
from conftest import SIM_RIG
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from tunnelsid.cli import main
from tunnelsid.errors import BadInput

SETTINGS = settings(
    max_examples=12,
    deadline=None,
    derandomize=True,  # the same examples every run: a failure is reproducible
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

#: Values a hostile but fair user might put anywhere (small enough that accepting them
#: cannot take long: limits refuse the huge ones before any work).
BAD_VALUES = st.one_of(
    st.sampled_from(
        [
            math.nan,
            math.inf,
            -math.inf,
            -1,
            0,
            1,
            -1.5,
            10**9,
            2**63 - 1,
            "",
            "x",
            "1e3",
            "../../etc",
            True,
            [],
            [1, "a"],
            [math.nan],
            {},
            {"k": 1},
        ]
    ),
    st.text(max_size=6),
    st.floats(allow_nan=True, allow_infinity=True, width=32),
    st.integers(-(10**6), 10**6).filter(lambda n: abs(n) < 50 or abs(n) > 10**6 - 10),
)


def leaves(obj: Any, path: tuple = ()) -> list[tuple]:
    """Every path to a value (tables and lists included) in a nested document."""
    out = [path] if path else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += leaves(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += leaves(v, (*path, i))
    return out


@st.composite
def mutated(draw, base: dict) -> dict:
    """``base`` with one field replaced by a bad value, deleted, or a new one added."""
    doc = copy.deepcopy(base)
    path = draw(st.sampled_from(leaves(doc)))
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    action = draw(st.sampled_from(["replace", "replace", "replace", "delete", "add"]))
    if action == "delete":
        del parent[path[-1]]
    elif action == "add" and isinstance(parent, dict):
        parent[draw(st.sampled_from(["extra", "Runs", "alpha", "1"]))] = draw(BAD_VALUES)
    else:
        parent[path[-1]] = draw(BAD_VALUES)
    return doc


def toml_text(doc: dict) -> str:
    """The document as TOML; an example TOML cannot hold (an empty key path) is rejected
    (``hypothesis.assume``: it does not count as a tested example)."""
    try:
        text = tomli_w.dumps(doc)
    except (TypeError, ValueError):
        text = None
    assume(text is not None)
    return text


def assert_contract(argv: list[str]) -> int:
    """Run one command: exit 0, or exit 2 with one line on stderr; no warning either way."""
    err, out = io.StringIO(), io.StringIO()
    with (
        warnings.catch_warnings(record=True) as caught,
        contextlib.redirect_stderr(err),
        contextlib.redirect_stdout(out),
    ):
        warnings.simplefilter("always")
        code = main(argv)
    text = err.getvalue()
    runtime = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert code in (0, 2), (argv, code, text)
    assert "Traceback" not in text, text
    assert not runtime, (argv, code, text, runtime)  # accepted or refused, no warning
    if code == 2:
        lines = text.strip().splitlines()
        assert len(lines) == 1 and ": error: " in lines[0], text
    else:
        json.loads(out.getvalue())  # --json: exactly one object on stdout
    return code


def assert_reader_contract(read, path: Path) -> None:
    """A reader either returns or raises BadInput with a one-line message; no RuntimeWarning
    either way."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            read(path)
        except BadInput as exc:
            assert "\n" not in str(exc) and str(exc), str(exc)
    runtime = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert not runtime, (path.read_text(encoding="utf-8"), runtime)


# ------------------------------------------------------------------ design specs

DESIGN = {
    "factors": {
        "alpha": {"range": [-4.0, 20.0], "units": "deg"},
        "beta": {"range": [-4.0, 4.0], "levels": 3},
    },
    "design": {"kind": "lhs", "model": "linear", "runs": 8, "replicates": 1, "seed": 2},
}


@SETTINGS
@given(spec=mutated(DESIGN))
def test_design_specs_either_work_or_are_refused_by_the_contract(spec):
    text = toml_text(spec)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "spec.toml"
        path.write_text(text, encoding="utf-8")
        assert_contract(["design", str(path), "--json"])


# ------------------------------------------------------------------ campaign and rig files

CAMPAIGN = {
    "campaign": {"name": "p", "rig": str(SIM_RIG), "rig_overrides": {"speed": 0}},
    "design": {"matrix": "matrix.csv"},
    "conditions": {"qbar": 800.0},
    "acquisition": {"samples": 50, "rate": 250.0, "hold": 0.2, "settle_timeout": 5.0},
    "zeros": {"every": 3},
    "tares": {"alpha": [-4.0, 8.0]},
    "live": {"every": 2, "responses": ["CL", "Cm"], "model": ["1", "alpha"]},
    "stop": {"pse_target": {"CL": 1e-4}, "max_points": 10},
}


@SETTINGS
@given(doc=mutated(CAMPAIGN))
def test_campaign_files_are_read_or_refused_by_the_contract(doc):
    from tunnelsid.campaign import load_campaign
    from tunnelsid.rig import load_rig_file

    text = toml_text(doc)

    def read(path):
        cfg = load_campaign(path)
        load_rig_file(cfg.rig).with_overrides(**cfg.rig_overrides)  # what run checks first

    with tempfile.TemporaryDirectory() as d:
        pd.DataFrame({"alpha": [0.0, 4.0], "run_order": [1, 2]}).to_csv(
            Path(d) / "matrix.csv", index=False
        )
        path = Path(d) / "campaign.toml"
        path.write_text(text, encoding="utf-8")
        assert_reader_contract(read, path)


RIG = tomllib.loads(SIM_RIG.read_text(encoding="utf-8"))


@SETTINGS
@given(doc=mutated(RIG))
def test_rig_files_are_read_or_refused_by_the_contract(doc):
    from tunnelsid.rig import load_rig_file

    text = toml_text(doc)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "rig.toml"
        path.write_text(text, encoding="utf-8")
        assert_reader_contract(load_rig_file, path)


# ------------------------------------------------------------------ grids and models

GRID = {
    "grid": {"alpha": {"values": [-4.0, 0.0, 4.0, 8.0]}, "beta": {"start": -4.0, "stop": 4.0}},
    "fixed": {"de": 0.0},
    "reference": {"S": 0.5, "b": 1.5, "c": 0.35},
    "evaluation": {"chunk_cells": 100},
}
GRID["grid"]["beta"]["step"] = 4.0
MODEL = {
    "response": "CL",
    "terms": ["1", "alpha", "beta"],
    "coefficients": [0.1, 0.08, 0.001],
    "std_errors": [0.001, 0.0001, 0.0001],
    "n_points": 40,
    "rms_fit": 0.001,
    "pse": 1.1e-6,
    "r2": 0.999,
    "noise_sigma": None,
    "ranges": {"alpha": [-4.0, 8.0], "beta": [-4.0, 4.0]},
}


def _database(grid: dict, model: dict) -> None:
    text = toml_text(grid)
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "grid.toml").write_text(text, encoding="utf-8")
        (Path(d) / "m.json").write_text(json.dumps(model), encoding="utf-8")
        out = str(Path(d) / "db.nc")
        assert_contract(
            ["database", str(Path(d) / "m.json"), "--grid", str(Path(d) / "grid.toml")]
            + ["-o", out, "--json"]
        )


@SETTINGS
@given(grid=mutated(GRID))
def test_grids_either_build_or_are_refused_by_the_contract(grid):
    _database(grid, MODEL)


@SETTINGS
@given(model=mutated(MODEL))
def test_model_json_either_builds_or_is_refused_by_the_contract(model):
    _database(GRID, model)


# ------------------------------------------------------------------ point tables


def _points() -> pd.DataFrame:
    rng = np.random.default_rng(9)
    df = pd.DataFrame({"alpha": rng.uniform(-4, 12, 24), "beta": rng.uniform(-4, 4, 24)})
    df["CL"] = 0.1 + 0.08 * df.alpha + rng.normal(0, 1e-3, 24)
    return df


POINT_EDITS = st.one_of(
    st.tuples(
        st.just("cell"), st.integers(0, 23), st.sampled_from(["alpha", "beta", "CL"]), BAD_VALUES
    ),
    st.tuples(
        st.just("rename"),
        st.sampled_from(["alpha", "beta", "CL"]),
        st.sampled_from(["alpha", "CL", "", "CL "]),
    ),
    st.tuples(st.just("drop"), st.sampled_from(["alpha", "beta", "CL"])),
    st.tuples(st.just("rows"), st.integers(0, 3)),
    st.tuples(st.just("bytes"), st.binary(min_size=1, max_size=40)),
)


@SETTINGS
@given(edit=POINT_EDITS)
def test_point_tables_either_fit_or_are_refused_by_the_contract(edit):
    df = _points().astype(object)
    kind = edit[0]
    text = None
    if kind == "cell":
        df.loc[edit[1], edit[2]] = (
            edit[3] if not isinstance(edit[3], (list, dict)) else str(edit[3])
        )
    elif kind == "rename":
        df = df.rename(columns={edit[1]: edit[2]})
    elif kind == "drop":
        df = df.drop(columns=[edit[1]])
    elif kind == "rows":
        df = df.head(edit[1])
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "points.csv"
        if kind == "bytes":
            path.write_bytes(_points().to_csv(index=False).encode()[:200] + edit[1])
        else:
            text = df.to_csv(index=False)
            path.write_text(text, encoding="utf-8")
        assert_contract(["fit", str(path), "--response", "CL", "--terms", "1,alpha", "--json"])
