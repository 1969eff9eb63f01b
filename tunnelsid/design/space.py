"""The factor space of a test: factors, their ranges and levels, and constraints.

Every design is built in coded units ``u = (x - mid) / half`` with ``mid`` and ``half`` the
centre and half-width of each factor's range, so the region of interest is ``[-1, 1]^k`` cut
by the constraints. Constraints are linear inequalities written in the engineer's units::

    "alpha + 2*beta <= 40"             # an excluded corner
    "abs(beta) <= 10 if alpha >= 20"   # sideslip limited above alpha 20 deg (sting limit)

A constraint with ``if`` holds only where its condition holds, so the region may be a union of
convex pieces. Text is read by a small tokenizer, never by ``eval``.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import linprog
from scipy.stats import qmc

from ..errors import BadInput
from ..terms import format_number

_TOL = 1e-9


@dataclass(frozen=True)
class Factor:
    """One test factor.

    ``levels`` (natural units, sorted) restricts the factor to discrete settings; ``None`` means
    continuous over ``[low, high]``. ``limits`` are the rig's hard limits where a design may go
    beyond the range of interest (circumscribed CCD axial points); by default the range.
    """

    name: str
    low: float
    high: float
    units: str = ""
    levels: tuple[float, ...] | None = None
    hard_to_change: bool = False
    limits: tuple[float, float] | None = None
    baseline: float | None = None
    travel_cost: float = 1.0

    @property
    def mid(self) -> float:
        return 0.5 * (self.low + self.high)

    @property
    def half(self) -> float:
        return 0.5 * (self.high - self.low)

    @property
    def is_discrete(self) -> bool:
        return self.levels is not None

    def code(self, x: Any) -> np.ndarray:
        """Coded value u = (x - mid) / half."""
        return (np.asarray(x, dtype=float) - self.mid) / self.half

    def decode(self, u: Any) -> np.ndarray:
        """Natural value x = mid + half * u."""
        return self.mid + self.half * np.asarray(u, dtype=float)

    @property
    def coded_levels(self) -> np.ndarray | None:
        return None if self.levels is None else self.code(np.array(self.levels))

    @property
    def coded_limits(self) -> tuple[float, float]:
        lo, hi = self.limits if self.limits is not None else (self.low, self.high)
        return float(self.code(lo)), float(self.code(hi))

    def snap(self, u: np.ndarray) -> np.ndarray:
        """Coded values moved to the nearest level (continuous factors: clipped to [-1, 1])."""
        u = np.asarray(u, dtype=float)
        if self.levels is None:
            return np.clip(u, -1.0, 1.0)
        lv = self.coded_levels
        return lv[np.abs(u[..., None] - lv).argmin(axis=-1)]

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "name": self.name,
            "units": self.units,
            "range": [self.low, self.high],
            "levels": None if self.levels is None else list(self.levels),
            "hard_to_change": self.hard_to_change,
        }
        if self.limits is not None:
            out["limits"] = list(self.limits)
        return out


@dataclass(frozen=True)
class HalfSpace:
    """``a . x <= b`` in the coordinates it was built in (natural or coded)."""

    a: tuple[float, ...]
    b: float
    strict: bool = False


@dataclass(frozen=True)
class Constraint:
    """``body`` (all half-spaces) must hold wherever ``condition`` (all half-spaces) holds.

    Half-spaces are stored in coded units of the factor space they were parsed against.
    """

    text: str
    body: tuple[HalfSpace, ...]
    condition: tuple[HalfSpace, ...] = ()

    @property
    def is_conditional(self) -> bool:
        return bool(self.condition)

    def satisfied(self, U: np.ndarray) -> np.ndarray:
        """Boolean per row of coded points ``U`` (n, k)."""
        U = np.atleast_2d(U)
        body = np.ones(len(U), dtype=bool)
        for h in self.body:
            body &= U @ np.asarray(h.a) <= h.b + _TOL
        if not self.condition:
            return body
        cond = np.ones(len(U), dtype=bool)
        for h in self.condition:
            lhs = U @ np.asarray(h.a)
            cond &= (lhs < h.b - _TOL) if h.strict else (lhs <= h.b + _TOL)
        return body | ~cond


@dataclass
class FactorSpace:
    """Factors plus constraints: the region a test matrix lives in."""

    factors: list[Factor]
    constraints: list[Constraint] = field(default_factory=list)

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.factors]

    @property
    def k(self) -> int:
        return len(self.factors)

    @property
    def units(self) -> dict[str, str]:
        return {f.name: f.units for f in self.factors}

    @property
    def ranges(self) -> dict[str, list[float]]:
        return {f.name: [f.low, f.high] for f in self.factors}

    @property
    def levels(self) -> dict[str, list[float] | None]:
        return {f.name: None if f.levels is None else list(f.levels) for f in self.factors}

    @property
    def hard_to_change(self) -> list[str]:
        return [f.name for f in self.factors if f.hard_to_change]

    @property
    def discrete(self) -> list[bool]:
        return [f.is_discrete for f in self.factors]

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise BadInput(f"{name!r} is not a factor (factors: {', '.join(self.names)})") from None

    def code(self, X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, dtype=float))
        return np.column_stack([f.code(X[:, j]) for j, f in enumerate(self.factors)])

    def decode(self, U: np.ndarray) -> np.ndarray:
        U = np.atleast_2d(np.asarray(U, dtype=float))
        return np.column_stack([f.decode(U[:, j]) for j, f in enumerate(self.factors)])

    def feasible(self, U: np.ndarray) -> np.ndarray:
        """Rows of coded ``U`` inside every constraint (the box is not checked here)."""
        U = np.atleast_2d(U)
        ok = np.ones(len(U), dtype=bool)
        for c in self.constraints:
            ok &= c.satisfied(U)
        return ok

    def in_box(self, U: np.ndarray, limits: bool = False) -> np.ndarray:
        U = np.atleast_2d(U)
        ok = np.ones(len(U), dtype=bool)
        for j, f in enumerate(self.factors):
            lo, hi = f.coded_limits if limits else (-1.0, 1.0)
            ok &= (U[:, j] >= lo - 1e-9) & (U[:, j] <= hi + 1e-9)
        return ok

    def to_json(self) -> dict[str, Any]:
        return {
            "factors": [f.to_json() for f in self.factors],
            "constraints": [c.text for c in self.constraints],
        }

    # -- sampling the region -----------------------------------------------------------
    def sample(self, n: int, rng: np.random.Generator, *, quasi: bool = True) -> np.ndarray:
        """``n`` feasible coded points spread over the region (Sobol, or uniform random).

        Discrete factors take their levels; rejection keeps the points inside constraints.
        Raises BadInput when the region is (numerically) empty.
        """
        out: list[np.ndarray] = []
        have = 0
        for _ in range(12):
            m = max(64, 2 * (n - have))
            if quasi:
                raw = qmc.Sobol(self.k, scramble=True, seed=rng).random(_pow2(m))
            else:
                raw = rng.random((m, self.k))
            U = self.from_unit(raw)
            U = U[self.feasible(U)]
            out.append(U)
            have += len(U)
            if have >= n:
                break
        U = np.concatenate(out)[:n] if out else np.empty((0, self.k))
        if len(U) < n:
            raise BadInput(
                f"constraints: only {len(U)} of the {n} points asked for fall inside the region; "
                "it is empty or too thin"
            )
        return U

    def from_unit(self, raw: np.ndarray) -> np.ndarray:
        """Map points of the unit cube [0,1)^k onto the coded box, levels for discrete factors."""
        U = 2.0 * raw - 1.0
        for j, f in enumerate(self.factors):
            if f.is_discrete:
                lv = f.coded_levels
                idx = np.minimum((raw[:, j] * len(lv)).astype(int), len(lv) - 1)
                U[:, j] = lv[idx]
        return U

    def grid(self, per_factor: Sequence[np.ndarray]) -> np.ndarray:
        """The feasible points of the product grid of ``per_factor`` coded values."""
        U = np.array(list(itertools.product(*per_factor)), dtype=float).reshape(-1, self.k)
        return U[self.feasible(U)]

    def vertices(self) -> np.ndarray:
        """Vertices of the box cut by the unconditional linear constraints (coded units).

        Enumerates intersections of k of the bounding hyperplanes; discrete factors are left
        out (their coordinates are set to the nearest level afterwards and re-checked).
        """
        cont = [j for j, f in enumerate(self.factors) if not f.is_discrete]
        k = len(cont)
        planes: list[tuple[np.ndarray, float]] = []
        for i in range(k):
            e = np.zeros(k)
            e[i] = 1.0
            planes += [(e, 1.0), (-e, 1.0)]
        for c in self.constraints:
            if c.is_conditional:
                continue
            for h in c.body:
                a = np.asarray(h.a)
                if np.any(a[[j for j in range(self.k) if j not in cont]] != 0):
                    continue
                planes.append((a[cont], h.b))
        if k == 0 or len(planes) > 40:
            return np.empty((0, self.k))
        A = np.array([p[0] for p in planes])
        b = np.array([p[1] for p in planes])
        pts = []
        for combo in itertools.combinations(range(len(planes)), k):
            sub = A[list(combo)]
            if abs(np.linalg.det(sub)) < 1e-10:
                continue
            x = np.linalg.solve(sub, b[list(combo)])
            if np.all(A @ x <= b + 1e-9):
                pts.append(x)
        if not pts:
            return np.empty((0, self.k))
        V = np.zeros((len(pts), self.k))
        V[:, cont] = np.array(pts)
        for j, f in enumerate(self.factors):
            if f.is_discrete:
                V[:, j] = f.snap(np.zeros(len(V)))
        V = np.unique(np.round(V, 12), axis=0)
        return V[self.feasible(V)]

    def check_feasible(self) -> None:
        """Raise BadInput naming the constraints when no point of the region satisfies them."""
        if not self.constraints:
            return
        if any(f.is_discrete for f in self.factors):
            per = [
                f.coded_levels if f.is_discrete else np.linspace(-1, 1, 21) for f in self.factors
            ]
            size = int(np.prod([len(p) for p in per], dtype=float))
            if size <= 200_000 and len(self.grid(per)):
                return
        elif _lp_feasible(self):
            return
        texts = "; ".join(c.text for c in self.constraints)
        raise BadInput(f"constraints: no setting of the factors satisfies them all ({texts})")

    def interval(self, u: np.ndarray, j: int) -> tuple[float, float]:
        """Feasible coded interval for factor ``j`` at the point ``u`` with the others fixed.

        Only unconditional half-spaces narrow the interval; conditional ones are checked by
        :meth:`feasible` on the candidate values.
        """
        lo, hi = -1.0, 1.0
        if not self.constraints:
            return lo, hi
        for c in self.constraints:
            if c.is_conditional:
                continue
            for h in c.body:
                a = np.asarray(h.a)
                if a[j] == 0:
                    continue
                rest = h.b - (a @ u - a[j] * u[j])
                bound = rest / a[j]
                if a[j] > 0:
                    hi = min(hi, bound)
                else:
                    lo = max(lo, bound)
        return lo, hi


def _pow2(m: int) -> int:
    return 1 << int(np.ceil(np.log2(max(m, 2))))


def _lp_feasible(space: FactorSpace) -> bool:
    """Exact feasibility of a continuous region: one LP per choice of branch of each ``if``."""
    k = space.k
    base: list[HalfSpace] = []
    branches: list[list[list[HalfSpace]]] = []
    for c in space.constraints:
        if not c.is_conditional:
            base += list(c.body)
            continue
        options = [list(c.body)]
        for h in c.condition:  # condition false: the complement of one of its half-spaces
            options.append([HalfSpace(tuple(-np.asarray(h.a)), -h.b)])
        branches.append(options)
    if len(branches) > 10:
        return len(space.sample(1, np.random.default_rng(0))) > 0
    for choice in itertools.product(*branches) if branches else [()]:
        hs = base + [h for group in choice for h in group]
        if not hs:
            return True
        A = np.array([h.a for h in hs], dtype=float)
        b = np.array([h.b for h in hs], dtype=float)
        res = linprog(np.zeros(k), A_ub=A, b_ub=b, bounds=[(-1, 1)] * k, method="highs")
        if res.status == 0:
            return True
    return False


# -- constraint text ---------------------------------------------------------------------
_TOKEN_RE = re.compile(
    r"\s*(?:(?P<num>(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)|(?P<op><=|>=|<|>|==|\+|-|\*|/|\(|\))"
    r"|(?P<name>[A-Za-z_][A-Za-z0-9_]*))"
)


def _tokens(text: str, where: str) -> list[tuple[str, str]]:
    pos, out = 0, []
    text = text.rstrip()
    while pos < len(text):
        m = _TOKEN_RE.match(text, pos)
        if not m or m.end() == pos:
            raise BadInput(f"{where}: cannot read {text[pos:]!r} in {text!r}")
        kind = m.lastgroup or ""
        out.append((kind, m.group(kind)))
        pos = m.end()
    return out


class _Linear:
    """A linear form sum c_i x_i + c0 over factor names (natural units)."""

    def __init__(self, coefs: dict[str, float] | None = None, const: float = 0.0):
        self.coefs = dict(coefs or {})
        self.const = const

    def __add__(self, o: _Linear) -> _Linear:
        c = dict(self.coefs)
        for k, v in o.coefs.items():
            c[k] = c.get(k, 0.0) + v
        return _Linear(c, self.const + o.const)

    def scale(self, s: float) -> _Linear:
        return _Linear({k: s * v for k, v in self.coefs.items()}, s * self.const)


class _Parser:
    def __init__(self, toks: list[tuple[str, str]], names: Sequence[str], where: str, text: str):
        self.toks, self.i, self.names, self.where, self.text = toks, 0, names, where, text

    def peek(self) -> tuple[str, str] | None:
        return self.toks[self.i] if self.i < len(self.toks) else None

    def take(self) -> tuple[str, str]:
        t = self.peek()
        if t is None:
            self.fail("unexpected end")
        self.i += 1
        return t  # type: ignore[return-value]

    def fail(self, why: str):
        raise BadInput(f"{self.where}: {why} in {self.text!r}")

    def expr(self) -> tuple[_Linear, bool]:
        """Sum of terms; returns (form, contains_abs)."""
        sign = 1.0
        t = self.peek()
        if t and t[1] in "+-" and t[0] == "op":
            self.take()
            sign = -1.0 if t[1] == "-" else 1.0
        form, has_abs = self.term()
        form = form.scale(sign)
        while (t := self.peek()) and t[0] == "op" and t[1] in ("+", "-"):
            self.take()
            nxt, a = self.term()
            has_abs |= a
            form = form + nxt.scale(-1.0 if t[1] == "-" else 1.0)
        return form, has_abs

    def term(self) -> tuple[_Linear, bool]:
        form, has_abs = self.atom()
        while (t := self.peek()) and t[0] == "op" and t[1] in ("*", "/"):
            self.take()
            rhs, a = self.atom()
            if t[1] == "/":
                if rhs.coefs:
                    self.fail("division by a factor is not linear")
                if rhs.const == 0:
                    self.fail("division by zero")
                form = form.scale(1.0 / rhs.const)
            elif not rhs.coefs:
                form = form.scale(rhs.const)
            elif not form.coefs:
                form = rhs.scale(form.const)
            else:
                self.fail("a product of factors is not linear")
            has_abs |= a
        return form, has_abs

    def atom(self) -> tuple[_Linear, bool]:
        kind, val = self.take()
        if kind == "num":
            return _Linear({}, float(val)), False
        if kind == "name":
            if val == "abs":
                self.fail("abs(...) may only be the whole left side of '<='")
            if val not in self.names:
                self.fail(f"{val!r} is not a factor (factors: {', '.join(self.names)})")
            return _Linear({val: 1.0}), False
        if val == "(":
            form, a = self.expr()
            if self.take()[1] != ")":
                self.fail("expected ')'")
            return form, a
        if val == "-":
            form, a = self.atom()
            return form.scale(-1.0), a
        self.fail(f"unexpected {val!r}")
        raise AssertionError  # unreachable


def _halfspaces(text: str, names: Sequence[str], where: str) -> list[tuple[_Linear, bool]]:
    """Parse ``lhs OP rhs`` (with ``abs(lin) <= rhs`` allowed) into forms ``f <= 0``."""
    toks = _tokens(text, where)
    if not toks:
        raise BadInput(f"{where}: empty constraint")
    ops = [i for i, t in enumerate(toks) if t[0] == "op" and t[1] in ("<=", ">=", "<", ">", "==")]
    if len(ops) != 1:
        raise BadInput(f"{where}: expected one comparison (<=, >=, <, >) in {text!r}")
    i = ops[0]
    op = toks[i][1]
    if op == "==":
        raise BadInput(f"{where}: equality constraints remove a dimension; fix the factor instead")
    left, right = toks[:i], toks[i + 1 :]
    if not left or not right:
        raise BadInput(f"{where}: a side of the comparison is empty in {text!r}")
    strict = op in ("<", ">")
    if op in (">=", ">"):
        left, right = right, left
    # abs(...) as the whole left side: |L| <= R  <=>  L - R <= 0 and -L - R <= 0
    if left[0] == ("name", "abs"):
        if len(left) < 4 or left[1][1] != "(" or left[-1][1] != ")":
            raise BadInput(f"{where}: write abs(...) around the whole side in {text!r}")
        inner = _Parser(left[2:-1], names, where, text)
        lin, _ = inner.expr()
        if inner.peek() is not None:
            raise BadInput(f"{where}: cannot read {text!r}")
        rhs = _side(right, names, where, text)
        return [(lin + rhs.scale(-1.0), strict), (lin.scale(-1.0) + rhs.scale(-1.0), strict)]
    if any(t == ("name", "abs") for t in right):
        raise BadInput(f"{where}: abs(...) >= c is not a convex region; split it with 'if'")
    lhs = _side(left, names, where, text)
    rhs = _side(right, names, where, text)
    return [(lhs + rhs.scale(-1.0), strict)]


def _side(toks: list[tuple[str, str]], names: Sequence[str], where: str, text: str) -> _Linear:
    p = _Parser(toks, names, where, text)
    form, has_abs = p.expr()
    if has_abs:
        raise BadInput(f"{where}: abs(...) may only be the whole left side of '<='")
    if p.peek() is not None:
        raise BadInput(f"{where}: cannot read {text!r}")
    return form


def parse_constraint(text: str, factors: Sequence[Factor], where: str = "constraint") -> Constraint:
    """Parse one constraint in natural units into coded half-spaces."""
    if not isinstance(text, str) or not text.strip():
        raise BadInput(f"{where}: expected text such as 'alpha + beta <= 25', got {text!r}")
    names = [f.name for f in factors]
    body_text, _, cond_text = text.partition(" if ")
    body = [_code(form, factors, strict=False) for form, _ in _halfspaces(body_text, names, where)]
    cond: list[HalfSpace] = []
    if cond_text.strip():
        for part in re.split(r"\s+and\s+", cond_text.strip()):
            cond += [_code(f, factors, strict=s) for f, s in _halfspaces(part, names, where)]
    for h in body:
        if not any(h.a):
            if h.b < -_TOL:
                raise BadInput(f"{where}: {text!r} can never hold")
    return Constraint(text.strip(), tuple(body), tuple(cond))


def _code(form: _Linear, factors: Sequence[Factor], strict: bool) -> HalfSpace:
    """sum c_i x_i + c0 <= 0 with x_i = mid_i + half_i u_i  ->  a . u <= b."""
    a = np.array([form.coefs.get(f.name, 0.0) * f.half for f in factors])
    b = -form.const - sum(form.coefs.get(f.name, 0.0) * f.mid for f in factors)
    scale = float(np.max(np.abs(a))) if np.any(a) else 1.0
    return HalfSpace(tuple(float(v) for v in a / scale), float(b / scale), strict)


# -- factors from the spec -----------------------------------------------------------------
#: Most levels a factor may have (a longer list or count is refused before it is built).
MAX_LEVELS = 101
_FACTOR_KEYS = {"range", "units", "levels", "hard_to_change", "limits", "baseline", "travel_cost"}


def factor_from_spec(name: str, table: Any, where: str = "factors") -> Factor:
    """Validate one ``[factors.NAME]`` table into a Factor."""
    w = f"{where}.{name}"
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
        raise BadInput(f"{w}: a factor name must be a plain identifier")
    if not isinstance(table, Mapping):
        raise BadInput(f"{w}: expected a table with range = [low, high]")
    unknown = set(table) - _FACTOR_KEYS
    if unknown:
        raise BadInput(
            f"{w}: unknown key {sorted(unknown)[0]!r} (known: {', '.join(sorted(_FACTOR_KEYS))})"
        )
    levels_spec = table.get("levels")
    rng = table.get("range")
    explicit_levels: list[float] | None = None
    if isinstance(levels_spec, Sequence) and not isinstance(levels_spec, str):
        explicit_levels = [_number(v, f"{w}.levels") for v in levels_spec]
        if len(explicit_levels) < 2 or len(set(explicit_levels)) != len(explicit_levels):
            raise BadInput(f"{w}.levels = {levels_spec!r}: give at least two distinct levels")
    if rng is None:
        if explicit_levels is None:
            raise BadInput(f"{w}: missing range = [low, high]")
        rng = [min(explicit_levels), max(explicit_levels)]
    if not isinstance(rng, Sequence) or isinstance(rng, str) or len(rng) != 2:
        raise BadInput(f"{w}.range = {rng!r}: expected [low, high]")
    low, high = (_number(v, f"{w}.range") for v in rng)
    if not low < high:
        raise BadInput(
            f"{w}.range = [{format_number(low)}, {format_number(high)}]: empty range "
            "(low must be below high)"
        )
    levels: tuple[float, ...] | None = None
    if explicit_levels is not None:
        bad = [v for v in explicit_levels if v < low - 1e-12 or v > high + 1e-12]
        if bad:
            raise BadInput(f"{w}.levels: {format_number(bad[0])} is outside the range")
        levels = tuple(sorted(explicit_levels))
    elif levels_spec is not None:
        if isinstance(levels_spec, bool) or not isinstance(levels_spec, int) or levels_spec < 2:
            raise BadInput(f"{w}.levels = {levels_spec!r}: expected an integer >= 2 or a list")
        if levels_spec > MAX_LEVELS:
            raise BadInput(f"{w}.levels = {levels_spec}: must be <= {MAX_LEVELS}")
        levels = tuple(float(v) for v in np.linspace(low, high, levels_spec))
    htc = table.get("hard_to_change", False)
    if not isinstance(htc, bool):
        raise BadInput(f"{w}.hard_to_change = {htc!r}: expected true or false")
    limits = None
    if "limits" in table:
        lim = table["limits"]
        if not isinstance(lim, Sequence) or isinstance(lim, str) or len(lim) != 2:
            raise BadInput(f"{w}.limits = {lim!r}: expected [low, high]")
        limits = (_number(lim[0], f"{w}.limits"), _number(lim[1], f"{w}.limits"))
        if not (limits[0] <= low and limits[1] >= high):
            raise BadInput(f"{w}.limits = {list(lim)!r}: must contain the range")
    baseline = None
    if "baseline" in table:
        baseline = _number(table["baseline"], f"{w}.baseline")
        if not low <= baseline <= high:
            raise BadInput(f"{w}.baseline = {format_number(baseline)} is outside the range")
    cost = _number(table.get("travel_cost", 1.0), f"{w}.travel_cost")
    if cost < 0:
        raise BadInput(f"{w}.travel_cost = {format_number(cost)}: must be >= 0")
    units = table.get("units", "")
    if not isinstance(units, str):
        raise BadInput(f"{w}.units = {units!r}: expected text")
    return Factor(name, low, high, units, levels, htc, limits, baseline, cost)


def _number(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise BadInput(f"{where}: {v!r} is not a finite number")
    return float(v)


def space_from_spec(factors: Any, constraints: Any = None) -> FactorSpace:
    """Build and validate the factor space from the spec's ``factors`` and ``constraints``."""
    if not isinstance(factors, Mapping) or not factors:
        raise BadInput("factors: the spec needs at least one [factors.NAME] table")
    fs = [factor_from_spec(str(n), t) for n, t in factors.items()]
    cons: list[Constraint] = []
    if constraints is not None:
        if isinstance(constraints, str):
            constraints = [constraints]
        if not isinstance(constraints, Sequence):
            raise BadInput(
                "constraints: expected a list of inequalities such as 'alpha + beta <= 25'"
            )
        cons = [parse_constraint(c, fs, f"constraints[{i}]") for i, c in enumerate(constraints)]
    space = FactorSpace(fs, cons)
    space.check_feasible()
    return space
