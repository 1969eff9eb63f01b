"""Reduction of campaign steps: the causal context (preceding zero, latest tare polar) of
each step, the same for the live run and for ``tunnelsid reduce DIR`` (re-reduction,
:func:`reduce_campaign`); the raw step files and the folder's points.nc/points.csv.

A data step is reduced with the bridge zeros of the last wind-off zero before it and the
weight tare fitted to the last complete tare polar before it; nothing taken later changes a
point already reduced, so the live reduction and the re-reduction agree exactly.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import xarray as xr

from .. import __version__
from .. import data as tsdata
from ..errors import BadInput
from ..reduce import (
    BRIDGES,
    COMPONENTS,
    Calibration,
    ReductionConfig,
    TarePolar,
    fit_weight_tare,
    loads_from_bridges,
    reduce_points,
)
from ..reduce.chain import reduction_attrs
from .folder import require_consistent
from .journal import Journal, Step
from .plan import CONFIRMATION

#: Per-step labels copied into every reduced row.
STEP_LABELS = ("point", "run_order", "block", "replicate", "check_standard", "sweep")


def reduction_config(
    settings: Mapping[str, Any], rig_config: Any, tares_mode: str
) -> ReductionConfig:
    """The chain's config from the campaign's ``[reduction]`` and the rig file."""
    model = dict(getattr(rig_config, "model", {}) or {})
    cal = settings.get("calibration", "rig")
    if cal == "rig":
        balance = getattr(rig_config, "balance", None)
        if not balance:
            raise BadInput('reduction.calibration = "rig" but the rig file has no [balance]')
        calibration = Calibration.from_mapping(balance, "rig file balance")
    else:
        calibration = Calibration.from_mapping(cal, "reduction.calibration")
    try:
        mrc = tuple(float(x) for x in settings.get("mrc", model.get("mrc", (0.0, 0.0, 0.0))))
    except (TypeError, ValueError):
        raise BadInput("reduction.mrc: expected three numbers (m)") from None
    if len(mrc) != 3:
        raise BadInput("reduction.mrc: expected three numbers (m)")
    geometry = {}
    for key in ("S", "c", "b"):
        if key in settings:
            geometry[key] = float(settings[key])
        elif key in model:
            geometry[key] = float(model[key])
        else:
            raise BadInput(f"reduction.{key}: not given and not in the rig file's [model]")
    return ReductionConfig(
        calibration=calibration,
        mrc=mrc,  # type: ignore[arg-type]
        tares=tares_mode,
        moment_transfer=bool(settings.get("moment_transfer", True)),
        blockage=bool(settings.get("blockage", False)),
        eps_solid=float(settings.get("eps_solid", 0.0)),
        wake_blockage=bool(settings.get("wake_blockage", False)),
        lift_interference=bool(settings.get("lift_interference", False)),
        delta=float(settings.get("delta", 0.0)),
        tunnel_area=None if "tunnel_area" not in settings else float(settings["tunnel_area"]),
        q_min=float(settings.get("q_min", 1.0)),
        **geometry,
    )


def step_raw(samples: xr.Dataset, step: Step, time_offset: float) -> xr.Dataset:
    """The raw record of one step as stored on disk: the rig samples with campaign time
    (s since the campaign started), the commanded ``<name>_set`` and the step's labels."""
    ds = samples.copy()
    if "time" in ds.coords:
        ds = ds.assign_coords(time=("sample", np.asarray(ds["time"].values, float) + time_offset))
        ds["time"].attrs.update(units="s", long_name="seconds since the campaign started")
    for name, value in step.setpoints.items():
        ds[f"{name}_set"] = ((), float(value))
    ds["step"] = ((), int(step.id))
    for name in STEP_LABELS:
        value = getattr(step, name)
        if value is not None and name not in ds:  # a rig that tracks sweep itself wins
            ds[name] = ((), int(value))
    if "point" in ds:  # one step per file: here ``point`` is the test matrix's point id
        ds["point"].attrs["long_name"] = tsdata.VARIABLES[tsdata.MATRIX_POINT][1]
    ds.attrs.update(kind=step.kind, origin=step.origin, step=int(step.id))
    return ds


def write_raw(ds: xr.Dataset, path: Path) -> None:
    """One step's raw record (:func:`step_raw`) as CF netCDF at ``path`` (atomic)."""
    step = ds.attrs.get("step", path.stem)
    tsdata.write_netcdf(
        ds,
        path,
        title=f"tunnelsid raw samples of campaign step {step}",
        history=f"raw samples of step {step} ({ds.attrs.get('kind', 'data')}) acquired",
    )


