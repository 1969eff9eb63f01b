"""Augmentation rounds as journal steps: the points a round adds, planned like the start.

A campaign adds points in rounds, two ways: variance augmentation (``[stop] criterion`` a
design criterion: :func:`tunnelsid.design.augment` where the prediction variance is
highest) and the sequential strategy (``criterion = "live"``, :mod:`.sequential`). Both
turn a round's points into steps here: a point that repeats one taken keeps its point id (a
replicate), a new location gets the next free id, and the steps (zeros and tare polars
between them, :func:`tunnelsid.campaign.plan.plan_steps`) carry the origin ``augment-N``.

Pure functions of point tables; the runner checks the steps against the envelope and
records them in the journal.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from ..errors import BadInput
from .config import CampaignConfig
from .plan import plan_steps


def existing_points(done: pd.DataFrame, factors: Sequence[str]) -> pd.DataFrame:
    """The factor settings (commanded ``<f>_set`` where recorded) and point ids of the
    points taken, as a round's designs and :func:`augment_rows` read them."""
    cols = [*factors, *(f"{f}_set" for f in factors if f"{f}_set" in done), "point"]
    return done[[c for c in cols if c in done]]


def augment_rows(
    new: pd.DataFrame, factors: Sequence[str], first_point: int, existing: pd.DataFrame
) -> pd.DataFrame:
    """Augmented runs as matrix rows: a run that repeats a point taken keeps its point id
    (a replicate), a new location gets a new id from ``first_point``; run order follows."""
    factors = list(factors)
    if not set(factors) <= set(new.columns):
        raise BadInput(f"design.augment returned columns {list(new.columns)}, not the factors")
    df = new[factors].reset_index(drop=True).astype(float)
    taken = {}
    for _, row in existing.iterrows():
        key = tuple(np.round([row.get(f"{f}_set", row[f]) for f in factors], 9))
        taken.setdefault(key, int(row["point"]))
    ids, fresh = [], first_point
    for _, row in df.iterrows():
        key = tuple(np.round(row[factors].to_numpy(dtype=float), 9))
        if key not in taken:
            taken[key] = fresh
            fresh += 1
        ids.append(taken[key])
    df["point"] = ids
    df["run_order"] = np.arange(len(df)) + first_point
    df["block"] = int(new["block"].iloc[0]) if "block" in new else 0
    df["replicate"] = [sum(1 for j in ids[:i] if j == p) for i, p in enumerate(ids)]
    df["check_standard"] = 0
    return df


def round_steps(
    cfg: CampaignConfig,
    points: pd.DataFrame,
    existing: pd.DataFrame,
    factors: Sequence[str],
    *,
    round_no: int,
    first_point: int,
    tare_group_start: int,
    data_done: int,
) -> tuple[pd.DataFrame, list[dict[str, Any]]]:
    """Round ``round_no``'s ``points`` as journal steps, numbered from ``first_point`` (one
    past the last data point planned), tare groups from ``tare_group_start``, after
    ``data_done`` data points: ``(matrix rows, step dicts)``."""
    rows = augment_rows(points, factors, first_point, existing)
    steps = plan_steps(
        cfg,
        rows,
        list(factors),
        origin=f"augment-{round_no}",
        tare_group_start=tare_group_start,
        data_done=data_done,
        initial=False,
    )
    return rows, steps


def tare_groups(steps: Sequence[Mapping[str, Any]]) -> int:
    """How many tare polars ``steps`` plan (distinct tare groups)."""
    return len({s["tare_group"] for s in steps if s["kind"] == "tare"})


def travel_ordered(
    points: pd.DataFrame,
    factors: Sequence[str],
    ranges: Mapping[str, Sequence[float]],
    rig_config: Any,
    start: Mapping[str, float] | None = None,
) -> pd.DataFrame:
    """``points`` in a travel-minimising order from ``start`` (the setpoints where the rig
    stands; None: anywhere), each factor weighed by its axis rate over its range
    (:func:`tunnelsid.design.order.travel_order`)."""
    from ..design.order import travel_order
    from .timing import travel_costs

    factors = list(factors)
    lo = np.array([ranges[f][0] for f in factors], dtype=float)
    hi = np.array([ranges[f][1] for f in factors], dtype=float)
    half = np.where(hi > lo, 0.5 * (hi - lo), 1.0)
    mid = 0.5 * (hi + lo)
    costs = travel_costs(rig_config, ranges)
    cost = np.array([costs[f] for f in factors])
    U = (points[factors].to_numpy(dtype=float) - mid) / half
    u0 = None
    if start is not None:
        u0 = (np.array([start.get(f, m) for f, m in zip(factors, mid, strict=True)]) - mid) / half
    return points.iloc[travel_order(U, cost, u0)].reset_index(drop=True)
