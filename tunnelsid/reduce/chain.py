"""The reduction chain: raw balance samples of many points to the campaign point table.

``reduce_points(raw, config, zeros=..., tare=...)`` runs the steps of ``steps.py`` on every
sample of every point (so the per-point standard deviations carry the noise through the
whole nonlinear chain), then averages over samples. Each step can be switched off in the
config; the output's attrs record which ran and with what parameters.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import xarray as xr

from .. import __version__
from .. import data as tsdata
from ..errors import BadInput
from ..validate import json_plain
from . import steps
from .steps import BRIDGES, COMPONENTS, Calibration


@dataclass(frozen=True)
class ReductionConfig:
    """What the chain needs besides the samples: calibration, geometry and step switches.

    ``mrc``: the moment reference centre minus the balance moment centre (m, body axes).
    ``S`` (m^2), ``c`` and ``b`` (m): reference area, chord, span. ``tunnel_area``: the test
    section cross-section C (m^2) for the wall corrections. ``eps_solid``: solid blockage;
    ``wake_blockage`` adds ``S/(4C) CD_u``; ``delta``: the lift-interference factor.
    """

    calibration: Calibration
    S: float
    c: float
    b: float
    mrc: tuple[float, float, float] = (0.0, 0.0, 0.0)
    zeros: bool = True
    tares: str = "fit"  # fit | polar | off
    moment_transfer: bool = True
    blockage: bool = False
    eps_solid: float = 0.0
    wake_blockage: bool = False
    lift_interference: bool = False
    delta: float = 0.0
    tunnel_area: float | None = None
    q_min: float = 1.0
    rel_tol: float = 1e-5
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("S", "c", "b"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise BadInput(f"reduction.{name}: expected a positive number, got {v!r}")
        if self.tares not in ("fit", "polar", "off"):
            raise BadInput(f"reduction.tares {self.tares!r}: expected fit, polar or off")
        if (self.blockage or self.lift_interference) and not (
            self.tunnel_area and self.tunnel_area > 0
        ):
            raise BadInput(
                "reduction.tunnel_area: wall corrections need the test-section area (m^2)"
            )

    def describe(self) -> list[dict[str, Any]]:
        """The steps in order, each with ``on`` and its parameters (goes into attrs)."""
        return [
            {"step": "zeros", "on": self.zeros, "what": "bridge outputs minus wind-off zeros"},
            {
                "step": "loads",
                "on": True,
                "what": "F(k+1) = C1^-1 [dR - C2 h(F(k))]",
                "rel_tol": self.rel_tol,
                "nonlinear": not self.calibration.is_linear,
            },
            {"step": "tares", "on": self.tares != "off", "mode": self.tares},
            {
                "step": "moment_transfer",
                "on": self.moment_transfer,
                "what": "M_mrc = M_bmc - r x F",
                "r": list(self.mrc),
            },
            {"step": "axes", "on": True, "what": "body -> stability -> wind (L, D, Y)"},
            {
                "step": "coefficients",
                "on": True,
                "S": self.S,
                "c": self.c,
                "b": self.b,
                "q_min": self.q_min,
            },
            {
                "step": "blockage",
                "on": self.blockage,
                "what": "q_c = q_u (1 + eps)^2",
                "eps_solid": self.eps_solid,
                "wake": self.wake_blockage,
                "tunnel_area": self.tunnel_area,
            },
            {
                "step": "lift_interference",
                "on": self.lift_interference,
                "what": "d_alpha = delta (S/C) C_L",
                "delta": self.delta,
                "tunnel_area": self.tunnel_area,
            },
        ]


def stack_samples(raw: xr.Dataset | Sequence[xr.Dataset]) -> xr.Dataset:
    """Per-point sample Datasets (dimension ``sample``) stacked along ``point``.

    Points with fewer samples are padded with NaN (ignored by the averages).
    """
    if isinstance(raw, xr.Dataset):
        if "point" not in raw.dims:
            return raw.expand_dims("point")
        return raw
    items = list(raw)
    if not items:
        raise BadInput("reduce: no points to reduce")
    if len(items) == 1:  # one point (the live run): no concatenation needed
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # a scalar label named "point"
            return items[0].expand_dims("point")
    cleaned = []
    for ds in items:
        if "time" in ds.coords and "sample" in ds.dims:
            ds = ds.reset_coords("time") if "time" in ds.coords else ds
        cleaned.append(ds.drop_vars([v for v in ds.coords if v == "sample"], errors="ignore"))
    with warnings.catch_warnings():
        # a scalar label named "point" (the design point id) becomes a plain variable
        warnings.simplefilter("ignore", UserWarning)
        return xr.concat(cleaned, dim="point", join="outer", coords="minimal", compat="override")


def _samples(ds: xr.Dataset, name: str, default: float | np.ndarray | None = None) -> np.ndarray:
    """Variable ``name`` as a (point, sample) float array; a (point,) variable broadcasts."""
    n_p = ds.sizes["point"]
    n_s = ds.sizes.get("sample", 1)
    if name in ds.variables:
        v = ds.variables[name]  # the Variable: no DataArray construction (hot path)
        arr = np.asarray(v.transpose(*[d for d in ("point", "sample") if d in v.dims]).values)
        arr = arr.astype(float)
        if v.dims == ("point",):
            arr = arr[:, None]
        elif v.dims == ():
            arr = np.full((n_p, 1), float(arr))
        return np.broadcast_to(arr, (n_p, n_s)).astype(float)
    if default is None:
        raise BadInput(f"reduce: the raw samples have no channel {name!r}")
    return np.broadcast_to(np.asarray(default, dtype=float).reshape(-1, 1), (n_p, n_s)).copy()


def _zero_array(zeros: Any, n_points: int) -> np.ndarray:
    z = np.asarray(zeros, dtype=float)
    if z.shape == (6,):
        z = np.broadcast_to(z, (n_points, 6))
    if z.shape != (n_points, 6):
        raise BadInput(f"reduce: zeros must be 6 values or one row of 6 per point, got {z.shape}")
    return z


def bridge_loads(
    raw: xr.Dataset, config: ReductionConfig, zeros: Any = None, zero_loads: Any = None
) -> np.ndarray:
    """Steps 1-2: per-sample balance loads ``(point, sample, 6)`` from the bridges.

    ``zero_loads``: the loads on the balance when the zeros were read (the weight at the
    zero attitude), when known. Then the zeros are referred to no load,
    ``R_e = R_0 - (C1 F_0 + C2 h(F_0))``, and the loads are total loads; without it they are
    loads relative to the zero condition (exact only for a linear calibration).
    """
    R = np.stack([_samples(raw, b) for b in BRIDGES], axis=-1)
    if config.zeros:
        if zeros is None:
            raise BadInput("reduce: the zeros step is on but no wind-off zeros were given")
        R0 = _zero_array(zeros, R.shape[0])
        if zero_loads is not None:
            R0 = R0 - config.calibration.bridges(np.asarray(zero_loads, dtype=float))
        R = steps.subtract_zeros(R, R0[:, None, :])
    ok = np.all(np.isfinite(R), axis=-1)
    F = np.full(R.shape, np.nan)
    if ok.any():
        F[ok], _ = steps.loads_from_bridges(R[ok], config.calibration, rel_tol=config.rel_tol)
    return F


def reduce_points(
    raw: xr.Dataset | Sequence[xr.Dataset],
    config: ReductionConfig,
    *,
    zeros: Any = None,
    tare: Any = None,
) -> xr.Dataset:
    """Reduce raw samples (dimensions point, sample) to a point table (dimension point).

    ``zeros``: wind-off bridge outputs, 6 values or one row per point (mV/V).
    ``tare``: a :class:`steps.WeightTare` or :class:`steps.TarePolar` (required unless
    ``config.tares == "off"``). Channels alpha, beta (deg) and qbar (Pa) set the attitude
    and dynamic pressure of every sample. Every other sample channel is averaged into a
    point variable with its ``<name>_std``; (point,)-only variables pass through.
    """
    raw = stack_samples(raw)
    n_s = raw.sizes.get("sample", 1)
    alpha = _samples(raw, "alpha", _pointwise(raw, "alpha_set", 0.0))
    beta = _samples(raw, "beta", _pointwise(raw, "beta_set", 0.0))
    q = _samples(raw, "qbar", _pointwise(raw, "qbar_set", None))

    tare_info: dict[str, Any] = {"mode": "off"}
    if config.tares == "off":
        loads = bridge_loads(raw, config, zeros)
    elif tare is None:
        raise BadInput("reduce: the tares step is on but no tare model was given")
    elif isinstance(tare, steps.WeightTare):
        # a weight model knows the load at the zeros: total loads minus the weight (exact
        # with a nonlinear calibration, where the cross terms of weight and air load matter)
        loads = bridge_loads(raw, config, zeros, zero_loads=tare.zero_loads())
        loads = loads - tare.weight(alpha, beta)
        tare_info = tare.describe()
    else:
        loads = steps.remove_tares(bridge_loads(raw, config, zeros), tare, alpha, beta)
        tare_info = tare.describe()

    def body_loads(loads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        F, M = steps.balance_to_body(loads)
        if config.moment_transfer:
            M = steps.transfer_moments(F, M, np.asarray(config.mrc, dtype=float))
        return F, M

    F, M = body_loads(loads)

    def coefficients(q_eff: np.ndarray, a: np.ndarray, F=F, M=M) -> dict[str, np.ndarray]:
        with np.errstate(divide="ignore", invalid="ignore"):
            qs = np.where(q_eff >= config.q_min, q_eff * config.S, np.nan)
            LDY = steps.wind_axes(F, a, beta)
            Ms = steps.stability_moments(M, a)
            return {
                "CL": LDY[..., 0] / qs,
                "CD": LDY[..., 1] / qs,
                "CY": LDY[..., 2] / qs,
                "CX": F[..., 0] / qs,
                "CZ": F[..., 2] / qs,
                "Cl": M[..., 0] / (qs * config.b),
                "Cm": M[..., 1] / (qs * config.c),
                "Cn": M[..., 2] / (qs * config.b),
                "Cl_s": Ms[..., 0] / (qs * config.b),
                "Cn_s": Ms[..., 2] / (qs * config.b),
                "CY_body": F[..., 1] / qs,
            }

    coef = coefficients(q, alpha)
    extra: dict[str, np.ndarray] = {}
    q_c, alpha_c = q, alpha
    if config.blockage:
        eps = np.full_like(q, config.eps_solid)
        if config.wake_blockage:
            eps = eps + steps.wake_blockage(coef["CD"], config.S, float(config.tunnel_area))
        q_c = steps.blockage_q(q, eps)
        extra["eps_blockage"] = eps
        extra["qbar_corrected"] = q_c
    if config.lift_interference:
        CL_u = coefficients(q_c, alpha)["CL"]
        d_alpha = steps.lift_interference(CL_u, config.delta, config.S, float(config.tunnel_area))
        alpha_c = alpha + np.nan_to_num(d_alpha)
        extra["d_alpha"] = d_alpha
        extra["alpha_uncorrected"] = alpha
    if config.blockage or config.lift_interference:
        coef = coefficients(q_c, alpha_c)

    cal_std = _calibration_std(
        config, loads, body_loads, coef, lambda F, M: coefficients(q_c, alpha_c, F, M)
    )
    columns: dict[str, tuple[str, np.ndarray]] = {}
    per_sample: dict[str, np.ndarray] = {}
    for name, v in raw.variables.items():
        if name in raw.data_vars and "sample" in v.dims and np.issubdtype(v.dtype, np.number):
            per_sample[str(name)] = _samples(raw, str(name))
        elif v.dims == ("point",):  # labels (a "point" label becomes the index coordinate)
            columns[str(name)] = ("point", np.asarray(v.values))
    if "time" in raw.coords and "sample" in raw["time"].dims:
        per_sample["time"] = _samples(raw, "time")
    if config.lift_interference:
        per_sample["alpha"] = alpha_c
    for j, comp in enumerate(COMPONENTS):
        per_sample[comp] = loads[..., j]
    per_sample.update(extra)
    per_sample.update(coef)
    units = {"qbar_corrected": "Pa", "d_alpha": "deg", "eps_blockage": "1"}
    units.update({c: u for c, u in zip(COMPONENTS, ("N",) * 3 + ("N*m",) * 3, strict=True)})
    ddof = 1 if n_s > 1 else 0
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN wind-off coefficients
        for name, arr in per_sample.items():
            columns[name] = ("point", np.nanmean(arr, axis=1))
            if name != "time":
                columns[f"{name}_std"] = ("point", np.nanstd(arr, axis=1, ddof=ddof))
    for name, std in cal_std.items():
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            columns[f"{name}_cal_std"] = ("point", np.nanmean(std, axis=1))
    out = xr.Dataset(columns)
    for name, var in out.variables.items():
        n = str(name)
        base = n[:-4] if n.endswith("_std") else n
        u = units.get(base) or tsdata.units_of(base) or _channel_units(raw, base)
        if u:
            var.attrs["units"] = u
        if n != base:
            var.attrs["long_name"] = f"standard deviation over the {n_s} samples of {base}"
        elif base in tsdata.VARIABLES:
            var.attrs["long_name"] = tsdata.VARIABLES[base][1]
    out.attrs.update(reduction_attrs(config, tare_info))
    return out


def _channel_units(raw: xr.Dataset, name: str) -> str | None:
    """Units a raw channel carries in its attrs (the rig's), if any."""
    if name in raw.variables:
        return raw.variables[name].attrs.get("units")
    return None


def reduction_attrs(config: ReductionConfig, tare_info: Mapping[str, Any]) -> dict[str, Any]:
    """Provenance attrs: one ``reduction_<step>`` on/off each, and the full JSON record."""
    record = config.describe()
    for item in record:
        if item["step"] == "tares":
            item.update({k: v for k, v in tare_info.items() if k != "mode"})
    attrs: dict[str, Any] = {f"reduction_{i['step']}": "on" if i["on"] else "off" for i in record}
    attrs["reduction"] = json.dumps(json_plain(record, nonfinite="keep"))
    attrs["reduction_software"] = f"tunnelsid {__version__}"
    return attrs


def _pointwise(raw: xr.Dataset, name: str, default: float | None) -> Any:
    if name in raw.variables and raw[name].dims == ("point",):
        return np.asarray(raw[name].values, dtype=float)
    return default


def _calibration_std(config, loads, body_loads, coef, coefficients) -> dict[str, np.ndarray]:
    """Per-sample 1-sigma of each coefficient from the calibration's load uncertainty
    ``u`` (6; N, N*m; components independent): ``sigma_C = sqrt(sum_j (dC/dF_j u_j)^2)``,
    the coefficients being linear in the loads at fixed attitude and qbar (empty when the
    calibration states no uncertainty)."""
    u = config.calibration.uncertainty
    if u is None:
        return {}
    var = {name: np.zeros_like(v) for name, v in coef.items()}
    for j in range(6):
        shifted = loads.copy()
        shifted[..., j] += u[j]
        moved = coefficients(*body_loads(shifted))
        for name in var:
            var[name] += (moved[name] - coef[name]) ** 2
    return {name: np.sqrt(v) for name, v in var.items()}
