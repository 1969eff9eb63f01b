"""The F-16 low-speed aerodynamic model (NASA TP-1538 data after Stevens & Lewis), from the
package's own tables (``tunnelsid/resources/f16_aero.json``, generated once from NASA's
F16_aero.dml by ``tools/make_f16_tables.py``).

Inputs in tunnelsid names and units (CONVENTIONS): ``alpha``, ``beta``, ``de``, ``da``,
``dr`` in deg; ``p_hat = p b/2V``, ``q_hat = q c/2V``, ``r_hat = r b/2V``. Outputs: body-axis
CX, CY, CZ, Cl, Cm, Cn about the moment reference centre (35 % MAC). Signs as in the NASA
file: de > 0 trailing edge down (nose down), da > 0 rolls left (Cl < 0), dr > 0 trailing
edge left (nose left, Cn < 0), beta > 0 wind from the right.

Names of the DML (vt ft/s, p/q/r rad/s, el, ail, rdr deg) map to ours as
``el -> de, ail -> da, rdr -> dr, p -> p_hat = p bspan/(2 vt)``, likewise q with cbar and r
with bspan; ``coefficients_from_dml_inputs`` does that mapping.

All tables are linear in each axis and held at their end values beyond the breakpoints
(the file's ``extrapolate="neither"``): alpha -10..45 deg, beta -30..30 deg, de -24..24 deg.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np

from ..tables import lookup

#: DML output varID -> tunnelsid coefficient name.
DML_OUTPUTS = {"cx": "CX", "cy": "CY", "cz": "CZ", "cl": "Cl", "cm": "Cm", "cn": "Cn"}
FT = 0.3048


@dataclass(frozen=True)
class F16Tables:
    """The tables by key (axes, breakpoints, values) and, for evaluation, the same tables
    stacked by shared axes so that each group is interpolated once."""

    constants: dict[str, float]
    tables: dict[str, tuple[tuple[str, ...], tuple[np.ndarray, ...], np.ndarray]]
    groups: tuple[tuple[tuple[str, ...], tuple[np.ndarray, ...], np.ndarray, tuple[str, ...]], ...]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> F16Tables:
        tables = {}
        by_axes: dict[tuple, list[str]] = {}
        for key, t in data["tables"].items():
            bps = tuple(np.asarray(b, dtype=float) for b in t["breakpoints"])
            tables[key] = (tuple(t["axes"]), bps, np.asarray(t["values"], dtype=float))
            sig = (tuple(t["axes"]), tuple(b.tobytes() for b in bps))
            by_axes.setdefault(sig, []).append(key)
        groups = []
        for keys in by_axes.values():
            axes, bps, _ = tables[keys[0]]
            stacked = np.stack([tables[k][2] for k in keys], axis=-1)
            groups.append((axes, bps, stacked, tuple(keys)))
        return cls(constants=dict(data["constants"]), tables=tables, groups=tuple(groups))

    def lookup_all(self, values: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Every table at the points ``values`` (axis name -> array), by key."""
        out = {}
        for axes, bps, stacked, keys in self.groups:
            res = lookup(bps, stacked, [values[a] for a in axes])
            for i, k in enumerate(keys):
                out[k] = res[..., i]
        return out

    def ranges(self) -> dict[str, tuple[float, float]]:
        """Span of the breakpoints per input (beyond it the tables hold their end values)."""
        out: dict[str, tuple[float, float]] = {}
        for axes, bps, _ in self.tables.values():
            for a, b in zip(axes, bps, strict=True):
                name = "beta" if a == "absbeta" else a
                lo, hi = (-b[-1], b[-1]) if a == "absbeta" else (b[0], b[-1])
                a0, b0 = out.get(name, (lo, hi))
                out[name] = (float(min(a0, lo)), float(max(b0, hi)))
        return out

    @property
    def span_m(self) -> float:
        return self.constants["bspan_ft"] * FT

    @property
    def chord_m(self) -> float:
        return self.constants["cbar_ft"] * FT


@functools.lru_cache(maxsize=1)
def load_tables() -> F16Tables:
    """The packaged F-16 tables (read once)."""
    text = resources.files("tunnelsid").joinpath("resources/f16_aero.json").read_text("utf-8")
    return F16Tables.from_dict(json.loads(text))


def coefficients(
    alpha: Any,
    beta: Any = 0.0,
    de: Any = 0.0,
    da: Any = 0.0,
    dr: Any = 0.0,
    p_hat: Any = 0.0,
    q_hat: Any = 0.0,
    r_hat: Any = 0.0,
    *,
    tables: F16Tables | None = None,
) -> dict[str, np.ndarray]:
    """Body-axis CX, CY, CZ, Cl, Cm, Cn of the F-16 (inputs broadcast together)."""
    t = tables or load_tables()
    c = t.constants
    arrays = np.broadcast_arrays(
        *[np.asarray(x, dtype=float) for x in (alpha, beta, de, da, dr, p_hat, q_hat, r_hat)]
    )
    alpha, beta, de, da, dr, p_hat, q_hat, r_hat = arrays
    T = t.lookup_all({"alpha": alpha, "beta": beta, "absbeta": np.abs(beta), "de": de})
    dail = da / c["da_scale"]
    drdr = dr / c["dr_scale"]
    sign = np.where(beta < 0, -1.0, 1.0)
    cx = T["CX0"] + q_hat * T["CXq"]
    cy = (
        c["CY_beta"] * beta
        + c["CY_da"] * dail
        + c["CY_dr"] * drdr
        + T["CYp"] * p_hat
        + T["CYr"] * r_hat
    )
    cz = (
        T["CZ0"] * (1.0 - (beta / c["rtd"]) ** 2)
        + c["CZ_de"] * de / c["de_scale"]
        + q_hat * T["CZq"]
    )
    cl = (
        sign * T["Cl0_abs"]
        + T["Cl_da"] * dail
        + T["Cl_dr"] * drdr
        + T["Clp"] * p_hat
        + T["Clr"] * r_hat
    )
    cm = T["Cm0"] + q_hat * T["Cmq"]
    cn = (
        sign * T["Cn0_abs"]
        + T["Cn_da"] * dail
        + T["Cn_dr"] * drdr
        + T["Cnp"] * p_hat
        + T["Cnr"] * r_hat
    )
    return {"CX": cx, "CY": cy, "CZ": cz, "Cl": cl, "Cm": cm, "Cn": cn}


def coefficients_from_dml_inputs(
    inputs: Mapping[str, Any], tables: F16Tables | None = None
) -> dict[str, np.ndarray]:
    """The model at the DML's inputs (vt ft/s, alpha, beta, el, ail, rdr deg, p, q, r
    rad/s), mapped explicitly to tunnelsid's names."""
    t = tables or load_tables()
    c = t.constants
    two_v = 2.0 * np.asarray(inputs["vt"], dtype=float)
    return coefficients(
        alpha=inputs["alpha"],
        beta=inputs["beta"],
        de=inputs["el"],
        da=inputs["ail"],
        dr=inputs["rdr"],
        p_hat=np.asarray(inputs["p"], dtype=float) * c["bspan_ft"] / two_v,
        q_hat=np.asarray(inputs["q"], dtype=float) * c["cbar_ft"] / two_v,
        r_hat=np.asarray(inputs["r"], dtype=float) * c["bspan_ft"] / two_v,
        tables=t,
    )