def load_raw(path: Path) -> xr.Dataset:
    """One step's raw samples (dimension sample)."""
    try:
        with xr.open_dataset(path, engine="netcdf4") as ds:
            return tsdata.annotate(ds.load())
    except (OSError, ValueError) as exc:
        raise BadInput(f"raw samples {path}: unreadable ({exc})") from None


class ReductionContext:
    """Zeros and tares seen so far, in step order; ``reduce(step, raw)`` gives a row."""

    def __init__(
        self, config: ReductionConfig, zero_track: tuple[np.ndarray, np.ndarray] | None = None
    ) -> None:
        self.config = config
        # (times (s), bridges (n, 6) mV/V) of every wind-off zero of the campaign: when
        # given (re-reduction after the run), a point's zero is interpolated linearly in time
        # between the zeros that bracket it, which removes the balance's thermal drift
        # between zeros; live reduction can only use the zero before the point.
        self.zero_track = zero_track
        self.zero: np.ndarray | None = None
        self.zero_step: int | None = None
        self.att0 = (0.0, 0.0)  # attitude of the last zero (alpha, beta), deg
        self._tare_key: tuple[int, int] | None = None
        self.tare_points: dict[int, list[dict[str, float]]] = {}
        self.tare: Any = None
        self.tare_info: dict[str, Any] = {"mode": config.tares}
        self.tare_fits: list[dict[str, Any]] = []

    def observe(self, step: Step, row: Mapping[str, Any]) -> None:
        """Take in a reduced zero or tare row (from the journal, or freshly reduced)."""
        if step.kind == "zero":
            self.zero = np.array([row[b] for b in BRIDGES], dtype=float)
            self.zero_step = step.id
            self.att0 = (float(row.get("alpha", 0.0)), float(row.get("beta", 0.0)))
        elif step.kind == "tare" and step.tare_group is not None:
            self.tare_points.setdefault(step.tare_group, []).append(dict(row))

    def _tare_model(self) -> Any:
        """The tare from the latest tare group (refitted when a group has grown)."""
        if self.config.tares == "off":
            return None
        if not self.tare_points:
            raise BadInput("reduce: tares are on but no wind-off tare polar precedes this point")
        group = max(self.tare_points)
        pts = self.tare_points[group]
        key = (group, len(pts))
        if self._tare_key != key:
            alpha = np.array([p["alpha"] for p in pts])
            loads = np.array([[p[c] for c in COMPONENTS] for p in pts])
            if self.config.tares == "fit":
                self.tare = self._fit_weight(pts, alpha, loads)
            else:
                self.tare = TarePolar(alpha=alpha, loads_table=loads)
            self._tare_key = key
            info = {"tare_group": group, **self.tare.describe()}
            self.tare_fits.append(info)
            self.tare_info = info
        return self.tare

    def _fit_weight(self, pts: list[dict[str, Any]], alpha: np.ndarray, loads: np.ndarray):
        """W and CG from a tare polar, then refined on total loads: with the weight at the
        zeros known, the polar's bridges are referred to no load and refitted (the
        calibration's cross terms of the weight with itself go away; three passes)."""
        a0, b0 = float(pts[0].get("alpha0", 0.0)), float(pts[0].get("beta0", 0.0))
        fit = fit_weight_tare(loads, alpha, alpha0=a0, beta0=b0)
        if not self.config.zeros or "zero_bridges" not in pts[0]:
            return fit
        cal = self.config.calibration
        R = np.array([[p[b] for b in BRIDGES] for p in pts])
        R0 = np.array(pts[0]["zero_bridges"], dtype=float)
        for _ in range(3):
            total, _n = loads_from_bridges(R - (R0 - cal.bridges(fit.zero_loads())), cal)
            fit = replace(fit_weight_tare(total, alpha, absolute=True), alpha0=a0, beta0=b0)
        return fit

    def reduce(self, step: Step, raw: xr.Dataset) -> dict[str, Any]:
        """One step's reduced row (plain floats and ints, for the journal)."""
        cfg = self.config
        if step.kind == "zero":
            return _means(raw) | {"step": step.id}
        if self.zero is None and cfg.zeros:
            raise BadInput(f"reduce: step {step.id} has no wind-off zero before it")
        zero = self._zero_for(raw)
        if step.kind == "tare":
            tare_cfg = replace(cfg, tares="off")
            out = reduce_points([raw], tare_cfg, zeros=zero)
            row = _row(out)
            row["alpha0"], row["beta0"] = self.att0
            row["zero_bridges"] = [float(z) for z in zero] if zero is not None else None
            return row
        tare = self._tare_model()
        out = reduce_points([raw], cfg, zeros=zero, tare=tare)
        row = _row(out)
        row["zero_step"] = self.zero_step
        return row

    def _zero_for(self, raw: xr.Dataset) -> np.ndarray | None:
        """The zero of a point: the last one, or interpolated in time along the track."""
        if self.zero_track is None or self.zero is None or "time" not in raw.coords:
            return self.zero
        times, bridges = self.zero_track
        t = float(np.nanmean(raw["time"].values))
        return np.array([np.interp(t, times, bridges[:, j]) for j in range(bridges.shape[1])])

    def attrs(self) -> dict[str, Any]:
        out = reduction_attrs(self.config, self.tare_info)
        out["zeros_between"] = "interpolated in time" if self.zero_track else "previous zero"
        out["tare_fits"] = json.dumps(self.tare_fits)
        return out


