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
_POWER_RE = re.compile(rf"^({_NAME})(?:\^(\d+))?$")
_HINGE_UP_RE = re.compile(rf"^max\(\s*({_NAME})\s*([+-])\s*({_UNSIGNED})\s*,\s*0\s*\)(?:\^(\d+))?$")
_HINGE_DOWN_RE = re.compile(rf"^max\(\s*({_NUMBER})\s*-\s*({_NAME})\s*,\s*0\s*\)(?:\^(\d+))?$")


def format_number(x: float) -> str:
    """Shortest text that reads back as the same float: 12.0 -> '12', 0.5 -> '0.5'."""
    x = float(x)
    if x == int(x) and abs(x) < 1e15:
        return str(int(x))
    return f"{x:.10g}"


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
        if self.knot is None:
            base = x
        elif self.direction > 0:
            base = np.maximum(x - self.knot, 0.0)
        else:
            base = np.maximum(self.knot - x, 0.0)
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
        get = column_getter(data)
        if not self.factors:
            if n is None:
                n = _length(data)
            return np.ones(n)
        out = None
        for f in self.factors:
            v = f.evaluate(get(f.var))
            out = v.copy() if out is None else out * v
        return np.asarray(out, dtype=float)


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
    n = _length(data)
    X = np.empty((n, len(terms)))
    for j, t in enumerate(terms):
        X[:, j] = t.evaluate(data, n)
    return X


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
