"""Dynamic runs on a rig: forced oscillations, ramps, sweeps; stored as a (run, time) Dataset.

``run_dynamic(rig, schedule, qbar=..., out=DIR)`` takes the wind-off zeros and a wind-off tare
polar over the schedule's alpha range, brings the tunnel to ``qbar``, then for every
trajectory (an xarray Dataset with dimension ``time`` and variable ``alpha`` in deg, such as
``tunnelsid.design.dynamic`` makes) calls the rig's dynamic mode ``rig.move(trajectory)``
and reduces every sample through the same reduction chain as static points
(``tunnelsid.reduce.reduce_points``, one sample per row), so the coefficients of a dynamic
run are computed exactly as a static point's. The result has dimensions (run, time), time in
s from each run's start, variables alpha, alpha_dot, q, qbar, V and the coefficients, the
trajectory's numeric attrs as (run,) variables, each run's UTC start date ``run_start``, and
attrs ``l`` (m) and ``V`` (m/s), ready for ``tunnelsid indicial``. With ``out`` it is written
to ``DIR/dynamic.nc`` atomically after every run, so a fault loses at most the run in
progress; on disk the dimension ``time`` is ``sample`` with coordinate ``elapsed_time`` (CF-1.8,
``tunnelsid.data.dynamic_file_layout``), and ``ts.load`` reads it back as (run, time).

With ``realtime=["CZ", ...]`` every run's reduced samples are also fed, one at a time, to the
real-time frequency-domain estimators (``tunnelsid.model.indicial_frequency``: a sweep's
indicial parameters, an oscillation's in-phase and out-of-phase components, after every
cycle) and the estimates land in ``DIR/realtime.json`` (atomically, after every run), where
the live page (``tunnelsid.campaign.watch``) shows them. The rig's dynamic mode hands the
samples over when the run ends; the estimators are causal and keep no history.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import xarray as xr

from .. import data as tsdata
from ..errors import BadInput, RigFault
from ..reduce import BRIDGES, fit_weight_tare, reduce_points
from ..reduce.chain import bridge_loads
from ..validate import json_plain
from .reduction import reduction_config

R_AIR = 287.05  # J/(kg K)
#: Per-sample channels kept in the dynamic dataset besides the coefficients.
KEEP = ("alpha", "alpha_dot", "q", "qbar", "V", "beta", "de", "da", "dr", "T0", "p0", "T_balance")
#: (units, long_name) of the trajectories' parameters stored as (run,) variables.
PARAMETERS = {
    "alpha0": ("degree", "mean angle of attack of the motion"),
    "amplitude": ("degree", "amplitude of the angle-of-attack motion"),
    "k": ("1", "reduced frequency omega l / V"),
    "l": ("m", "reference length of the reduced frequency"),
    "V_nominal": ("m/s", "airspeed the reduced frequency was designed for"),
    "omega": ("rad/s", "angular frequency of the oscillation"),
    "frequency_hz": ("Hz", "frequency of the oscillation"),
    "cycles": ("1", "number of oscillation cycles"),
    "rate": ("Hz", "sample rate of the trajectory"),
    "alpha_start": ("degree", "angle of attack at the start of the ramp"),
    "alpha_end": ("degree", "angle of attack at the end of the ramp"),
    "rate_deg_s": ("degree/s", "pitch rate of the ramp"),
    "hold": ("s", "hold before and after the ramp"),
    "ramp_time": ("s", "duration of the ramp"),
    "f0": ("Hz", "fundamental frequency of the sweep"),
    "f_min": ("Hz", "lowest frequency of the sweep"),
    "f_max": ("Hz", "highest frequency of the sweep"),
    "duration": ("s", "duration of the trajectory"),
    "relative_peak_factor": ("1", "relative peak factor of the input"),
    "start_time": ("s", "rig clock time at the start of the run"),
    "schedule_run": ("1", "row of the oscillation schedule the run comes from"),
}
#: Each run's acquisition start (UTC), a (run,) datetime64 variable.
RUN_START = "run_start"
RUN_START_LONG_NAME = "date and time (UTC) at which the run's acquisition started"


def run_dynamic(
    rig: Any,
    schedule: Sequence[xr.Dataset] | xr.Dataset | pd.DataFrame,
    *,
    qbar: float,
    out: str | os.PathLike | None = None,
    rate: float | None = None,
    reduction: Mapping[str, Any] | None = None,
    tare_alphas: Sequence[float] | None = None,
    zero_duration: float = 1.0,
    tare_duration: float = 0.5,
    sample_rate_static: float = 200.0,
    realtime: Sequence[str] = (),
) -> xr.Dataset:
    """Run ``schedule`` (see :func:`trajectories_of`) on ``rig`` at ``qbar`` (Pa).

    ``reduction``: the campaign's ``[reduction]`` settings (geometry defaults to the rig
    file's ``[model]``, calibration to its ``[balance]``); ``tare_alphas``: wind-off tare
    attitudes (default 5 over the schedule's alpha range); ``rate``: sample rate of the
    dynamic mode (Hz, default the rig's); ``realtime``: responses estimated in real time
    (see the module docstring). Returns the (run, time) Dataset.
    """
    if not hasattr(rig, "move"):
        raise BadInput("dynamic runs: this rig has no dynamic mode (no move(trajectory) method)")
    trajectories = trajectories_of(schedule)
    if not (np.isfinite(qbar) and qbar > 0):
        raise BadInput(f"dynamic runs: qbar {qbar!r} must be a positive number of Pa")
    config = reduction_config(dict(reduction or {}), rig.config, "fit")
    lo = min(float(t["alpha"].min()) for t in trajectories)
    hi = max(float(t["alpha"].max()) for t in trajectories)
    alphas = list(tare_alphas) if tare_alphas is not None else list(np.linspace(lo, hi, 5))
    out_path = None if out is None else Path(out) / "dynamic.nc"

    # wind-off zeros at the safe attitude, then the wind-off tare polar (gravity on the
    # metric part) referred to it
    axes = getattr(rig.config, "axes", {})
    alpha_zero = float(axes["alpha"].safe) if "alpha" in axes else 0.0
    rig.set({"alpha": alpha_zero, "qbar": 0.0}).wait()
    zero = rig.acquire(zero_duration, sample_rate_static)
    zeros = np.array([float(zero[b].mean()) for b in BRIDGES])
    tare_loads, tare_att = [], []
    for a in alphas:
        rig.set({"alpha": float(a)}).wait()
        raw = rig.acquire(tare_duration, sample_rate_static)
        loads = bridge_loads(_as_points(raw, per_sample=False), config, zeros)
        tare_loads.append(np.nanmean(loads[0], axis=0))
        tare_att.append(float(raw["alpha"].mean()))
    tare = fit_weight_tare(np.array(tare_loads), np.array(tare_att), alpha0=alpha_zero)

    rig.set({"alpha": float(trajectories[0]["alpha"].values[0]), "qbar": float(qbar)}).wait()
    runs: list[xr.Dataset] = []
    estimates: list[dict[str, Any]] = []
    result = None
    try:
        for i, traj in enumerate(trajectories):
            started = _dt.datetime.now(_dt.UTC)
            samples = rig.move(traj, rate) if rate else rig.move(traj)
            runs.append(
                reduce_run(samples, config, zeros, tare, run=i, trajectory=traj, started=started)
            )
            l_ref = float(samples.attrs.get("l", np.nan))
            result = stack_reduced_runs(runs, l=l_ref)
            if out_path is not None:
                write_dynamic(result, out_path)
            if realtime:
                estimates += realtime_run(stack_reduced_runs(runs[-1:], l=l_ref), realtime)
                if out is not None:
                    tsdata.write_text(
                        Path(out) / "realtime.json",
                        json.dumps(json_plain({"runs": estimates}), allow_nan=False) + "\n",
                    )
    finally:
        try:
            rig.set({"qbar": 0.0})
        except RigFault:
            pass
    assert result is not None
    return result


def realtime_run(run: xr.Dataset, responses: Sequence[str]) -> list[dict[str, Any]]:
    """The real-time estimates of one reduced run (a one-run (run, time) Dataset) for each
    response; a run with no estimator (a ramp) gives none."""
    from ..model.indicial import dynamic_runs
    from ..model.indicial_frequency import realtime_estimates

    out = []
    for response in responses:
        (one,) = dynamic_runs(run, [response])
        est = realtime_estimates(one, response)
        if est is not None:
            est["input"] = str(run["input"].values[0]) if "input" in run else est["kind"]
            out.append(est)
    return out


def trajectories_of(schedule: Any) -> list[xr.Dataset]:
    """The runs of a schedule as trajectories (Datasets with dimension time and alpha, deg).

    ``schedule``: a list of such Datasets (``tunnelsid.design.dynamic.forced_oscillation``,
    ``ramp``, ``schroeder_sweep``, ``multisine``), a (run, time) Dataset
    (``schedule_inputs``; NaN padding dropped, the run's attrs kept), or an
    ``oscillation_schedule`` table (built with ``forced_oscillation`` at its l and V attrs).
    """
    if isinstance(schedule, pd.DataFrame):
        from ..design.dynamic import forced_oscillation

        l, V = schedule.attrs.get("l"), schedule.attrs.get("V")
        if l is None or V is None:
            raise BadInput("dynamic schedule: the table needs attrs l and V (oscillation_schedule)")
        out = []
        for r in schedule.itertuples():
            traj = forced_oscillation(r.alpha0, r.amplitude, r.k, l, V, r.cycles, r.rate)
            traj.attrs["schedule_run"] = int(r.run)
            out.append(traj)
        schedule = out
    elif isinstance(schedule, xr.Dataset) and "run" in schedule.dims:
        out = []
        for i in range(schedule.sizes["run"]):
            one = schedule.isel(run=i)
            one = one.isel(time=np.flatnonzero(np.isfinite(one["alpha"].values)))
            one.attrs = {**schedule.attrs, "schedule_run": int(np.asarray(one["run"]).item())}
            out.append(one.drop_vars("run"))
        schedule = out
    trajectories = list(schedule)
    if not trajectories:
        raise BadInput("dynamic runs: the schedule is empty")
    for i, traj in enumerate(trajectories):
        if not isinstance(traj, xr.Dataset) or "alpha" not in traj or "time" not in traj.coords:
            raise BadInput(f"dynamic schedule run {i}: expected a Dataset with time and alpha")
    return trajectories


def _as_points(samples: xr.Dataset, per_sample: bool) -> xr.Dataset:
    """Rig samples as raw (point, sample): one point per sample, or one point of them all."""
    data = {}
    for name, v in samples.data_vars.items():
        if v.dims != ("sample",):
            continue
        arr = np.asarray(v.values, dtype=float)
        data[str(name)] = (("point", "sample"), arr[:, None] if per_sample else arr[None, :])
    t = np.asarray(samples["time"].values, dtype=float)
    coords = {"time": (("point", "sample"), t[:, None] if per_sample else t[None, :])}
    return xr.Dataset(data, coords=coords)


def reduce_run(
    samples: xr.Dataset,
    config: Any,
    zeros: np.ndarray,
    tare: Any,
    *,
    run: int,
    trajectory: xr.Dataset | None = None,
    started: _dt.datetime | None = None,
) -> xr.Dataset:
    """One dynamic run: every sample reduced to coefficients (dimension time, s from the
    run's start), V from qbar and the air density ``p0 / (R T0)``; ``started`` (the date the
    acquisition began, timezone-aware) becomes the attr ``run_start`` (datetime64, UTC)."""
    reduced = reduce_points(_as_points(samples, per_sample=True), config, zeros=zeros, tare=tare)
    t = np.asarray(samples["time"].values, dtype=float)
    cols: dict[str, Any] = {}
    for name in (*KEEP, *tsdata.COEFFICIENT_COLUMNS):
        if name in reduced:
            cols[name] = ("time", np.asarray(reduced[name].values, dtype=float))
    if "qbar" in cols and "T0" in cols and "p0" in cols:
        rho = cols["p0"][1] / (R_AIR * cols["T0"][1])
        cols["V"] = ("time", np.sqrt(2.0 * np.clip(cols["qbar"][1], 0.0, None) / rho))
    ds = xr.Dataset(cols, coords={"time": t - t[0]})
    ds.attrs.update({"run": int(run), "start_time": float(t[0])})
    if started is not None:
        utc = started.astimezone(_dt.UTC).replace(tzinfo=None)
        ds.attrs[RUN_START] = np.datetime64(utc, "us").astype("datetime64[ns]")
    # the rig's attrs (its l, its rate) win over the trajectory's nominal ones; a nominal
    # value named like a measured channel (the design's V) is kept as <name>_nominal
    for source in (samples.attrs, trajectory.attrs if trajectory is not None else {}):
        for k, v in source.items():
            key = f"{k}_nominal" if k in ds.data_vars else k
            if isinstance(v, (int, float, str, np.number)) and key not in ds.attrs:
                ds.attrs[key] = v
    return ds


def stack_reduced_runs(runs: Sequence[xr.Dataset], *, l: float) -> xr.Dataset:
    """Runs (dimension time each) as one (run, time) Dataset padded with NaN; the runs'
    scalar attrs become (run,) variables (NaN or "" where a run lacks one), ``run_start`` a
    (run,) datetime64 coordinate (NaT where a run lacks one); attrs l (m) and V (mean
    airspeed, m/s). Runs are aligned by sample index: rig clocks jitter."""
    n = max(r.sizes["time"] for r in runs)
    longest = max(runs, key=lambda r: r.sizes["time"])
    names = list(dict.fromkeys(str(k) for r in runs for k in r.data_vars))
    data = {}
    for name in names:
        arr = np.full((len(runs), n), np.nan)
        for i, r in enumerate(runs):
            if name in r:
                arr[i, : r.sizes["time"]] = r[name].values
        data[name] = (("run", "time"), arr)
    ds = xr.Dataset(
        data, coords={"run": [int(r.attrs["run"]) for r in runs], "time": longest["time"].values}
    )
    keys = list(dict.fromkeys(k for r in runs for k in r.attrs if k not in ("run", "rig", "mode")))
    for k in keys:
        values = [r.attrs.get(k) for r in runs]
        if k == RUN_START:
            nat = np.datetime64("NaT", "ns")
            starts = np.array([nat if v is None else v for v in values], "datetime64[ns]")
            attrs = {"standard_name": "time", "long_name": RUN_START_LONG_NAME}
            ds = ds.assign_coords({k: ("run", starts, attrs)})  # each run's date, for CF tools
        elif all(v is None or isinstance(v, (int, float, np.number)) for v in values):
            ds[k] = ("run", np.array([np.nan if v is None else v for v in values], dtype=float))
        else:
            ds[k] = ("run", np.asarray(["" if v is None else str(v) for v in values]))
        if k in PARAMETERS:
            ds[k].attrs.update(units=PARAMETERS[k][0], long_name=PARAMETERS[k][1])
    ds.attrs.update(
        {"l": float(l), "V": float(np.nanmean(ds["V"].values)) if "V" in ds else float("nan")}
    )
    ds["time"].attrs.update(units="s", long_name=tsdata.ELAPSED_TIME_LONG_NAME)
    return tsdata.annotate(ds)


def write_dynamic(ds: xr.Dataset, path: str | os.PathLike) -> Path:
    """Write the (run, time) Dataset as CF-1.8 netCDF (the layout of
    :func:`tunnelsid.data.dynamic_file_layout`), atomically."""
    return tsdata.write_netcdf(
        tsdata.dynamic_file_layout(ds),
        path,
        title="tunnelsid dynamic runs (forced oscillations, ramps, sweeps)",
        history=f"{ds.sizes.get('run', 0)} dynamic runs reduced",
    )
