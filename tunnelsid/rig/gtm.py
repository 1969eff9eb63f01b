"""The NASA Generic Transport Model (GTM T-2, 5.5 % scale) aerodynamics, from the package's
own tables (``tunnelsid/resources/gtm_t2.json``, generated once from the NASA .mat database
by ``tools/make_gtm_tables.py``), interpolated linearly and held at the table ends.

Inputs (CONVENTIONS names): ``alpha`` (-5..85 deg), ``beta`` (-45..45 deg), ``de``
(-30..20 deg, trailing edge down > 0, stabilizer at 0), ``da`` (-30..30 deg), ``dr``
(-45..45 deg), ``p_hat``, ``q_hat``, ``r_hat``. Outputs: body-axis CX, CY, CZ, Cl, Cm, Cn.
The static surface has the real stall and pitch break near alpha 14-16 deg.

How the NASA tables are combined:
- ailerons: ``da`` is the right aileron's deflection and the left one is at ``-da``; the
  database holds the right aileron only, so the left one is its mirror image:
  ``dC_left(alpha, beta, d) = M dC_right(alpha, -beta, d)`` with ``M`` flipping CY, Cl, Cn.
  da > 0 (right trailing edge down) rolls left (Cl < 0), as the F-16 truth.
- rudder: the database holds negative deflections only; ``dr > 0`` is the mirror image of
  ``-dr`` at ``-beta``. dr > 0 is trailing edge left (nose left, Cn < 0), as the F-16.
- rates: ``dC3_p/q/r`` are read against ``p_hat = p b/2V`` etc. (our reading of the .mat's
  doc strings), as increments over their value at zero rate, so a static point gets the
  static surface exactly.
"""

from __future__ import annotations

import base64
import functools
import json
import zlib
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np

from ..data import BODY_COEFFICIENTS
from ..tables import lookup

#: The mirror image y -> -y: side force, rolling and yawing moments change sign.
MIRROR = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
#: Reference geometry of the T-2 (NASA GTM DesignSim): span, chord in m; area in m^2.
GEOMETRY = {"b": 6.85 * 0.3048, "c": 0.9153 * 0.3048, "S": 5.902 * 0.3048**2}


@dataclass(frozen=True)
class Table:
    axes: tuple[str, ...]
    breakpoints: tuple[np.ndarray, ...]
    components: tuple[str, ...]
    data: np.ndarray  # grid axes..., components

    def __call__(self, *xs: Any) -> np.ndarray:
        """Values at the points (trailing axis: components), linear, held at the ends."""
        return lookup(self.breakpoints, self.data, xs)

    def six(self, *xs: Any) -> np.ndarray:
        """As :meth:`__call__`, spread onto the six components (zeros for absent ones)."""
        part = self(*xs)
        out = np.zeros(part.shape[:-1] + (6,))
        for k, name in enumerate(self.components):
            out[..., BODY_COEFFICIENTS.index(name)] = part[..., k]
        return out


def _decode(t: dict) -> Table:
    raw = zlib.decompress(base64.b64decode(t["data"]))
    data = np.frombuffer(raw, dtype="<f4").astype(float).reshape(t["shape"])
    return Table(
        axes=tuple(t["axes"]),
        breakpoints=tuple(np.asarray(b, dtype=float) for b in t["breakpoints"]),
        components=tuple(t["components"]),
        data=data,
    )


@functools.lru_cache(maxsize=1)
def load_tables() -> dict[str, Table]:
    """The packaged GTM tables (read and decoded once), as stored in the NASA database."""
    text = resources.files("tunnelsid").joinpath("resources/gtm_t2.json").read_text("utf-8")
    return {k: _decode(t) for k, t in json.loads(text)["tables"].items()}


@functools.lru_cache(maxsize=1)
def _rate_increments() -> dict[str, Table]:
    """The rate tables less their zero-rate column. Zero is a breakpoint of every rate axis,
    so interpolating these equals interpolating the table and subtracting its value at zero
    rate, in one lookup."""
    out = {}
    for key in ("dC3_p", "dC3_q", "dC3_r"):
        t = load_tables()[key]
        i0 = int(np.flatnonzero(t.breakpoints[1] == 0.0)[0])
        out[key] = Table(t.axes, t.breakpoints, t.components, t.data - t.data[:, i0 : i0 + 1])
    return out


def ranges() -> dict[str, tuple[float, float]]:
    """Valid input ranges (the table spans; beyond them the tables hold their end values)."""
    t = load_tables()
    span = {}
    for table in t.values():
        for a, b in zip(table.axes, table.breakpoints, strict=True):
            lo, hi = span.get(a, (b[0], b[-1]))
            span[a] = (float(min(lo, b[0])), float(max(hi, b[-1])))
    rud = t["dC6_rud"].breakpoints[2]
    span["dr"] = (float(rud[0]), float(-rud[0]))
    span["alpha"] = (float(t["C6_bas"].breakpoints[0][0]), float(t["C6_bas"].breakpoints[0][-1]))
    return span


def coefficients(
    alpha: Any,
    beta: Any = 0.0,
    de: Any = 0.0,
    da: Any = 0.0,
    dr: Any = 0.0,
    p_hat: Any = 0.0,
    q_hat: Any = 0.0,
    r_hat: Any = 0.0,
) -> dict[str, np.ndarray]:
    """Body-axis CX, CY, CZ, Cl, Cm, Cn of the GTM T-2 (inputs broadcast together)."""
    t = load_tables()
    alpha, beta, de, da, dr, p_hat, q_hat, r_hat = np.broadcast_arrays(
        *[np.asarray(x, dtype=float) for x in (alpha, beta, de, da, dr, p_hat, q_hat, r_hat)]
    )
    C = t["C6_bas"](alpha, beta)
    C = C + t["dC3_ele"].six(alpha, beta, de)
    ail = t["dC6_ail"]
    C = C + ail(alpha, beta, da) + MIRROR * ail(alpha, -beta, -da)
    mirrored = (dr > 0)[..., None]  # a positive deflection: the mirror image of -dr at -beta
    rud = t["dC6_rud"](alpha, np.where(dr > 0, -beta, beta), -np.abs(dr))
    C = C + np.where(mirrored, MIRROR * rud, rud)
    rates = _rate_increments()
    for key, rate in (("dC3_p", p_hat), ("dC3_q", q_hat), ("dC3_r", r_hat)):
        C = C + rates[key].six(alpha, rate)
    return {name: C[..., k] for k, name in enumerate(BODY_COEFFICIENTS)}
