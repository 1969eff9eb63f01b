"""Model terms: parsing, printing and evaluation (CONVENTIONS, "Model terms").

A term is a product of factors, each a variable to a positive integer power or a spline
hinge ``max(x-c,0)^k`` / ``max(c-x,0)^k``. ``1`` is the constant. Text is parsed by a small
tokenizer, never by ``eval``.

    >>> t = parse_term("alpha^2*de")
    >>> str(t), t.variables
    ('alpha^2*de', ('alpha', 'de'))
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import BadInput

_NAME = r"[A-Za-z_][A-Za-z0-9_]*"
_UNSIGNED = r"(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"
_NUMBER = r"[+-]?" + _UNSIGNED
_NAME_RE = re.compile(rf"^{_NAME}$")
_POWER_RE = re.compile(rf"^({_NAME})(?:\^(\d+))?$")
_HINGE_UP_RE = re.compile(rf"^max\(\s*({_NAME})\s*([+-])\s*({_UNSIGNED})\s*,\s*0\s*\)(?:\^(\d+))?$")
_HINGE_DOWN_RE = re.compile(rf"^max\(\s*({_NUMBER})\s*-\s*({_NAME})\s*,\s*0\s*\)(?:\^(\d+))?$")


def is_name(text: Any) -> bool:
    """True for a variable name a term can hold: a letter or _, then letters, digits, _."""
    return isinstance(text, str) and _NAME_RE.match(text) is not None


def format_number(x: float) -> str:
    """Shortest text that reads back as the same float: 12.0 -> '12', 0.5 -> '0.5'."""
    x = float(x)
    if x == int(x) and abs(x) < 1e15:
        return str(int(x))
    return f"{x:.10g}"


def hinge(x: Any, knot: float | None, direction: int = 1) -> Any:
    """The one spline rule: ``x`` itself without a knot, else max(x - knot, 0) (direction
    +1) or max(knot - x, 0) (direction -1); arrays or scalars."""
    if knot is None:
        return x
    return np.maximum(x - knot, 0.0) if direction > 0 else np.maximum(knot - x, 0.0)


@dataclass(frozen=True)
class Factor:
    """One factor of a term: ``var^power`` or, with ``knot`` set, a hinge.

    direction +1: max(var - knot, 0)^power; direction -1: max(knot - var, 0)^power.
    """

    var: str
    power: int = 1
    knot: float | None = None
    direction: int = 1

    def __post_init__(self) -> None:
        # Knots are kept to 10 significant digits so that a knot found by a scan
        # (3.8000000000000003) prints short and reads back as the same term.
        if self.knot is not None:
            object.__setattr__(self, "knot", float(f"{float(self.knot):.10g}"))

    @property
    def is_hinge(self) -> bool:
        return self.knot is not None

    def base_key(self) -> tuple:
        return (self.var, self.knot, self.direction if self.knot is not None else 0)

    def __str__(self) -> str:
        if self.knot is None:
            base = self.var
        elif self.direction > 0:
            k = format_number(self.knot)
            base = f"max({self.var}-{k},0)" if self.knot >= 0 else f"max({self.var}+{k[1:]},0)"
        else:
            base = f"max({format_number(self.knot)}-{self.var},0)"
        return base if self.power == 1 else f"{base}^{self.power}"

    def evaluate(self, x: np.ndarray) -> np.ndarray:
        base = hinge(x, self.knot, self.direction)
        return base if self.power == 1 else base**self.power


@dataclass(frozen=True, eq=False)
class Term:
    """A product of factors; the empty product is the constant ``1``.

    Equality and hashing ignore the order the factors were written in.
    """

    factors: tuple[Factor, ...] = ()

    @property
    def key(self) -> tuple:
        return tuple(sorted((f.base_key() + (f.power,) for f in self.factors), key=repr))

    def __eq__(self, other: object) -> bool:
        if isinstance(other, str):
            other = parse_term(other)
        return isinstance(other, Term) and self.key == other.key

    def __hash__(self) -> int:
        return hash(self.key)

    def __str__(self) -> str:
        return "*".join(str(f) for f in self.factors) if self.factors else "1"

    def __repr__(self) -> str:
        return f"Term({str(self)!r})"

    @property
    def is_constant(self) -> bool:
        return not self.factors

    @property
    def variables(self) -> tuple[str, ...]:
        """Variables the term involves, in the order written, without repeats."""
        return tuple(dict.fromkeys(f.var for f in self.factors))

    @property
    def degree(self) -> int:
        """Total polynomial order (hinges count their power)."""
        return sum(f.power for f in self.factors)

    def power_of(self, var: str) -> int:
        """Power of the plain (non-hinge) factor ``var`` in this term, 0 if absent."""
        return sum(f.power for f in self.factors if f.var == var and f.knot is None)

    def __mul__(self, other: Term) -> Term:
        return _merge(self.factors + other.factors)

    def evaluate(self, data: Any, n: int | None = None) -> np.ndarray:
        """Values of the term at every row of ``data`` (DataFrame, Dataset or mapping)."""
        if not self.factors and n is None:
            n = _length(data)
        return CompiledTerms((self,)).evaluate(data, n)[:, 0]


def _merge(factors: Iterable[Factor]) -> Term:
    merged: dict[tuple, int] = {}
    first: dict[tuple, Factor] = {}
    for f in factors:
        k = f.base_key()
        merged[k] = merged.get(k, 0) + f.power
        first.setdefault(k, f)
    return Term(
        tuple(Factor(first[k].var, p, first[k].knot, first[k].direction) for k, p in merged.items())
    )


def _split_top(text: str, sep: str) -> list[str]:
    """Split on ``sep`` outside parentheses."""
    parts, depth, cur = [], 0, []
    for ch in text:
        if ch == "(":
            depth += 1
        elif ch == ")":
            depth -= 1
            if depth < 0:
                raise BadInput(f"term {text!r}: unbalanced ')'")
        if ch == sep and depth == 0:
            parts.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    if depth != 0:
        raise BadInput(f"term {text!r}: unbalanced '('")
    parts.append("".join(cur))
    return parts


def _parse_factor(text: str, whole: str) -> Factor | None:
    s = text.strip()
    if s == "1":
        return None
    m = _POWER_RE.match(s)
    if m:
        power = int(m.group(2) or 1)
        if power < 1:
            raise BadInput(f"term {whole!r}: powers must be positive integers")
        return Factor(m.group(1), power)
    m = _HINGE_UP_RE.match(s)
    if m:
        knot = float(m.group(3)) * (1 if m.group(2) == "-" else -1)
        return Factor(m.group(1), int(m.group(4) or 1), knot, +1)
    m = _HINGE_DOWN_RE.match(s)
    if m:
        return Factor(m.group(2), int(m.group(3) or 1), float(m.group(1)), -1)
    raise BadInput(
        f"term {whole!r}: cannot read {s!r} (expected a name, name^k or max(name-c,0)^k)"
    )


def parse_term(text: str | Term) -> Term:
    """Parse one term such as ``alpha^2*de`` or ``sweep*max(alpha-10,0)^2``."""
    if isinstance(text, Term):
        return text
    if not isinstance(text, str) or not text.strip():
        raise BadInput(f"term {text!r}: empty")
    factors = [f for f in (_parse_factor(p, text) for p in _split_top(text, "*")) if f]
    return _merge(factors)


def parse_terms(text: str | Sequence[str | Term]) -> list[Term]:
    """Parse a comma-separated list (commas inside parentheses do not split) or a sequence."""
    items = _split_top(text, ",") if isinstance(text, str) else list(text)
    terms: list[Term] = []
    for item in items:
        if isinstance(item, str) and not item.strip():
            raise BadInput(f"terms {text!r}: empty item in the list")
        t = parse_term(item)
        if t in terms:
            raise BadInput(f"terms: {str(t)!r} is given twice")
        terms.append(t)
    return terms


#: Limits of a candidate polynomial space, checked before it is built: total order (a
#: power above this overflows or is numerically meaningless in any tunnel variable) and the
#: number of candidate terms, C(k + order, order) for k factors.
MAX_ORDER = 10
MAX_CANDIDATES = 2000


def _space_size(
    factors: Sequence[str], order: int, caps: Mapping[str, int], interactions: bool
) -> int:
    """Number of monomials of total order <= ``order`` with each factor's power capped
    (a product of truncated polynomials 1 + x + ... + x^cap, counted without building it)."""
    if not interactions:
        return 1 + sum(min(caps.get(f, order), order) for f in factors)
    counts = [1] + [0] * order  # counts[d]: monomials of total degree d so far
    for f in factors:
        cap = min(max(int(caps.get(f, order)), 0), order)
        counts = [sum(counts[d - p] for p in range(min(cap, d) + 1)) for d in range(order + 1)]
    return sum(counts)


def polynomial_terms(
    factors: Sequence[str],
    max_order: int,
    per_factor: Mapping[str, int] | None = None,
    *,
    interactions: bool = True,
) -> list[Term]:
    """All monomials in ``factors`` with total order <= ``max_order``.

    ``per_factor`` caps each factor's own power. Ordered by total order, then by factor order.
    Includes the constant ``1`` first. ``interactions=False`` keeps single-factor powers only.
    ``max_order`` above :data:`MAX_ORDER`, or a space of more than :data:`MAX_CANDIDATES`
    terms, is a BadInput raised before anything is built.
    """
    if isinstance(max_order, bool) or not isinstance(max_order, (int, np.integer)):
        raise BadInput(f"max_order {max_order!r}: expected an integer")
    if not 0 <= max_order <= MAX_ORDER:
        raise BadInput(f"max_order {max_order}: must be between 0 and {MAX_ORDER}")
    per_factor = dict(per_factor or {})
    k = len(factors)
    size = _space_size(factors, int(max_order), per_factor, interactions)
    if size > MAX_CANDIDATES:
        raise BadInput(
            f"max_order {max_order} over {k} factors: {size} candidate terms, more than the"
            f" limit of {MAX_CANDIDATES}; lower the order or cap factors with per_factor"
        )
    out: list[Term] = []
    for degree in range(max_order + 1):
        for combo in itertools.combinations_with_replacement(range(k), degree):
            powers = [combo.count(i) for i in range(k)]
            if any(p > per_factor.get(f, max_order) for f, p in zip(factors, powers, strict=True)):
                continue
            if not interactions and sum(p > 0 for p in powers) > 1:
                continue
            out.append(Term(tuple(Factor(f, p) for f, p in zip(factors, powers, strict=True) if p)))
    # combinations_with_replacement gives a->b order per degree; sort for a stable, readable order
    return sorted(out, key=lambda t: (t.degree, [-t.power_of(f) for f in factors]))


def model_terms(factors: Sequence[str], model: str | Sequence[str]) -> list[Term]:
    """Terms of a named model (linear | interaction | quadratic | cubic) or an explicit list."""
    if not isinstance(model, str) or model not in ("linear", "interaction", "quadratic", "cubic"):
        if isinstance(model, str):
            if "," in model or model.strip() in {"1"} or "*" in model or "^" in model:
                return parse_terms(model)
            raise BadInput(
                f"model {model!r}: expected linear, interaction, quadratic, cubic or a term list"
            )
        return parse_terms(model)
    if model == "linear":
        return polynomial_terms(factors, 1)
    if model == "interaction":
        return [t for t in polynomial_terms(factors, 2) if all(f.power == 1 for f in t.factors)]
    if model == "quadratic":
        return polynomial_terms(factors, 2)
    return polynomial_terms(factors, 3)


def design_matrix(terms: Sequence[Term], data: Any) -> np.ndarray:
    """The regressor matrix X[i, j] = term_j at row i, shape (n_rows, n_terms)."""
    return CompiledTerms(terms).evaluate(data, _length(data))


def term_variables(terms: Iterable[Term]) -> list[str]:
    """The variables a set of terms involves, in first-seen order."""
    return list(dict.fromkeys(v for t in terms for v in t.variables))


def column_getter(data: Any):
    """A function name -> float array for a DataFrame, Dataset or mapping of arrays."""

    def get(name: str) -> np.ndarray:
        try:
            col = data[name]
        except KeyError:
            raise BadInput(f"data has no column {name!r} (a model term needs it)") from None
        values = getattr(col, "values", col)
        return np.asarray(values, dtype=float).ravel()

    return get


def _length(data: Any) -> int:
    if hasattr(data, "sizes") and "point" in getattr(data, "sizes", {}):
        return int(data.sizes["point"])
    if hasattr(data, "__len__") and hasattr(data, "columns"):
        return len(data)
    if isinstance(data, Mapping):
        for v in data.values():
            return int(np.asarray(v).size)
        return 0
    if hasattr(data, "data_vars"):
        for v in data.data_vars.values():
            return int(v.size)
    return len(data)


class CompiledTerms:
    """Terms compiled once for fast repeated evaluation: the one term evaluator.

    Every term is a product of powers of *bases*: a variable or a hinge of one (the spline
    rule of :func:`hinge`), X[:, j] = prod_b base_b^E[j, b]. The powers of each base are
    built once per call by repeated multiplication and shared by all terms. ``coded``
    maps a variable to (centre, half range): a hinge's knot is coded u_c = (c - centre) /
    half and the data are read in coded units u = (x - centre) / half (``data_coded``: the
    data are coded already), as designs and the MOF candidates use them. A few rows
    (design exchanges) take one vectorised product per base; many rows (fits, grids) one
    in-place product per term.
    """

    def __init__(
        self,
        terms: Sequence[Term],
        coded: Mapping[str, tuple[float, float]] | None = None,
        *,
        data_coded: bool = False,
    ) -> None:
        self.terms = tuple(terms)
        self.coded = dict(coded or {})
        self.data_coded = bool(data_coded)
        index: dict[tuple, int] = {}
        bases: list[tuple[str, float | None, int]] = []
        rows: list[dict[int, int]] = []
        for t in self.terms:
            row: dict[int, int] = {}
            for f in t.factors:
                knot = f.knot
                if knot is not None and f.var in self.coded:
                    c, h = self.coded[f.var]
                    knot = (knot - c) / h
                key = (f.var, knot, f.direction if knot is not None else 0)
                if key not in index:
                    index[key] = len(bases)
                    bases.append((f.var, knot, f.direction))
                b = index[key]
                row[b] = row.get(b, 0) + f.power
            rows.append(row)
        self.bases = tuple(bases)
        E = np.zeros((len(self.terms), len(bases)), dtype=int)
        for j, row in enumerate(rows):
            for b, e in row.items():
                E[j, b] = e
        self.exponents = E
        self._rows = [sorted(r.items()) for r in rows]

    @property
    def p(self) -> int:
        return len(self.terms)

    @property
    def variables(self) -> list[str]:
        return list(dict.fromkeys(b[0] for b in self.bases))

    def _powers(self, get, b: int) -> list[np.ndarray]:
        var, knot, direction = self.bases[b]
        x = get(var)
        if var in self.coded and not self.data_coded:
            c, h = self.coded[var]
            x = (x - c) / h
        v = hinge(x, knot, direction)
        top = int(self.exponents[:, b].max(initial=0))
        pw = [np.ones(1), v]  # the power 0 (only the few-rows path reads it, broadcast)
        for _ in range(2, top + 1):
            pw.append(pw[-1] * v)
        return pw

    def evaluate(
        self, data: Any, n: int | None = None, out: np.ndarray | None = None
    ) -> np.ndarray:
        """X (n, p) at the rows of ``data`` (DataFrame, Dataset or mapping of arrays)."""
        get = column_getter(data)
        powers = [self._powers(get, b) for b in range(len(self.bases))]
        if n is None:
            n = powers[0][1].size if powers else _length(data)
        if out is None:
            out = np.empty((n, self.p))
        if n <= 64:  # few rows: one vectorised product per base
            out[...] = 1.0
            for b, pw in enumerate(powers):
                P = np.stack([np.broadcast_to(v, (n,)) for v in pw], axis=1)
                out *= P[:, self.exponents[:, b]]
            return out
        for j, row in enumerate(self._rows):
            col = out[:, j]
            if not row:
                col.fill(1.0)
                continue
            (b0, e0), *rest = row
            if rest:
                np.multiply(powers[b0][e0], powers[rest[0][0]][rest[0][1]], out=col)
                for b, e in rest[1:]:
                    np.multiply(col, powers[b][e], out=col)
            else:
                np.copyto(col, powers[b0][e0])
        return out

    def univariate(self, var: str, values: np.ndarray) -> np.ndarray:
        """G (len(values), p): the part of every term that depends on ``var`` alone, at
        ``values`` (1 where a term lacks it). A term's value is the product of its
        variables' parts; grids evaluate terms as outer products of these tables."""
        values = np.asarray(values, dtype=float).reshape(-1)
        G = np.ones((values.size, self.p))
        get = {var: values}.__getitem__
        for b, (v, _, _) in enumerate(self.bases):
            if v != var:
                continue
            pw = self._powers(get, b)
            P = np.stack([np.broadcast_to(v, values.shape) for v in pw], axis=1)
            G *= P[:, self.exponents[:, b]]
        return G
