"""Partitioned models: one model per subspace of the factor space, combined into one global
model with a continuity check at the shared boundaries (Morelli's partitioned F-16 model,
e.g. alpha in [-10, 20] and [20, 45]).

A region is a box ``{"alpha": [20, 40], "beta": [-10, 10]}`` (factors not named are
unbounded). Each region's model is fitted on the points inside its box (boundaries
inclusive, so points on a shared face inform both sides). ``predict`` evaluates, at each row,
the first region whose box holds it, else the nearest one (extrapolation, flagged by
``region_of``). The continuity check samples every shared face and compares the two models
there against their confidence half-widths.
"""

from __future__ import annotations

import itertools
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .. import data as tsdata
from ..errors import BadInput
from ..terms import term_variables
from ..validate import json_plain
from .linear import Model, _table

Bounds = dict[str, tuple[float, float]]


def _bounds(spec: Mapping[str, Sequence[float]], what: str) -> Bounds:
    out: Bounds = {}
    for name, rng in spec.items():
        try:
            lo, hi = (float(v) for v in rng)
        except (TypeError, ValueError):
            raise BadInput(f"{what}: bounds of {name!r} must be [low, high]") from None
        if not (lo < hi):
            raise BadInput(f"{what}: bounds of {name!r} must have low < high, got [{lo}, {hi}]")
        out[str(name)] = (lo, hi)
    return out


@dataclass
class Region:
    """One box of the factor space and the model fitted in it."""

    bounds: Bounds
    model: Model

    def contains(self, frame: pd.DataFrame, tol: float = 1e-9) -> np.ndarray:
        ok = np.ones(len(frame), dtype=bool)
        for f, (lo, hi) in self.bounds.items():
            x = frame[f].to_numpy(dtype=float)
            span = hi - lo
            ok &= (x >= lo - tol * span) & (x <= hi + tol * span)
        return ok

    def distance(self, frame: pd.DataFrame) -> np.ndarray:
        """Distance outside the box in units of each bound's width (0 inside)."""
        d2 = np.zeros(len(frame))
        for f, (lo, hi) in self.bounds.items():
            x = frame[f].to_numpy(dtype=float)
            out = np.maximum(lo - x, 0.0) + np.maximum(x - hi, 0.0)
            d2 += (out / (hi - lo)) ** 2
        return np.sqrt(d2)


