"""Classic response-surface designs in coded units: factorials, CCD, Box-Behnken, OFAT.

Each function returns an (n, k) array of coded runs in standard order; the run order is set
later (:mod:`tunnelsid.design.order`).
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import BadInput
from .space import FactorSpace

LETTERS = "ABCDEFGHJKLMNOPQRSTUVWXYZ"  # I is the identity in defining relations


def full_factorial(levels: Sequence[np.ndarray]) -> np.ndarray:
    """Every combination of the per-factor coded levels; the first factor changes slowest."""
    return np.array(list(itertools.product(*levels)), dtype=float).reshape(-1, len(levels))


def two_level(k: int) -> np.ndarray:
    """The 2^k factorial in coded units, standard (Yates) order: the first factor fastest."""
    return np.array([[1.0 if (r >> j) & 1 else -1.0 for j in range(k)] for r in range(2**k)])


# -- fractional factorials -----------------------------------------------------------------
@dataclass(frozen=True)
class Fraction:
    """A 2^(k-q) fraction: runs, generators (as words of factor indices), defining relation."""

    runs: np.ndarray
    generators: tuple[tuple[int, tuple[int, ...]], ...]  # (generated factor, word of basics)
    words: tuple[frozenset[int], ...]  # defining relation, without I
    resolution: int


def defining_relation(generators: Sequence[tuple[int, Sequence[int]]]) -> list[frozenset[int]]:
    """All products of the generator words g_i = {factor} + word: the defining relation."""
    base = [frozenset([f, *w]) for f, w in generators]
    words = []
    for r in range(1, len(base) + 1):
        for combo in itertools.combinations(base, r):
            w: frozenset[int] = frozenset()
            for g in combo:
                w = w ^ g
            words.append(w)
    return words


def fractional_factorial(k: int, generators: Sequence[tuple[int, Sequence[int]]]) -> Fraction:
    """Runs of the 2^(k-q) fraction: basic factors in full factorial, the others from words."""
    generated = {f for f, _ in generators}
    basic = [j for j in range(k) if j not in generated]
    B = two_level(len(basic))
    U = np.zeros((len(B), k))
    U[:, basic] = B
    for f, w in generators:
        cols = [basic.index(b) for b in w]
        U[:, f] = np.prod(B[:, cols], axis=1)
    words = defining_relation(generators)
    res = min(len(w) for w in words) if words else k + 1
    return Fraction(U, tuple((f, tuple(w)) for f, w in generators), tuple(words), res)


def word_length_pattern(words: Sequence[frozenset[int]], k: int) -> list[int]:
    return [sum(1 for w in words if len(w) == L) for L in range(3, k + 1)]


def best_generators(k: int, q: int, max_combos: int = 20000) -> list[tuple[int, tuple[int, ...]]]:
    """Generators of a maximum-resolution, minimum-aberration 2^(k-q) fraction.

    The q added factors are aliased with interactions (order >= 2) of the k - q basic ones;
    every choice is scored by (resolution, -word length pattern). Exhaustive up to
    ``max_combos`` choices, else the best of that many seeded random choices.
    """
    nb = k - q
    if nb < 1 or q < 1:
        raise BadInput(f"fractional-factorial: cannot take a 2^({k}-{q}) fraction")
    basics = list(range(nb))
    cands = [c for r in range(2, nb + 1) for c in itertools.combinations(basics, r)]
    if len(cands) < q:
        raise BadInput(
            f"fractional-factorial: {2**nb} runs cannot hold {k} factors (too few interactions)"
        )
    n_combos = _n_choose(len(cands), q)
    if n_combos <= max_combos:
        choices = itertools.combinations(range(len(cands)), q)
    else:
        rng = np.random.default_rng(0)
        choices = (tuple(rng.choice(len(cands), q, replace=False)) for _ in range(max_combos))
    best, best_key = None, None
    for ch in choices:
        gens = [(nb + i, cands[c]) for i, c in enumerate(ch)]
        words = defining_relation(gens)
        key = (min(len(w) for w in words), [-x for x in word_length_pattern(words, k)])
        if best_key is None or key > best_key:
            best, best_key = gens, key
    assert best is not None
    return best


def _n_choose(n: int, r: int) -> int:
    from math import comb

    return comb(n, r)


def parse_generators(
    texts: Sequence[str], names: Sequence[str]
) -> list[tuple[int, tuple[int, ...]]]:
    """Generators as text: ``"D = ABC"`` (factor letters in spec order, I skipped) or with
    names ``"de = alpha*beta*mach"``."""
    k = len(names)
    letters = LETTERS[:k]
    out: list[tuple[int, tuple[int, ...]]] = []
    for i, text in enumerate(texts):
        where = f"design.generators[{i}]"
        if not isinstance(text, str) or "=" not in text:
            raise BadInput(f"{where}: expected text such as 'D = ABC', got {text!r}")
        lhs, rhs = (s.strip() for s in text.split("=", 1))

        def index(tok: str, where: str = where) -> int:
            if tok in names:
                return list(names).index(tok)
            if len(tok) == 1 and tok in letters:
                return letters.index(tok)
            raise BadInput(f"{where}: {tok!r} is neither a factor name nor a letter {letters}")

        f = index(lhs)
        if "*" in rhs or rhs in names:
            word = [index(t.strip()) for t in rhs.split("*")]
        elif re.fullmatch(rf"[{letters}]+", rhs):
            word = [letters.index(c) for c in rhs]
        else:
            raise BadInput(f"{where}: cannot read {rhs!r} (write ABC or alpha*beta*de)")
        if f in word or len(set(word)) != len(word) or len(word) < 2:
            raise BadInput(f"{where}: {text!r} must alias a factor with an interaction of others")
        out.append((f, tuple(word)))
    generated = [f for f, _ in out]
    if len(set(generated)) != len(generated):
        raise BadInput("design.generators: a factor is generated twice")
    for _, w in out:
        if any(b in generated for b in w):
            raise BadInput("design.generators: words must use basic (not generated) factors only")
    return out


def describe_word(word: frozenset[int], names: Sequence[str]) -> str:
    return "*".join(names[j] for j in sorted(word))


# -- central composite and Box-Behnken -----------------------------------------------------
CCD_TYPES = {
    "circumscribed": "circumscribed",
    "ccc": "circumscribed",
    "inscribed": "inscribed",
    "cci": "inscribed",
    "face-centred": "face-centred",
    "face-centered": "face-centred",
    "ccf": "face-centred",
}


def ccd(
    k: int, ccd_type: str, axial: str | float, center_points: int, fraction: Fraction | None = None
) -> tuple[np.ndarray, float]:
    """Central composite design: 2^k (or a fraction) cube, 2k axial points, centre points.

    Axial distance a (coded units of the cube): face-centred a = 1; rotatable a = n_F^(1/4);
    orthogonal a^2 = sqrt(n_F) (sqrt(N) - sqrt(n_F)) / 2 with N = n_F + 2k + n_0 (Box &
    Hunter: the quadratic columns orthogonal); or a given number. Circumscribed keeps the
    cube at +-1, so the axial points lie a beyond the range (they must fit the factors'
    limits); inscribed divides the whole design by a so the axial points sit on the range
    ends. Returns the runs and a.
    """
    cube = fraction.runs if fraction is not None else two_level(k)
    nf = len(cube)
    if ccd_type == "face-centred":
        a = 1.0
    elif isinstance(axial, (int, float)) and not isinstance(axial, bool):
        a = float(axial)
    elif axial == "rotatable":
        a = nf**0.25
    elif axial == "orthogonal":
        # Box & Hunter: a^2 = sqrt(n_F) (sqrt(N) - sqrt(n_F)) / 2 with N = n_F + 2k + n_0
        N = nf + 2 * k + center_points
        a = float(np.sqrt(np.sqrt(nf) * (np.sqrt(N) - np.sqrt(nf)) / 2.0))
    else:
        raise BadInput(f"design.axial = {axial!r}: expected rotatable, orthogonal or a number")
    if a <= 0:
        raise BadInput(f"design.axial = {axial!r}: the axial distance must be positive")
    star = np.zeros((2 * k, k))
    for j in range(k):
        star[2 * j, j] = -a
        star[2 * j + 1, j] = a
    U = np.vstack([cube, star, np.zeros((center_points, k))])
    if ccd_type == "inscribed":
        U = U / a
    return U, a


#: Box & Behnken (1960) balanced incomplete blocks for 6 and 7 factors (others: all pairs).
_BBD_BLOCKS = {
    6: [(0, 1, 3), (1, 2, 4), (2, 3, 5), (0, 3, 4), (1, 4, 5), (0, 2, 5)],
    7: [(3, 4, 5), (0, 5, 6), (1, 4, 6), (0, 1, 3), (2, 3, 6), (1, 2, 5), (0, 2, 4)],
}


def box_behnken(k: int, center_points: int) -> np.ndarray:
    """Box-Behnken design: a 2^m factorial on each block of factors, the rest at 0."""
    if k < 3 or k > 7:
        raise BadInput(f"box-behnken: defined for 3 to 7 factors, not {k}")
    blocks = _BBD_BLOCKS.get(k) or list(itertools.combinations(range(k), 2))
    rows = []
    for blk in blocks:
        for signs in two_level(len(blk)):
            r = np.zeros(k)
            r[list(blk)] = signs
            rows.append(r)
    return np.vstack([np.array(rows), np.zeros((center_points, k))])


# -- one factor at a time ------------------------------------------------------------------
def ofat(space: FactorSpace, points: int, polar: str | None) -> tuple[np.ndarray, np.ndarray]:
    """Legacy one-factor-at-a-time sweeps. Returns runs and a sweep id per run.

    Without ``polar``: each factor in turn is swept over its levels (or ``points`` evenly
    spaced values) with the others at their baselines. With ``polar = "alpha"``: an alpha
    sweep at every combination of the other factors' levels (the classic polar set).
    """

    def values(j: int) -> np.ndarray:
        f = space.factors[j]
        return f.coded_levels if f.is_discrete else np.linspace(-1, 1, points)

    base = np.array(
        [
            float(f.snap(f.code(f.baseline if f.baseline is not None else f.mid)))
            for f in space.factors
        ]
    )
    rows, sweeps = [], []
    if polar is None:
        for j in range(space.k):
            for v in values(j):
                r = base.copy()
                r[j] = v
                rows.append(r)
                sweeps.append(j + 1)
    else:
        jp = space.index(polar)
        others = [j for j in range(space.k) if j != jp]
        for s, combo in enumerate(itertools.product(*[values(j) for j in others])):
            for v in values(jp):
                r = np.zeros(space.k)
                r[others] = combo
                r[jp] = v
                rows.append(r)
                sweeps.append(s + 1)
    U = np.array(rows)
    keep = space.feasible(U)
    return U[keep], np.array(sweeps)[keep]