def _means(raw: xr.Dataset) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, v in raw.data_vars.items():
        if "sample" in v.dims and np.issubdtype(v.dtype, np.number):
            out[str(name)] = float(np.nanmean(v.values))
            out[f"{name}_std"] = float(np.nanstd(v.values, ddof=1)) if v.size > 1 else 0.0
        elif v.dims == () and np.issubdtype(v.dtype, np.number):
            out[str(name)] = v.values.item()
    if "time" in raw.coords:
        out["time"] = float(np.nanmean(raw["time"].values))
    return out


def _row(ds: xr.Dataset) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, v in ds.variables.items():
        if v.dims == ("point",):
            value = v.values[0]
            out[str(name)] = value.item() if hasattr(value, "item") else value
    return out


def run_step_reduction(ctx: ReductionContext, step: Step, raw: xr.Dataset) -> dict[str, Any]:
    """Reduce a step and let the context observe it (zero and tare rows feed later steps)."""
    row = ctx.reduce(step, raw)
    ctx.observe(step, row)
    if step.kind == "data":  # the point's role: held out of every fit, or fitted
        row[tsdata.CONFIRMATION] = int(step.origin == CONFIRMATION)
    return row


def replay(ctx: ReductionContext, steps: Sequence[Step]) -> None:
    """Feed the context with the zero and tare rows already reduced in the journal."""
    for s in steps:
        if s.state == "reduced" and s.reduced is not None and s.kind in ("zero", "tare"):
            ctx.observe(s, s.reduced)


#: Columns the reduction derives from the measured loads: outputs, never causes.
DERIVED = ("d_alpha", "eps_blockage", "qbar_corrected", "alpha_uncorrected")


def _role(ds: xr.Dataset, name: str, factors: Sequence[str]) -> str:
    """``attrs["role"]`` of a campaign column (see ``tunnelsid.data.variable_role``)."""
    if name in factors:
        return "factor"
    if name in DERIVED:
        return "response"
    role = tsdata.variable_role(ds, name)
    # a conventional factor the design did not vary (qbar held, da at 0) is a covariate
    return "covariate" if role == "factor" else role


def points_dataset(
    rows: Sequence[Mapping[str, Any]],
    factors: Sequence[str],
    units: Mapping[str, str],
    attrs: Mapping[str, Any],
) -> xr.Dataset:
    """The campaign dataset from reduced data rows, with units and each column's role
    (factor, setpoint, covariate, category, label, response, spread).

    Dimension ``point`` indexed by the journal step of each point (unique, increasing); the
    test matrix's point id is the ``matrix_point`` variable (:func:`tunnelsid.data.point_layout`).
    """
    if rows:
        df = pd.DataFrame(list(rows))
        if "step" in df.columns:  # the index: the journal step, in acquisition order
            df = df.sort_values("step", kind="stable")
    else:
        df = pd.DataFrame({f: pd.Series(dtype=float) for f in factors})
    ds = tsdata.from_frame(df)
    for name in list(ds.data_vars):
        n = str(name)
        base = n[:-4] if n.endswith("_std") or n.endswith("_set") else n
        if "units" not in ds[n].attrs:
            u = units.get(base) or tsdata.units_of(base)
            if u:
                ds[n].attrs["units"] = tsdata.normalise_units(u)
        if n.endswith("_set"):
            ds[n].attrs["long_name"] = f"commanded {base}"
            if base in units:
                ds[n].attrs["units"] = tsdata.normalise_units(units[base])
    for name, var in ds.variables.items():
        var.attrs["role"] = _role(ds, str(name), factors)
    if tsdata.CONFIRMATION in ds:
        ds[tsdata.CONFIRMATION].attrs.update(
            long_name="confirmation point: 1 = held out of every fit, 0 = fitted",
            flag_values=np.array([0, 1], dtype=np.int8),
            flag_meanings="fitted confirmation",
        )
    ds.attrs.update({k: v for k, v in attrs.items() if v is not None})
    ds.attrs.setdefault("software", f"tunnelsid {__version__}")
    ds.attrs["factors"] = ",".join(factors)
    return ds


