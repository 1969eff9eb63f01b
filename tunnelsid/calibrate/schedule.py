"""Balance loading schedules: which loads to apply, in which order, which ones to hold out.

A schedule file (``designs/calibration.toml``) names its rig as a campaign file does and
says how to load the balance::

    [calibration]
    rig = "../rigs/sim.toml"     # the balance: capacity from the rig file's [balance]
    [schedule]
    kind = "classic"             # classic | d-optimal | i-optimal | sobol | lhs
    max_pct = 80.0               # largest load of a component, % of its capacity
    combined_pct = 160.0         # largest sum over components of |F_i| / capacity_i, %
    levels = 4                   # classic: one-component loads at +-k/levels * max, k = 1..levels
    two_component = true         # classic: every pair at (+-max/2, +-max/2)
    combined = 12                # classic: space-filling combined loadings
    runs = 48                    # designed kinds: number of loadings
    model = "quadratic"          # designed kinds: the calibration model they are optimal for
    repeats = 4                  # loadings taken twice (pure error)
    zero_every = 12              # a no-load zero every N loadings (and first and last)
    seed = 1
    [check]
    loads = 12                   # check loadings, never fitted
    tolerance_pct = 0.1          # pass when every check error is within this % of capacity
    [acquisition]
    duration = 0.5               # s per loading
    rate = 200.0                 # Hz
    hold = 2.0                   # s a loading is held before it is read
    [fit]
    model = "quadratic"          # linear | quadratic | cubic
    selection = "mof"            # mof | all

The schedule is a table with one row per step: the loads ``NF..YM`` (N, N*m), ``role``
(``zero``, ``calibration`` or ``check``), ``series`` (classic: which loading series), and
``run_order``. Classic series keep their load sequence (0 -> +max -> -max, as a dead-weight
sequence does); series, combined and check loadings are shuffled between one another.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.stats import qmc

from ..balance import COMPONENTS
from ..errors import BadInput
from ..validate import integer, number

KINDS = ("classic", "d-optimal", "i-optimal", "sobol", "lhs")
FIT_MODELS = ("linear", "quadratic", "cubic")
SELECTIONS = ("mof", "all")
#: the largest schedule a file may ask for (steps), checked before anything is built
MAX_STEPS = 20000

_SECTIONS = {
    "calibration": {"rig", "name", "rig_overrides"},
    "schedule": {
        "kind",
        "max_pct",
        "combined_pct",
        "levels",
        "two_component",
        "combined",
        "runs",
        "model",
        "repeats",
        "zero_every",
        "seed",
    },
    "check": {"loads", "tolerance_pct"},
    "acquisition": {"duration", "rate", "hold"},
    "fit": {"model", "selection"},
}


@dataclass(frozen=True)
class ScheduleSpec:
    """A validated schedule file (see the module docstring for the keys and units)."""

    rig: Path | Mapping[str, Any] | None
    name: str = "balance calibration"
    kind: str = "classic"
    max_pct: float = 80.0
    combined_pct: float = 160.0
    levels: int = 4
    two_component: bool = True
    combined: int = 12
    runs: int = 48
    model: str = "quadratic"
    repeats: int = 4
    zero_every: int = 12
    seed: int = 1
    check_loads: int = 12
    tolerance_pct: float = 0.1
    duration: float = 0.5
    rate: float = 200.0
    hold: float = 2.0
    fit_model: str = "quadratic"
    selection: str = "mof"
    rig_overrides: dict[str, Any] = field(default_factory=dict)
    text: str = ""


def _choice(v: Any, options: tuple[str, ...], where: str) -> str:
    if v not in options:
        raise BadInput(f"{where}: {v!r} is not one of {', '.join(options)}")
    return str(v)


def schedule_from_dict(
    raw: Mapping[str, Any], source: Path | None = None, text: str = ""
) -> ScheduleSpec:
    """Validate a parsed schedule mapping; ``source`` names it and anchors the rig path."""
    where = str(source) if source else "<schedule>"
    if not isinstance(raw, Mapping):
        raise BadInput(f"{where}: expected a table")
    for key, value in raw.items():
        if key not in _SECTIONS:
            raise BadInput(f"{where}: unknown section [{key}] (expected {', '.join(_SECTIONS)})")
        if not isinstance(value, Mapping):
            raise BadInput(f"{where}: [{key}] must be a table")
        for k in value:
            if k not in _SECTIONS[key]:
                known = ", ".join(sorted(_SECTIONS[key]))
                raise BadInput(f"{where}: {key}.{k}: unknown key (expected {known})")
    cal = raw.get("calibration", {})
    sch = raw.get("schedule", {})
    chk = raw.get("check", {})
    acq = raw.get("acquisition", {})
    fit = raw.get("fit", {})
    rig: Path | Mapping[str, Any] | None = None
    if "rig" in cal:
        if not isinstance(cal["rig"], str) or not cal["rig"]:
            raise BadInput(
                f"{where}: calibration.rig: expected a rig file path, got {cal['rig']!r}"
            )
        rig = Path(cal["rig"])
        if source is not None and not rig.is_absolute():
            rig = source.parent / rig
        if not rig.is_file():
            raise BadInput(f"{where}: calibration.rig: rig file {str(rig)!r} not found")
    overrides = cal.get("rig_overrides", {})
    if not isinstance(overrides, Mapping):
        raise BadInput(f"{where}: calibration.rig_overrides: expected a table")
    two = sch.get("two_component", True)
    if not isinstance(two, bool):
        raise BadInput(f"{where}: schedule.two_component: expected true or false, got {two!r}")
    spec = ScheduleSpec(
        rig=rig,
        name=str(cal.get("name", "balance calibration")),
        kind=_choice(sch.get("kind", "classic"), KINDS, f"{where}: schedule.kind"),
        max_pct=number(sch.get("max_pct", 80.0), f"{where}: schedule.max_pct", positive=True),
        combined_pct=number(
            sch.get("combined_pct", 160.0), f"{where}: schedule.combined_pct", positive=True
        ),
        levels=integer(sch.get("levels", 4), f"{where}: schedule.levels", minimum=1),
        two_component=two,
        combined=integer(sch.get("combined", 12), f"{where}: schedule.combined", minimum=0),
        runs=integer(sch.get("runs", 48), f"{where}: schedule.runs", minimum=1),
        model=_choice(sch.get("model", "quadratic"), FIT_MODELS, f"{where}: schedule.model"),
        repeats=integer(sch.get("repeats", 4), f"{where}: schedule.repeats", minimum=0),
        zero_every=integer(sch.get("zero_every", 12), f"{where}: schedule.zero_every", minimum=1),
        seed=integer(sch.get("seed", 1), f"{where}: schedule.seed", minimum=0),
        check_loads=integer(chk.get("loads", 12), f"{where}: check.loads", minimum=0),
        tolerance_pct=number(
            chk.get("tolerance_pct", 0.1), f"{where}: check.tolerance_pct", positive=True
        ),
        duration=number(acq.get("duration", 0.5), f"{where}: acquisition.duration", positive=True),
        rate=number(acq.get("rate", 200.0), f"{where}: acquisition.rate", positive=True),
        hold=number(acq.get("hold", 2.0), f"{where}: acquisition.hold", nonneg=True),
        fit_model=_choice(fit.get("model", "quadratic"), FIT_MODELS, f"{where}: fit.model"),
        selection=_choice(fit.get("selection", "mof"), SELECTIONS, f"{where}: fit.selection"),
        rig_overrides=dict(overrides),
        text=text,
    )
    if spec.max_pct > 100.0:
        raise BadInput(
            f"{where}: schedule.max_pct = {spec.max_pct:g}: beyond the balance's capacity"
        )
    if spec.duration * spec.rate < 2:
        raise BadInput(
            f"{where}: acquisition: duration {spec.duration:g} s at {spec.rate:g} Hz gives fewer "
            "than 2 samples a loading"
        )
    if spec.duration * spec.rate > 1e6:
        raise BadInput(
            f"{where}: acquisition: duration {spec.duration:g} s at {spec.rate:g} Hz is over "
            "1e6 samples a loading"
        )
    n = _planned_loadings(spec)
    if n > MAX_STEPS:
        raise BadInput(f"{where}: the schedule asks for {n} loadings, more than {MAX_STEPS}")
    return spec


def load_schedule(path: str | os.PathLike) -> ScheduleSpec:
    """Read and validate a schedule file (TOML)."""
    from ..validate import read_toml

    p = Path(path)
    raw, text = read_toml(p, "schedule file")
    return schedule_from_dict(raw, p, text)


def _planned_loadings(spec: ScheduleSpec) -> int:
    if spec.kind == "classic":
        n = 2 * spec.levels * 6 + (60 if spec.two_component else 0) + spec.combined
    else:
        n = spec.runs
    return n + spec.repeats + spec.check_loads


def _n_terms(model: str) -> int:
    return {"linear": 7, "quadratic": 28, "cubic": 84}[model]


# ---------------------------------------------------------------------------- the loads
def _in_envelope(u: np.ndarray, spec: ScheduleSpec) -> np.ndarray:
    """Rows of coded loads u = F / (max_pct% capacity) inside the combined limit."""
    limit = spec.combined_pct / spec.max_pct
    return np.abs(u).sum(axis=1) <= limit + 1e-12


def _space_filling(n: int, spec: ScheduleSpec, rng: np.random.Generator, kind: str) -> np.ndarray:
    """n coded loadings in [-1, 1]^6 inside the combined limit (scrambled Sobol or LHS)."""
    out: list[np.ndarray] = []
    got = 0
    seed = int(rng.integers(2**31))
    for attempt in range(64):
        m = 2 ** int(np.ceil(np.log2(max(64, 4 * n))))  # Sobol balance wants powers of 2
        if kind == "lhs":
            sample = qmc.LatinHypercube(d=6, seed=seed + attempt).random(m)
        else:
            sample = qmc.Sobol(d=6, scramble=True, seed=seed + attempt).random(m)
        u = 2.0 * sample - 1.0
        u = u[_in_envelope(u, spec)]
        out.append(u)
        got += len(u)
        if got >= n:
            break
    u = np.concatenate(out)[:n]
    if len(u) < n:  # pragma: no cover - the envelope always holds the centre region
        raise BadInput("schedule: the combined limit leaves no room for the loadings asked")
    return u


def _classic(spec: ScheduleSpec, rng: np.random.Generator) -> list[tuple[str, np.ndarray]]:
    """Series of the classic schedule: (series name, coded loads in series order)."""
    series = []
    steps = np.arange(1, spec.levels + 1) / spec.levels
    for i, c in enumerate(COMPONENTS):
        seq = np.concatenate([steps, steps[::-1][1:], [0.0], -steps, -steps[::-1][1:]])
        seq = seq[seq != 0.0]
        u = np.zeros((len(seq), 6))
        u[:, i] = seq
        series.append((f"one-component {c}", u))
    if spec.two_component:
        for i, j in itertools.combinations(range(6), 2):
            u = np.zeros((4, 6))
            for k, (si, sj) in enumerate(((1, 1), (1, -1), (-1, -1), (-1, 1))):
                u[k, i], u[k, j] = 0.5 * si, 0.5 * sj
            series.append((f"two-component {COMPONENTS[i]}+{COMPONENTS[j]}", u))
    if spec.combined:
        u = _space_filling(spec.combined, spec, rng, "sobol")
        series.extend((f"combined {k + 1}", u[k : k + 1]) for k in range(len(u)))
    return series


def _designed(spec: ScheduleSpec, capacity: np.ndarray) -> np.ndarray:
    """Coded loadings of a D-/I-optimal design for the calibration model in the envelope."""
    from ..design import design

    if spec.runs < _n_terms(spec.model):
        raise BadInput(
            f"schedule.runs = {spec.runs}: a {spec.model} calibration model has "
            f"{_n_terms(spec.model)} terms per bridge; give at least that many loadings"
        )
    lim = spec.max_pct / 100.0 * capacity
    factors = {
        c: {"range": [-float(m), float(m)], "units": ""}
        for c, m in zip(COMPONENTS, lim, strict=True)
    }
    constraints = []
    if spec.combined_pct < 6 * spec.max_pct:
        bound = spec.combined_pct / 100.0
        for signs in itertools.product((1.0, -1.0), repeat=6):
            body = " + ".join(
                f"{s / cap:.12g}*{c}" for s, cap, c in zip(signs, capacity, COMPONENTS, strict=True)
            )
            constraints.append(f"{body} <= {bound:.12g}")
    d = design(
        {
            "factors": factors,
            "design": {
                "kind": spec.kind,
                "model": spec.model,
                "runs": spec.runs,
                "seed": spec.seed,
                "constraints": constraints,
            },
        }
    )
    F = d.matrix[list(COMPONENTS)].to_numpy(dtype=float)
    return F / lim


def build_schedule(spec: ScheduleSpec, capacity: Any) -> pd.DataFrame:
    """The loading schedule for a balance of ``capacity`` (6; N, N*m): one row per step.

    Columns ``NF..YM`` (applied loads), ``role`` (zero | calibration | check), ``series``,
    ``run_order`` (1-based). Zeros open and close the schedule and come every ``zero_every``
    loadings.
    """
    cap = np.asarray(capacity, dtype=float)
    if cap.shape != (6,) or not np.all(cap > 0):
        raise BadInput(f"schedule: balance capacity {capacity!r}: expected 6 positive numbers")
    rng = np.random.default_rng(spec.seed)
    lim = spec.max_pct / 100.0 * cap
    if spec.kind == "classic":
        series = _classic(spec, rng)
    else:
        coded = (
            _designed(spec, cap)
            if spec.kind in ("d-optimal", "i-optimal")
            else _space_filling(spec.runs, spec, rng, spec.kind)
        )
        series = [(f"{spec.kind} {k + 1}", coded[k : k + 1]) for k in range(len(coded))]
    loadings = np.concatenate([u for _, u in series])
    names = [name for name, u in series for _ in range(len(u))]
    if len(loadings) < _n_terms(spec.fit_model):
        raise BadInput(
            f"schedule: {len(loadings)} loadings cannot fit a {spec.fit_model} model of "
            f"{_n_terms(spec.fit_model)} terms per bridge"
        )
    # repeats: loadings spread over the schedule, taken a second time in a series of their own
    blocks = [(name, u, "calibration") for name, u in series]
    if spec.repeats:
        pick = rng.choice(len(loadings), size=min(spec.repeats, len(loadings)), replace=False)
        blocks += [(f"repeat of {names[k]}", loadings[k : k + 1], "calibration") for k in pick]
    if spec.check_loads:
        check = _space_filling(
            spec.check_loads, spec, np.random.default_rng(spec.seed + 7919), "sobol"
        )
        blocks += [(f"check {k + 1}", check[k : k + 1], "check") for k in range(len(check))]
    order = rng.permutation(len(blocks))
    rows: list[dict[str, Any]] = []

    def zero() -> None:
        rows.append({**dict.fromkeys(COMPONENTS, 0.0), "role": "zero", "series": "zero"})

    zero()
    since = 0
    for k in order:
        name, u, role = blocks[k]
        if since >= spec.zero_every:
            zero()
            since = 0
        for row in u:
            rows.append(
                {**dict(zip(COMPONENTS, row * lim, strict=True)), "role": role, "series": name}
            )
            since += 1
    zero()
    table = pd.DataFrame(rows, columns=[*COMPONENTS, "role", "series"])
    table["run_order"] = np.arange(1, len(table) + 1)
    return table