@dataclass
class PartitionedModel:
    """Models over boxes of the factor space, predicting as one global model."""

    response: str
    regions: list[Region]
    continuity: list[dict[str, Any]] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def variables(self) -> list[str]:
        names = [v for r in self.regions for v in r.bounds]
        names += [v for r in self.regions for v in term_variables(r.model.terms)]
        return list(dict.fromkeys(names))

    def region_of(self, data: Any) -> tuple[np.ndarray, np.ndarray]:
        """Region index of every row and whether the row lies inside that region's box."""
        frame = tsdata.to_frame(_table(data))
        for v in {f for r in self.regions for f in r.bounds}:
            if v not in frame.columns:
                raise BadInput(f"data has no column {v!r} (a partition boundary needs it)")
        inside = np.array([r.contains(frame) for r in self.regions])
        dist = np.array([r.distance(frame) for r in self.regions])
        idx = np.where(inside.any(axis=0), np.argmax(inside, axis=0), np.argmin(dist, axis=0))
        return idx, inside.any(axis=0)

    def predict(self, data: Any) -> np.ndarray:
        frame = tsdata.to_frame(_table(data))
        idx, _ = self.region_of(frame)
        out = np.empty(len(frame))
        for k, r in enumerate(self.regions):
            rows = idx == k
            if rows.any():
                out[rows] = r.model.predict(frame.loc[rows])
        return out

    def interval(
        self, data: Any, level: float = 0.95, kind: str = "prediction"
    ) -> tuple[np.ndarray, np.ndarray]:
        frame = tsdata.to_frame(_table(data))
        idx, _ = self.region_of(frame)
        lo, hi = np.empty(len(frame)), np.empty(len(frame))
        for k, r in enumerate(self.regions):
            rows = idx == k
            if rows.any():
                lo[rows], hi[rows] = r.model.interval(frame.loc[rows], level, kind)
        return lo, hi

    def to_json(self) -> dict[str, Any]:
        return {
            "response": self.response,
            "kind": "partitioned",
            "regions": [
                {"bounds": {k: list(v) for k, v in r.bounds.items()}, "model": r.model.to_json()}
                for r in self.regions
            ],
            "continuity": json_plain(self.continuity),
            "info": json_plain(self.info),
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any] | str | os.PathLike) -> PartitionedModel:
        if isinstance(obj, (str, os.PathLike)) and not str(obj).lstrip().startswith("{"):
            path = Path(obj)
            if not path.exists():
                raise BadInput(f"model {path}: no such file")
            obj = json.loads(path.read_text(encoding="utf-8"))
        elif isinstance(obj, str):
            obj = json.loads(obj)
        if not isinstance(obj, dict) or obj.get("kind") != "partitioned":
            raise BadInput("model: not a partitioned model (kind != 'partitioned')")
        regions = [
            Region(_bounds(r["bounds"], "region"), Model.from_json(r["model"]))
            for r in obj.get("regions", [])
        ]
        return cls(obj["response"], regions, list(obj.get("continuity") or []), obj.get("info", {}))

    def save(self, path: str | os.PathLike) -> Path:
        return tsdata.write_text(path, json.dumps(self.to_json(), indent=2) + "\n")

    def summary(self) -> str:
        lines = [f"Partitioned model for {self.response}: {len(self.regions)} regions"]
        for k, r in enumerate(self.regions):
            box = ", ".join(f"{lo:g} <= {f} <= {hi:g}" for f, (lo, hi) in r.bounds.items())
            lines.append(
                f"  region {k}: {box}: {len(r.model.terms)} terms, {r.model.n_points} points,"
                f" rms fit {r.model.rms_fit:.4g}"
            )
        for c in self.continuity:
            flag = "continuous" if c["continuous"] else "JUMP"
            lines.append(
                f"  boundary {c['factor']} = {c['at']:g} (regions {c['regions'][0]}|"
                f"{c['regions'][1]}): max jump {c['max_jump']:.3g}"
                f" ({c['max_jump_over_ci']:.2f} x the 95 % confidence half-width) {flag}"
            )
        return "\n".join(lines)


def _face_samples(
    a: Region, b: Region, factor: str, at: float, ranges: Mapping[str, Sequence[float]], n: int
) -> pd.DataFrame | None:
    """Grid of points on the shared face ``factor = at`` of boxes a and b."""
    axes: dict[str, np.ndarray] = {factor: np.array([at])}
    names = set(a.bounds) | set(b.bounds) | set(ranges)
    names.discard(factor)
    for v in sorted(names):
        lo = max(a.bounds.get(v, (-np.inf, np.inf))[0], b.bounds.get(v, (-np.inf, np.inf))[0])
        hi = min(a.bounds.get(v, (-np.inf, np.inf))[1], b.bounds.get(v, (-np.inf, np.inf))[1])
        if v in ranges:
            lo, hi = max(lo, ranges[v][0]), min(hi, ranges[v][1])
        if not (np.isfinite(lo) and np.isfinite(hi)) or hi < lo:
            return None
        axes[v] = np.linspace(lo, hi, n) if hi > lo else np.array([lo])
    grid = itertools.product(*axes.values())
    return pd.DataFrame(list(grid), columns=list(axes))