def provenance(meta: Mapping[str, Any], ctx: ReductionContext) -> dict[str, Any]:
    """Dataset attrs: where the points come from (the journal's ``meta``) and how they were
    reduced."""
    return {
        "campaign": meta.get("campaign"),
        "campaign_sha256": meta.get("campaign_sha256"),
        "campaign_source": meta.get("campaign_source"),
        "rig_source": meta.get("rig_source"),
        "design_source": meta.get("design_source"),
        "terms": ",".join(meta.get("terms", [])),
        "software": f"tunnelsid {__version__}",
        **ctx.attrs(),
    }


def write_points(
    out: Path,
    journal: Journal,
    ctx: ReductionContext,
    units: Mapping[str, str],
    live: Sequence[Mapping[str, Any]] | None = None,
) -> xr.Dataset:
    """points.nc and points.csv from the journal's reduced data rows (atomic writes); the
    last live-model report, when given, in the attrs."""
    meta = journal.meta()
    rows = [s.reduced for s in journal.steps("WHERE kind='data' AND state='reduced'")]
    attrs = provenance(meta, ctx)
    if live:
        attrs["live_model"] = json.dumps(live[-1], default=str)
    ds = points_dataset(rows, meta["factors"], units, attrs)
    title = f"tunnelsid campaign {meta.get('campaign') or out.name}: reduced points"
    tsdata.write_table(ds, out / "points.nc", title=title, history=f"{len(rows)} points reduced")
    tsdata.write_table(ds, out / "points.csv")
    return ds


def _zero_track(folder: Path, steps: Sequence[Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """Times (s) and mean bridge outputs (mV/V) of every wind-off zero, in time order."""
    track = []
    for step in steps:
        if step.kind == "zero":
            raw = load_raw(folder / step.raw)
            bridges = [float(np.nanmean(raw[b].values)) for b in BRIDGES]
            track.append((float(np.nanmean(raw["time"].values)), bridges))
    if len(track) < 2:
        return None
    track.sort()
    return np.array([t for t, _ in track]), np.array([b for _, b in track])


def reduce_campaign(
    campaign_dir: str | os.PathLike,
    *,
    reduction: dict[str, Any] | None = None,
    zeros: str = "previous",
) -> xr.Dataset:
    """Re-reduce a campaign folder from its raw samples, without the tunnel.

    Runs every recorded step through the same causal chain as the live run (zeros, tare
    polars, data points in step order). With the folder's own settings the result equals
    its points.nc; ``reduction`` (a ``[reduction]`` table, optionally with ``tares_mode``)
    re-reduces with other settings, e.g. the wall corrections switched on. A folder whose
    journal disagrees with its raw files (:func:`.folder.require_consistent`: a raw file changed,
    missing or unknown) is refused (BadInput). ``zeros``:
    "previous" (as live: the last wind-off zero before each point) or "interpolate"
    (linear in time between the zeros that bracket each point: the balance's thermal drift
    between zeros removed, what only a reduction after the run can do).
    """
    if zeros not in ("previous", "interpolate"):
        raise BadInput(f"reduce: zeros {zeros!r}: expected previous or interpolate")
    from ..rig import load_rig_file
    from ..validate import read_toml

    folder = Path(campaign_dir)
    if not (folder / Journal.FILE).exists():
        raise BadInput(f"{folder}: not a campaign folder (no {Journal.FILE})")
    raw_cfg, _ = read_toml(folder / "campaign.toml", "campaign file")
    settings = dict(raw_cfg.get("reduction", {}))
    tares_mode = raw_cfg.get("tares", {}).get("mode", "fit")
    if reduction:
        reduction = dict(reduction)
        tares_mode = reduction.pop("tares_mode", tares_mode)
        settings.update(reduction)
    cfg = reduction_config(settings, load_rig_file(folder / "rig.toml"), tares_mode)
    rows = []
    with Journal(folder / Journal.FILE) as journal:
        # the samples must be the ones the journal recorded as measured
        refuse = f"; refusing to re-reduce: see tunnelsid check {folder}"
        require_consistent(folder, journal, refuse, what="reduce")
        meta = journal.meta()
        steps = list(journal.steps("WHERE state IN ('acquired', 'reduced') AND raw IS NOT NULL"))
        ctx = ReductionContext(cfg, _zero_track(folder, steps) if zeros == "interpolate" else None)
        for step in steps:
            row = run_step_reduction(ctx, step, load_raw(folder / step.raw))
            if step.kind == "data":
                rows.append(row)
    attrs = {**provenance(meta, ctx), "rereduced_from": str(folder)}
    return points_dataset(rows, meta["factors"], meta.get("units") or {}, attrs)
