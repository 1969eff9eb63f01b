"""``design(spec) -> Design``: a test matrix and its figures of merit from a design spec.

The spec is the CONVENTIONS "Design spec" (a dict, a TOML file or TOML text)::

    [factors.alpha]
    range = [-4.0, 20.0]
    units = "deg"
    [design]
    kind = "d-optimal"
    model = "quadratic"
    runs = 15

plus these optional ``[design]`` keys: ``blocks``, ``randomize``, ``order`` ("random" |
"travel" | "standard"), ``check_standard`` (true, or a table of factor values),
``constraints`` (list of inequalities), ``starts`` (random restarts), ``whole_plots``,
``levels`` (factorial levels), ``generators``/``fraction`` (fractional factorials),
``ccd_type``/``axial`` (CCD), ``points_per_sweep``/``polar`` (OFAT) and a ``[design.power]``
table (``effect``, ``sigma``, ``alpha``, ``target``). ``runs`` counts the design points
before replication: the matrix has ``runs * (replicates + 1)`` runs plus centre points and
check standards.

Size limits (:data:`LIMITS`, checked before anything is built): ``runs``, ``center_points``
and a full factorial's level combinations at most 5000, ``replicates`` 100, ``levels`` 101,
``points_per_sweep`` 1000, ``starts`` 1000, and the whole matrix at most 100000 rows.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .. import data as tsdata
from ..errors import BadInput
from ..terms import Term, model_terms, polynomial_terms
from ..validate import json_plain, parse_toml, read_toml
from . import classic, spacefill
from .coded import compile_terms
from .merit import figures_of_merit, region
from .optimal import coordinate_exchange
from .order import arrange
from .space import FactorSpace, space_from_spec

KINDS = (
    "full-factorial",
    "fractional-factorial",
    "ccd",
    "box-behnken",
    "lhs",
    "sobol",
    "halton",
    "d-optimal",
    "i-optimal",
    "a-optimal",
    "ofat",
)
_DESIGN_KEYS = {
    "kind",
    "model",
    "runs",
    "center_points",
    "centre_points",
    "replicates",
    "seed",
    "blocks",
    "randomize",
    "randomise",
    "order",
    "check_standard",
    "check_standards",
    "constraints",
    "starts",
    "whole_plots",
    "levels",
    "generators",
    "fraction",
    "ccd_type",
    "axial",
    "points_per_sweep",
    "polar",
    "power",
    "factors",
}
_POWER_KEYS = {"effect", "sigma", "alpha", "target"}


@dataclass
class Design:
    """A test matrix (one row per run, in run order) and what it is worth.

    ``matrix`` columns: the factors (natural units), ``run_order`` (1..N), ``block`` (1..B),
    ``replicate`` (0 for the first run of a point, 1, 2... for its repeats), ``point`` (the
    design point id shared by replicates), ``check_standard`` (0/1) and, for split plots,
    ``whole_plot``.
    """

    matrix: pd.DataFrame
    factors: FactorSpace
    terms: list[Term]
    figures: dict[str, Any]
    kind: str
    seed: int
    spec: dict[str, Any] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def coded(self) -> np.ndarray:
        """The runs in coded units u = (x - mid) / half, shape (N, k)."""
        return self.factors.code(self.matrix[self.factors.names].to_numpy(dtype=float))

    def to_json(self) -> dict[str, Any]:
        """Figures of merit at the top level, then the design description and the matrix."""
        out = dict(self.figures)
        out.update(
            {
                "kind": self.kind,
                "seed": self.seed,
                "model": [str(t) for t in self.terms],
                "factors": self.factors.to_json(),
                "info": self.info,
                "matrix": {c: self.matrix[c].tolist() for c in self.matrix.columns},
            }
        )
        return json_plain(out)

    def summary(self) -> str:
        f = self.figures
        lines = [
            f"{self.kind} design: {f['n_runs']} runs, {len(self.factors.names)} factors "
            f"({', '.join(self.factors.names)}), model of {f['n_parameters']} terms",
            f"  D-efficiency {f['d_efficiency']:.3f} (vs the continuous optimum), "
            f"G-efficiency {f['g_efficiency']:.3f}",
            f"  I criterion {f['i_criterion']:.4g} (mean prediction variance / sigma^2, "
            f"{f['i_moments']} moments), A criterion {f['a_criterion']:.4g}",
            f"  max VIF {f['max_vif']:.3g}, condition number {f['condition_number']:.3g}",
            f"  df: pure error {f['df_pure_error']}, lack of fit {f['df_lack_of_fit']}, "
            f"residual {f['df_residual']}",
        ]
        if "resolution" in self.info:
            lines.append(
                f"  resolution {self.info['resolution']}: I = "
                + " = ".join(self.info["defining_relation"])
            )
        order = self.info.get("order", {})
        if order:
            mr = order.get("max_rank_correlation") or {}
            lines.append(
                f"  order {order['method']}, {order['blocking']}; largest |rank correlation| "
                f"of run order with a factor {abs(mr.get('rho', 0.0)):.2f} ({mr.get('factor')}); "
                f"travel {order['travel_ratio']:.2f} x a random order"
            )
        if "power" in f:
            pw = f["power"]
            lines.append(
                f"  power to detect {pw['effect']:g} with sigma {pw['sigma']:g}: "
                f"min {pw['min']:.3f}; runs needed for {pw['target']:g}: {pw['runs_needed']}"
            )
        return "\n".join(lines)

    def save(self, path: str | os.PathLike) -> Path:
        """Write the matrix as CSV or netCDF (by suffix), atomically."""
        path = Path(path)
        if path.suffix.lower() == ".nc":
            # one row per run; the matrix's point id is ``matrix_point`` as in point tables
            ds = tsdata.from_frame(self.matrix.rename(columns={"point": tsdata.MATRIX_POINT}))
            for name in self.factors.names:
                ds[name].attrs["units"] = self.factors.units[name] or ds[name].attrs.get(
                    "units", ""
                )
            ds.attrs.update(
                {
                    "kind": self.kind,
                    "seed": self.seed,
                    "model": ",".join(str(t) for t in self.terms),
                    "figures": json.dumps(json_plain(self.figures)),
                    "factors": json.dumps(self.factors.to_json()),
                }
            )
            return tsdata.write_table(
                ds, path, title=f"tunnelsid test matrix ({self.kind})", history="design made"
            )
        return tsdata.write_table(self.matrix, path)


# -- spec loading --------------------------------------------------------------------------
def load_spec(spec: Any) -> dict[str, Any]:
    """A design spec as a dict, from a dict, a TOML path or TOML text."""
    if isinstance(spec, Mapping):
        return dict(spec)
    if isinstance(spec, (str, os.PathLike)):
        text = str(spec)
        path = Path(text)
        looks_like_toml = "\n" in text or "[" in text or "=" in text
        if not looks_like_toml or path.suffix.lower() == ".toml":
            return read_toml(path, "SPEC")[0]
        return parse_toml(text, "SPEC")
    raise BadInput(f"SPEC: expected a dict, a TOML path or TOML text, got {type(spec).__name__}")


#: Largest value of each size key of ``[design]`` (a tunnel campaign is thousands of points
#: at most; a larger number is a typo that would exhaust memory or time).
LIMITS = {
    "runs": 5000,
    "center_points": 5000,
    "centre_points": 5000,
    "replicates": 100,
    "levels": 101,
    "points_per_sweep": 1000,
    "starts": 1000,
    "whole_plots": 5000,
    "blocks": 5000,
}
MAX_MATRIX_ROWS = 100_000


def _int(table: Mapping, key: str, default: int, low: int = 0) -> int:
    v = table.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int):
        raise BadInput(f"design.{key} = {v!r}: expected an integer")
    if v < low:
        raise BadInput(f"design.{key} = {v}: must be >= {low}")
    high = LIMITS.get(key)
    if high is not None and v > high:
        raise BadInput(f"design.{key} = {v}: must be <= {high} (the documented limit)")
    return v


def _bool(table: Mapping, key: str, default: bool) -> bool:
    v = table.get(key, default)
    if not isinstance(v, bool):
        raise BadInput(f"design.{key} = {v!r}: expected true or false")
    return v


def _default_model(kind: str, table: Mapping, space: FactorSpace) -> list[Term]:
    if kind == "full-factorial":
        # interactions, plus the square of every factor set at three or more levels
        n_lev = table.get("levels", 2)
        caps = {f.name: min(2, (len(f.levels) if f.levels else n_lev) - 1) for f in space.factors}
        return polynomial_terms(space.names, 2, per_factor=caps)
    if kind == "fractional-factorial":
        return model_terms(space.names, "linear")
    if kind == "ofat":
        return polynomial_terms(space.names, 2, interactions=False)
    return model_terms(space.names, "quadratic")


def _center(space: FactorSpace) -> np.ndarray:
    return np.array([float(f.snap(np.array(0.0))) for f in space.factors])


def _check_point(space: FactorSpace, spec_value: Any) -> np.ndarray | None:
    """The check-standard point in coded units (None when the spec asks for none)."""
    if spec_value is None or spec_value is False:
        return None
    if spec_value is True:
        u = np.array(
            [
                float(f.snap(f.code(f.baseline)))
                if f.baseline is not None
                else float(f.snap(np.array(0.0)))
                for f in space.factors
            ]
        )
    elif isinstance(spec_value, Mapping):
        unknown = set(spec_value) - set(space.names)
        if unknown:
            raise BadInput(f"design.check_standard: {sorted(unknown)[0]!r} is not a factor")
        u = _center(space)
        for name, v in spec_value.items():
            j = space.index(name)
            f = space.factors[j]
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise BadInput(f"design.check_standard.{name} = {v!r}: expected a number")
            if not f.low <= v <= f.high:
                raise BadInput(f"design.check_standard.{name} = {v}: outside the range")
            cu = float(f.code(v))
            if f.is_discrete and np.min(np.abs(f.coded_levels - cu)) > 1e-9:
                raise BadInput(f"design.check_standard.{name} = {v}: not one of the levels")
            u[j] = cu
    else:
        raise BadInput(
            f"design.check_standard = {spec_value!r}: expected true or a table of factor values"
        )
    if not space.feasible(u[None, :])[0]:
        raise BadInput("design.check_standard: the check-standard point violates a constraint")
    return u


def _power(table: Any) -> dict[str, float] | None:
    if table is None:
        return None
    if not isinstance(table, Mapping):
        raise BadInput("design.power: expected a table with effect and sigma")
    unknown = set(table) - _POWER_KEYS
    if unknown:
        raise BadInput(f"design.power: unknown key {sorted(unknown)[0]!r}")
    out = {}
    for key, default in (("effect", None), ("sigma", None), ("alpha", 0.05), ("target", 0.8)):
        v = table.get(key, default)
        if v is None:
            raise BadInput(f"design.power.{key}: missing")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
            raise BadInput(f"design.power.{key} = {v!r}: expected a positive number")
        out[key] = float(v)
    if not out["alpha"] < 1 or not out["target"] < 1:
        raise BadInput("design.power: alpha and target must be below 1")
    return out


def _check_levels(U: np.ndarray, space: FactorSpace, kind: str) -> None:
    """Classic designs must land on the levels of discrete factors and inside the limits."""
    for j, f in enumerate(space.factors):
        lo, hi = f.coded_limits
        if np.any(U[:, j] < lo - 1e-9) or np.any(U[:, j] > hi + 1e-9):
            x = f.decode(U[:, j])
            bad = x[(U[:, j] < lo - 1e-9) | (U[:, j] > hi + 1e-9)]
            raise BadInput(
                f"design.kind = {kind!r}: factor {f.name} needs {bad.min():.4g}..{bad.max():.4g}, "
                f"outside its range [{f.low:g}, {f.high:g}]; give factors.{f.name}.limits or "
                "use an inscribed or face-centred design"
            )
        if f.is_discrete:
            miss = np.min(np.abs(U[:, j, None] - f.coded_levels[None, :]), axis=1) > 1e-9
            if miss.any():
                v = float(f.decode(U[miss, j][0]))
                raise BadInput(
                    f"design.kind = {kind!r}: factor {f.name} needs the setting {v:.6g}, "
                    "which is not one of its levels"
                )
    bad = ~space.feasible(U)
    if bad.any():
        raise BadInput(
            f"design.kind = {kind!r}: {int(bad.sum())} of {len(U)} runs violate the constraints; "
            "use an optimal or a sobol/halton design for a constrained region"
        )


def _two_level_ok(space: FactorSpace, kind: str) -> None:
    for f in space.factors:
        if f.is_discrete and len(f.levels) != 2:
            raise BadInput(
                f"design.kind = {kind!r}: factor {f.name} has {len(f.levels)} levels; "
                "a two-level design sets only its range ends"
            )


def build(spec: Any) -> Design:
    """Validate a spec and build its design (see module docstring)."""
    spec = load_spec(spec)
    table = spec.get("design")
    if not isinstance(table, Mapping):
        raise BadInput("design: the spec needs a [design] table with at least kind = ...")
    unknown = set(table) - _DESIGN_KEYS
    if unknown:
        raise BadInput(
            f"design: unknown key {sorted(unknown)[0]!r} (known: {', '.join(sorted(_DESIGN_KEYS))})"
        )
    kind = table.get("kind")
    if kind is None:
        raise BadInput(f"design.kind: missing (one of {', '.join(KINDS)})")
    if kind not in KINDS:
        raise BadInput(f"design.kind = {kind!r}: unknown kind (expected one of {', '.join(KINDS)})")
    constraints = table.get("constraints", spec.get("constraints"))
    # the factors may also sit inside the design table (a campaign file's [design.factors])
    factors = spec.get("factors", table.get("factors"))
    space = space_from_spec(factors, constraints)
    seed = _int(table, "seed", 1)
    rng = np.random.default_rng(seed)
    model_spec = table.get("model")
    if model_spec is None:
        terms = _default_model(kind, table, space)
    else:
        if not isinstance(model_spec, (str, list)):
            raise BadInput(f"design.model = {model_spec!r}: expected a name or a list of terms")
        terms = model_terms(space.names, model_spec)
    model = compile_terms(terms, space)
    p = model.p
    n_center = _int(table, "center_points", _int(table, "centre_points", 0))
    replicates = _int(table, "replicates", 0)
    size = _int(table, "runs", 0) if "runs" in table else 0
    if isinstance(size, int) and size * (replicates + 1) + n_center > MAX_MATRIX_ROWS:
        raise BadInput(
            f"design.replicates = {replicates}: {size} runs x {replicates + 1} copies is more"
            f" than the limit of {MAX_MATRIX_ROWS} matrix rows"
        )
    blocks = _int(table, "blocks", 1, low=1)
    randomize = _bool(table, "randomize", _bool(table, "randomise", kind != "ofat"))
    order = table.get("order", "random" if randomize else "standard")
    if order not in ("random", "travel", "standard"):
        raise BadInput(f"design.order = {order!r}: expected random, travel or standard")
    if order == "standard":
        randomize = False
    check = _check_point(space, table.get("check_standard", table.get("check_standards")))
    power = _power(table.get("power"))
    info: dict[str, Any] = {}
    whole_plot = None

    def runs_key(default: int) -> int:
        return _int(table, "runs", default, low=1)

    if kind == "full-factorial":
        n_lev = _int(table, "levels", 2, low=2)
        combos = math.prod(len(f.coded_levels) if f.is_discrete else n_lev for f in space.factors)
        if combos > LIMITS["runs"]:
            raise BadInput(
                f"design.kind = 'full-factorial': {combos} level combinations, more than the"
                f" limit of {LIMITS['runs']} runs; use fewer levels or a fractional design"
            )
        per = [
            f.coded_levels if f.is_discrete else np.linspace(-1, 1, n_lev) for f in space.factors
        ]
        U = classic.full_factorial(per)
        U = np.vstack([U, np.repeat(_center(space)[None, :], n_center, axis=0)])
        _check_levels(U, space, kind)
    elif kind == "fractional-factorial":
        _two_level_ok(space, kind)
        frac = _fraction(table, space)
        info.update(_fraction_info(frac, space))
        U = np.vstack([frac.runs, np.zeros((n_center, space.k))])
        _check_levels(U, space, kind)
    elif kind == "ccd":
        ccd_type = classic.CCD_TYPES.get(str(table.get("ccd_type", "face-centred")).lower())
        if ccd_type is None:
            raise BadInput(
                f"design.ccd_type = {table.get('ccd_type')!r}: expected "
                "circumscribed, inscribed or face-centred"
            )
        frac = _fraction(table, space) if "fraction" in table or "generators" in table else None
        axial = table.get("axial", "rotatable")
        U, a = classic.ccd(space.k, ccd_type, axial, n_center, frac)
        info.update({"ccd_type": ccd_type, "axial_distance": a})
        if frac is not None:
            info.update(_fraction_info(frac, space))
        _check_levels(U, space, kind)
    elif kind == "box-behnken":
        U = classic.box_behnken(space.k, n_center)
        _check_levels(U, space, kind)
    elif kind == "ofat":
        pts = _int(table, "points_per_sweep", 9, low=2)
        polar = table.get("polar")
        if polar is not None and not isinstance(polar, str):
            raise BadInput(f"design.polar = {polar!r}: expected a factor name")
        U, sweeps = classic.ofat(space, pts, polar)
        if not len(U):
            raise BadInput("design.kind = 'ofat': every sweep point violates the constraints")
        info["sweeps"] = int(sweeps.max())
    elif kind in ("lhs", "sobol", "halton"):
        n = runs_key(max(p + 5, 10))
        U = (
            spacefill.lhs(space, n, rng)
            if kind == "lhs"
            else spacefill.low_discrepancy(space, n, kind, rng)
        )
        U = np.vstack([U, np.repeat(_center(space)[None, :], n_center, axis=0)])
    else:  # optimal
        criterion = kind[0]
        n = runs_key(int(math.ceil(1.5 * p)))
        if n + n_center < p:
            raise BadInput(
                f"design.runs = {n}: fewer runs than the {p} model parameters "
                f"({', '.join(str(t) for t in terms)})"
            )
        starts = _int(table, "starts", _default_starts(n, space.k), low=1)
        fixed = np.repeat(_center(space)[None, :], n_center, axis=0)
        if n_center and not space.feasible(fixed[:1])[0]:
            raise BadInput("design.center_points: the centre of the region violates a constraint")
        if space.hard_to_change:
            htc = set(space.hard_to_change)
            whole_terms = [str(t) for t in terms if set(t.variables) <= htc]
            n_wp = _int(table, "whole_plots", min(n, max(len(whole_terms) + 1, -(-n // 4))), low=1)
            if n_wp > n:
                raise BadInput(f"design.whole_plots = {n_wp}: more whole plots than runs")
            if n_wp < len(whole_terms):
                raise BadInput(
                    f"design.whole_plots = {n_wp}: fewer whole plots than the "
                    f"{len(whole_terms)} whole-plot terms ({', '.join(whole_terms)})"
                )
            whole_plot = np.arange(n) * n_wp // n
        W = region(model, space, seed).moments if criterion == "i" else None
        res = coordinate_exchange(
            model,
            space,
            n,
            criterion,
            rng=rng,
            starts=starts,
            W=W,
            fixed=fixed,
            whole_plot=whole_plot,
        )
        U = np.vstack([res.U, fixed])
        if whole_plot is not None:
            # centre runs join the whole plot whose settings they share, else their own
            whole_plot = np.r_[whole_plot, np.full(n_center, whole_plot.max() + 1)]
        info.update({"criterion": criterion, "starts": res.starts})
    if kind in ("full-factorial", "ccd", "box-behnken", "ofat") and "runs" in table:
        if table["runs"] != len(U):
            raise BadInput(
                f"design.runs = {table['runs']!r}: this {kind} design has {len(U)} runs "
                "(its size follows from the factors, levels and centre points); drop runs"
            )
    if kind != "ofat" and len(U) * (replicates + 1) < p:
        raise BadInput(
            f"design: {len(U) * (replicates + 1)} runs are fewer than the {p} model parameters"
        )
    ordered = arrange(
        U,
        space,
        model,
        rng,
        replicates=replicates,
        blocks=blocks,
        randomize=randomize,
        travel=order == "travel",
        check_standard=check,
        whole_plot=whole_plot,
    )
    if check is not None and not space.feasible(ordered.U).all():
        raise BadInput(
            "design.check_standard: in some configuration the check standard violates a constraint"
        )
    info["order"] = ordered.info
    figs = figures_of_merit(model, space, ordered.U, power=power, seed=seed)
    figs["n_check_standard"] = int(ordered.check_standard.sum())
    if ordered.whole_plot is not None:
        # split plot: whole-plot terms (only hard-to-change factors, and the constant) are
        # tested against whole-plot error, which has n_whole_plots - p_whole degrees of freedom
        htc = set(space.hard_to_change)
        p_whole = sum(1 for t in terms if set(t.variables) <= htc)
        n_wp = int(ordered.whole_plot.max())
        figs["whole_plots"] = n_wp
        figs["df_whole_plot_error"] = n_wp - p_whole
    where = space.decode(np.asarray(figs["max_variance_at"])[None, :])[0]
    figs["max_variance_at"] = {n: float(x) for n, x in zip(space.names, where, strict=True)}
    if "resolution" in info:
        figs["resolution"] = info["resolution"]
    matrix = _matrix(space, ordered)
    return Design(matrix, space, list(terms), figs, kind, seed, spec, info)


def _default_starts(n: int, k: int) -> int:
    """Random restarts: more for small problems, fewer where each start is dear."""
    return int(np.clip(round(600 / max(n * k, 1)), 4, 20))


def _fraction(table: Mapping, space: FactorSpace) -> classic.Fraction:
    k = space.k
    gens_text = table.get("generators")
    if gens_text is not None:
        if isinstance(gens_text, str):
            gens_text = [gens_text]
        if not isinstance(gens_text, list) or not gens_text:
            raise BadInput("design.generators: expected a list such as ['D = ABC']")
        gens = classic.parse_generators(gens_text, space.names)
    else:
        if "fraction" in table:
            q = _int(table, "fraction", 1, low=1)
        elif "runs" in table:
            runs = _int(table, "runs", 0, low=2)
            q = k - int(round(math.log2(runs)))
            if 2 ** (k - q) != runs:
                raise BadInput(f"design.runs = {runs}: a two-level fraction has 2^m runs")
        else:
            raise BadInput("design: a fractional factorial needs generators, fraction or runs")
        if q >= k or q < 1:
            raise BadInput(f"design: a 2^({k}-{q}) fraction is not possible")
        gens = classic.best_generators(k, q)
    return classic.fractional_factorial(k, gens)


def _fraction_info(frac: classic.Fraction, space: FactorSpace) -> dict[str, Any]:
    names = space.names
    return {
        "resolution": frac.resolution,
        "generators": [f"{names[f]} = {'*'.join(names[b] for b in w)}" for f, w in frac.generators],
        "defining_relation": sorted(
            (classic.describe_word(w, names) for w in frac.words), key=lambda s: (s.count("*"), s)
        ),
    }


def _matrix(space: FactorSpace, ordered) -> pd.DataFrame:
    X = space.decode(ordered.U)
    cols: dict[str, Any] = {}
    for j, f in enumerate(space.factors):
        x = X[:, j]
        if f.is_discrete:  # exactly the given level values
            lv = np.array(f.levels)
            x = lv[np.abs(x[:, None] - lv[None, :]).argmin(axis=1)]
        else:
            x = np.round(x, 10)
        cols[f.name] = x
    n = len(X)
    keys = np.round(ordered.U, 9)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    # point ids numbered by first appearance in run order
    rank = {int(g): i + 1 for i, g in enumerate(np.argsort(first))}
    point = np.array([rank[int(g)] for g in inverse])
    replicate = np.zeros(n, dtype=int)
    seen: dict[int, int] = {}
    for i, pt in enumerate(point):
        replicate[i] = seen.get(int(pt), 0)
        seen[int(pt)] = replicate[i] + 1
    cols["run_order"] = np.arange(1, n + 1)
    cols["block"] = ordered.block.astype(int)
    cols["replicate"] = replicate
    cols["point"] = point
    cols["check_standard"] = ordered.check_standard.astype(int)
    if ordered.whole_plot is not None:
        cols["whole_plot"] = ordered.whole_plot.astype(int)
    return pd.DataFrame(cols)