def continuity_check(
    pm: PartitionedModel, n_per_axis: int = 9, level: float = 0.95
) -> list[dict[str, Any]]:
    """Jumps between neighbouring regions on each shared face.

    For each pair of boxes that touch (one's upper bound of a factor is the other's lower
    bound and their other bounds overlap), samples the face, and reports the largest jump
    |m_a - m_b|, the largest jump over the half-width of its confidence interval
    t * sqrt(var_a + var_b) (simultaneous over the samples at ``level``, Bonferroni), and
    ``continuous`` when no sampled jump exceeds that half-width.
    """
    ranges: dict[str, list[float]] = {}
    for r in pm.regions:
        for v, (lo, hi) in r.model.ranges.items():
            cur = ranges.get(v, [lo, hi])
            ranges[v] = [min(cur[0], lo), max(cur[1], hi)]
    out = []
    for (i, a), (j, b) in itertools.combinations(enumerate(pm.regions), 2):
        for f in set(a.bounds) & set(b.bounds):
            faces = []
            if np.isclose(a.bounds[f][1], b.bounds[f][0]):
                faces.append((a, b, a.bounds[f][1]))
            if np.isclose(b.bounds[f][1], a.bounds[f][0]):
                faces.append((b, a, b.bounds[f][1]))
            for lo_side, hi_side, at in faces:
                pts = _face_samples(lo_side, hi_side, f, at, ranges, n_per_axis)
                if pts is None:
                    continue
                needed = set(term_variables(a.model.terms)) | set(term_variables(b.model.terms))
                missing = needed - set(pts.columns)
                for v in missing:  # a variable no boundary or range mentions: its centre
                    pts[v] = 0.0
                ya, yb = a.model.predict(pts), b.model.predict(pts)
                sim = 1.0 - (1.0 - level) / len(pts)  # Bonferroni over the samples
                la, ha = a.model.interval(pts, sim, "confidence")
                lb, hb = b.model.interval(pts, sim, "confidence")
                half = np.sqrt(((ha - la) / 2) ** 2 + ((hb - lb) / 2) ** 2)
                jump = np.abs(ya - yb)
                ratio = jump / np.where(half > 0, half, np.inf)
                k = int(np.argmax(jump))
                out.append(
                    {
                        "factor": f,
                        "at": float(at),
                        "regions": [i, j],
                        "max_jump": float(jump[k]),
                        "where": {c: float(pts[c].iloc[k]) for c in pts.columns},
                        "rms_jump": float(np.sqrt(np.mean(jump**2))),
                        "max_jump_over_ci": float(np.max(ratio)),
                        "continuous": bool(np.all(ratio <= 1.0)),
                        "n_samples": int(len(pts)),
                    }
                )
    return out


def fit_partitioned(
    data: Any,
    response: str,
    regions: Sequence[Mapping[str, Sequence[float]]],
    *,
    factors: Sequence[str] | None = None,
    max_order: int = 3,
    terms: Any = None,
    exclude_nonfinite: bool = False,
    **options: Any,
) -> PartitionedModel:
    """Fit one model per region (MOF over ``factors`` or least squares on ``terms``)."""
    from . import fit

    if not regions:
        raise BadInput("partitioned model: give at least one region")
    frame = tsdata.to_frame(_table(data))
    out = []
    for k, spec in enumerate(regions):
        bounds = _bounds(spec, f"region {k}")
        for v in bounds:
            if v not in frame.columns:
                raise BadInput(f"region {k}: data has no column {v!r}")
        box = Region(bounds, None)  # type: ignore[arg-type]
        rows = box.contains(frame)
        sub = frame.loc[rows].reset_index(drop=True)
        if len(sub) < 2:
            raise BadInput(f"region {k} ({dict(bounds)}): only {len(sub)} points inside")
        try:
            model = fit(
                sub,
                response,
                factors=factors,
                max_order=max_order,
                terms=terms,
                exclude_nonfinite=exclude_nonfinite,
                **options,
            )
        except BadInput as exc:
            raise BadInput(f"region {k} ({dict(bounds)}): {exc}") from None
        box.model = model
        out.append(box)
    pm = PartitionedModel(response, out, info={"level": 0.95})
    pm.continuity = continuity_check(pm)
    return pm
