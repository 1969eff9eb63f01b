"""The campaign plan: the test matrix in run order with wind-off zeros and tare polars between.

Pure functions: the matrix comes in, a list of step dicts goes out (the journal stores it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..errors import BadInput
from .config import CampaignConfig

#: Matrix columns that label a run rather than set the tunnel.
MATRIX_LABELS = (
    "run_order",
    "block",
    "replicate",
    "point",
    "check_standard",
    "run",
    "confirmation",
)
#: Journal origin of a confirmation point (held out of every fit).
CONFIRMATION = "confirmation"


def load_test_matrix(
    config: CampaignConfig, rig_config: Any = None
) -> tuple[pd.DataFrame, list[str], Any]:
    """The test matrix in run order, its factor names, and the Design (None for a CSV).

    Guarantees columns run_order, block, replicate, point, check_standard and confirmation
    (1 for a point held out of every fit: a CSV matrix may mark its own; the campaign's
    ``[confirmation]`` adds more, see :func:`with_confirmation`).
    With the ``rig_config`` a spec ordered by travel (``order = "travel"``) weighs each
    factor's travel by the rig's axis rate (:func:`rig_travel_spec`).
    """
    d = config.design
    design_obj = None
    if "matrix" in d:
        path = Path(d["matrix"])
        try:
            matrix = pd.read_csv(path)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
            raise BadInput(f"design.matrix {path}: not a readable CSV ({exc})") from None
        where = f"design.matrix {path}"
    else:
        from ..design import design

        spec = d["spec"] if rig_config is None else rig_travel_spec(d["spec"], rig_config)
        design_obj = design(spec)
        matrix = design_obj.matrix.copy()
        where = f"design {d.get('spec_source', '')}".strip()
    if matrix.empty:
        raise BadInput(f"{where}: the matrix has no runs")
    factors = [str(c) for c in matrix.columns if c not in MATRIX_LABELS]
    if not factors:
        raise BadInput(f"{where}: no factor columns")
    for f in factors:
        col = pd.to_numeric(matrix[f], errors="coerce")
        if col.isna().any():
            row = int(np.flatnonzero(col.isna().to_numpy())[0])
            raise BadInput(f"{where}: factor {f!r} row {row + 1} is not a number")
        matrix[f] = col.astype(float)
    n = len(matrix)
    defaults = {
        "run_order": np.arange(1, n + 1),
        "block": np.ones(n, dtype=int),
        "replicate": np.zeros(n, dtype=int),
        "check_standard": np.zeros(n, dtype=int),
        "confirmation": np.zeros(n, dtype=int),
    }
    for k, v in defaults.items():
        if k not in matrix.columns:
            matrix[k] = v
    if "point" not in matrix.columns:
        keys = matrix[factors].round(9).astype(str).agg("|".join, axis=1)
        matrix["point"] = pd.factorize(keys)[0]
    for k in ("run_order", "block", "replicate", "point", "check_standard", "confirmation"):
        col = pd.to_numeric(matrix[k], errors="coerce")
        if col.isna().any():
            raise BadInput(f"{where}: column {k!r} must hold integers")
        matrix[k] = col.astype(int)
    if not matrix["confirmation"].isin([0, 1]).all():
        raise BadInput(f"{where}: column 'confirmation' must hold 0 or 1")
    matrix = matrix.sort_values("run_order", kind="stable").reset_index(drop=True)
    return matrix, factors, design_obj


def with_confirmation(
    matrix: pd.DataFrame, factors: Sequence[str], design_obj: Any, n: int, seed: int
) -> pd.DataFrame:
    """The matrix with ``n`` confirmation points spread over the region and randomised into
    its run order (``tunnelsid.design.confirmation_points``, seeded: the same campaign file
    always plans the same set).

    The region is the Design's factor space (constraints honoured), else the box of the
    matrix. Each point is inserted at a random place in the run order (uniform over the
    sequence, from the same seed) and takes the block of the run it follows; it gets a new
    point id, replicate 0 and ``confirmation`` 1. Run orders are renumbered 1..N.
    """
    if n <= 0:
        return matrix
    from ..design import confirmation_points
    from ..design.space import space_from_spec

    space = getattr(design_obj, "factors", None)
    fixed: dict[str, float] = {}
    if space is None or list(getattr(space, "names", [])) != list(factors):
        spans = {f: (float(matrix[f].min()), float(matrix[f].max())) for f in factors}
        fixed = {f: lo for f, (lo, hi) in spans.items() if not hi > lo}
        varied = {f: {"range": [lo, hi]} for f, (lo, hi) in spans.items() if f not in fixed}
        space = space_from_spec(varied) if varied else None
    if space is None:
        raise BadInput("confirmation: every factor of the matrix is constant; no region to test")
    X = space.decode(confirmation_points(space, n, seed))
    conf = pd.DataFrame(X, columns=list(space.names))
    for f, v in fixed.items():
        conf[f] = v
    conf = conf[list(factors)].round(10)
    rng = np.random.default_rng([int(seed), 20260101])
    total = len(matrix) + n
    slots = np.sort(rng.choice(total, size=n, replace=False))  # positions in the new order
    rows: list[dict[str, Any]] = []
    design_rows = iter(matrix.to_dict("records"))
    next_point = int(matrix["point"].max()) + 1 if len(matrix) else 0
    conf_rows = iter(conf.to_dict("records"))
    slot_set = set(int(k) for k in slots)
    block = int(matrix["block"].iloc[0]) if len(matrix) else 1
    for k in range(total):
        if k in slot_set:
            row = {**next(conf_rows), "block": block, "replicate": 0, "check_standard": 0}
            row.update(point=next_point, confirmation=1)
            next_point += 1
        else:
            row = next(design_rows)
            block = int(row["block"])
        rows.append(row)
    out = pd.DataFrame(rows, columns=list(matrix.columns))
    out["run_order"] = np.arange(1, total + 1)
    for k in ("block", "replicate", "point", "check_standard", "confirmation"):
        out[k] = out[k].astype(int)
    return out


def rig_travel_spec(spec: Mapping[str, Any], rig_config: Any) -> dict[str, Any]:
    """The design spec with each factor's ``travel_cost`` (s per coded unit: half its range
    over the rig's axis rate, :func:`tunnelsid.campaign.timing.travel_costs`) where the
    spec orders by travel and does not set it: a block is then ordered to cut the time the
    slow axes (alpha at 8 deg/s against the elevator at 40) spend moving."""
    from .timing import travel_costs

    spec = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in spec.items()}
    table = spec.get("design", {})
    if not isinstance(table, Mapping) or table.get("order") != "travel":
        return spec
    holder = spec if isinstance(spec.get("factors"), Mapping) else table
    factors = {k: dict(v) for k, v in holder.get("factors", {}).items()}
    ranges = {
        k: v["range"]
        for k, v in factors.items()
        if isinstance(v, Mapping) and isinstance(v.get("range"), list) and len(v["range"]) == 2
    }
    for k, c in travel_costs(rig_config, ranges).items():
        factors[k].setdefault("travel_cost", c)
    holder["factors"] = factors
    return spec


def wind_off_steps(config: CampaignConfig, tare_group: int | None, origin: str) -> list[dict]:
    """A wind-off zero, then (when tares are on and ``tare_group`` given) the tare polar."""
    zero_sp = {**config.zeros.attitude, "qbar": 0.0}
    out = [{"kind": "zero", "origin": origin, "setpoints": zero_sp}]
    if tare_group is not None and config.tares.mode != "off":
        for a in config.tares.alpha:
            out.append(
                {
                    "kind": "tare",
                    "origin": origin,
                    "tare_group": tare_group,
                    "setpoints": {**config.zeros.attitude, "alpha": float(a), "qbar": 0.0},
                }
            )
    return out


def data_step(
    row: Mapping[str, Any], factors: Sequence[str], conditions: Mapping[str, float], origin: str
) -> dict:
    setpoints = {**conditions, **{f: float(row[f]) for f in factors}}
    return {
        "kind": "data",
        "origin": origin,
        "point": int(row["point"]),
        "run_order": int(row["run_order"]),
        "block": int(row["block"]),
        "replicate": int(row["replicate"]),
        "check_standard": int(row["check_standard"]),
        "setpoints": setpoints,
    }


def plan_steps(
    config: CampaignConfig,
    matrix: pd.DataFrame,
    factors: Sequence[str],
    *,
    origin: str = "design",
    tare_group_start: int = 0,
    data_done: int = 0,
    initial: bool = True,
) -> list[dict]:
    """Zeros and a tare polar at the start, data points in run order with zeros every
    ``zeros.every`` and tare polars every ``tares.every`` data points, a zero at the end.

    ``data_done`` counts data points already planned (so intervals run on across an
    augmentation); ``initial`` False omits the opening wind-off steps.
    """
    steps: list[dict] = []
    group = tare_group_start
    if initial:
        steps += wind_off_steps(config, group, origin)
        group += 1
    every_z, every_t = config.zeros.every, config.tares.every
    for i, (_, row) in enumerate(matrix.iterrows()):
        k = data_done + i
        if k > 0 and (i > 0 or not initial):
            tare_due = every_t > 0 and k % every_t == 0
            zero_due = every_z > 0 and k % every_z == 0
            if tare_due or zero_due:
                steps += wind_off_steps(config, group if tare_due else None, origin)
                group += int(tare_due)
        role = CONFIRMATION if int(row.get("confirmation", 0)) == 1 else origin
        steps.append(data_step(row, factors, config.conditions, role))
    steps += wind_off_steps(config, None, origin)
    return steps
