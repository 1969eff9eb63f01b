"""Multivariate orthogonal function (MOF) modelling with PSE stopping (Morelli 1995).

``fit_mof`` selects a parsimonious polynomial model of a response over the factors' polynomial
space from the data alone:

1. candidates: every monomial with per-factor order <= ``per_factor`` and total order <=
   ``max_order`` in the factors centred and scaled to [-1, 1];
2. one pass over the data accumulates the Gram matrix of [X z] (:class:`SufficientStatistics`);
3. greedy forward selection of orthogonal functions by error reduction (z.p)^2/(p.p),
   modified Gram-Schmidt applied twice per step so the functions stay orthogonal;
4. PSE = rss/N + 2 sigma_max^2 p/N over the whole path, stop at its minimum; sigma_max^2 from
   the replicates' pure error when the design has replicates (see :func:`noise_bound`);
5. exact expansion to ordinary polynomial terms in physical units, pruning of physical terms
   whose removal lowers PSE (with a refit each time);
6. a local search on the same PSE over all physical monomials (add, remove, swap one term;
   every move lowers PSE): a truth sparse in physical units (``beta^3`` over beta in [8, 34])
   is found even where centred orthogonal functions spread it over ``1, s, s^2, s^3``;
7. final least squares through ``fit_prepared`` (the body of ``fit_terms``) on the replicate
   groups already formed, so statistics are computed in one place.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from .. import data as tsdata
from ..errors import BadInput
from ..terms import Term, design_matrix, parse_terms
from .candidates import CandidateBasis
from .linear import (
    Model,
    _table,
    finite_rows,
    fit_prepared,
    fitted_rows,
    prepare,
    replicate_pure_error,
    resolve_weights,
)
from .selection import Selection, bound_noise
from .splines import MAX_KNOTS, data_knots, local_basis
from .sufficient import CHUNK_ROWS, SufficientStatistics


def fit_mof(
    data: Any,
    response: str,
    factors: Sequence[str],
    max_order: int = 3,
    per_factor: Mapping[str, int] | None = None,
    sigma_max2: float | None = None,
    exclude_nonfinite: bool = False,
    *,
    noise_sigma: float | None = None,
    noise_bound: str = "bonferroni",
    alpha: float = 0.05,
    force: Sequence[str | Term] = ("1",),
    candidates: Sequence[str | Term] = (),
    max_terms: int | None = None,
    prune: bool = True,
    refine: bool = True,
    method: str = "gram",
    chunk_rows: int = CHUNK_ROWS,
    splines: Mapping[str, int] | None = None,
    n_knots: int = MAX_KNOTS,
    replicate_factors: Sequence[str] | None = None,
    replicate_tolerance: float | Mapping[str, float] | None = None,
    weights: str | np.ndarray | None = "auto",
    data_rows: np.ndarray | None = None,
) -> Model:
    """Select and fit a polynomial model of ``response`` in ``factors`` by MOF with PSE.

    ``per_factor`` caps each factor's own power; ``sigma_max2`` overrides the PSE bound;
    ``noise_sigma`` gives a known noise standard deviation (balance repeatability) for data
    without replicates, used instead of the full-model residual (which holds model error when
    the truth is no polynomial of ``max_order``);
    ``noise_bound`` picks the rule when it is derived from a noise estimate (``bonferroni``:
    a noise candidate enters with family-wise probability <= ``alpha``; ``5sigma``: Morelli's
    25 sigma^2; ``sigma``: sigma^2). ``force`` lists terms always kept (the constant by
    default); ``candidates`` adds further terms (spline hinges ``max(alpha-12,0)^2``,
    covariates) to the polynomial ones. ``model.info['selection']`` records the bound used,
    the orthogonal functions chosen, the PSE path and the physical terms pruned.

    ``splines`` {factor: order} adds a local smooth basis in those factors
    (:func:`~tunnelsid.model.splines.local_basis`: truncated powers up to ``order`` at up to
    ``n_knots`` knots chosen from the factor's distinct levels, alone and times each other
    factor), selected by the same PSE: a stall is a few hinge terms. Every candidate must
    be supported by the distinct levels of its factors (commanded ``<f>_set`` values where
    the data has them): a power p needs p + 1 levels, so ``max_order`` 4 over a 3-level
    factor fits at most its square. ``info['selection']`` lists the candidates left out
    (``unsupported_candidates``) and those the design cannot tell apart from a chosen term
    (``aliases``).
    Replicate groups (the noise bound, pure error, lack of fit) are formed over
    ``replicate_factors`` (default ``tunnelsid.data.design_factors`` of ``factors``) within
    ``replicate_tolerance`` (see :func:`tunnelsid.data.replicate_groups`). ``weights`` as
    in :func:`tunnelsid.model.fit_terms` (default the rule of :mod:`tunnelsid.model.weights`);
    a weighted selection works on sqrt(w)-scaled rows. ``data_rows`` as in
    :func:`tunnelsid.model.fit_terms` (the row of the data as given flagged points are
    named by).
    """
    table = _table(data)
    rows = fitted_rows(table, data_rows)
    table, held_out = tsdata.split_confirmation(table)
    frame = tsdata.to_frame(table)
    opts = MofOptions.of(
        factors,
        max_order,
        per_factor,
        candidates,
        sigma_max2=sigma_max2,
        noise_sigma=noise_sigma,
        noise_bound=noise_bound,
        alpha=alpha,
        force=force,
        max_terms=max_terms,
        prune=prune,
        refine=refine,
        method=method,
    )
    factors = list(opts.factors)
    extra = list(opts.candidates)
    splines = dict(splines or {})
    for f, k in splines.items():
        if f not in factors:
            raise BadInput(f"splines: {f!r} is not one of the factors {factors}")
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= 3:
            raise BadInput(f"splines.{f} = {k!r}: the spline order must be 1, 2 or 3")
    needed = opts.needed(response)
    for name in needed:
        if name not in frame.columns:
            raise BadInput(f"data has no column {name!r}")
    mask = finite_rows(frame, needed, exclude_nonfinite=exclude_nonfinite)
    frame = frame.loc[mask].reset_index(drop=True)
    n = len(frame)
    if n < 2:
        raise BadInput(f"{n} usable points: MOF needs at least 2")
    levels = factor_levels(frame, factors)
    spline_info = {}
    for f, k in splines.items():
        local = local_basis(f, levels[f], int(k), others=factors, n_knots=n_knots)
        extra += [t for t in local if t not in extra]
        spline_info[f] = {"order": int(k), "knots": data_knots(levels[f], int(k), n_knots)}
    cols = {v: frame[v].to_numpy(dtype=float) for v in needed}
    ranges = {f: (float(cols[f].min()), float(cols[f].max())) for f in factors}
    basis = opts.basis(ranges, extra, [float(np.sum(t.evaluate(cols, n) ** 2)) for t in extra], n)
    z = cols[response]

    # replicate groups (the one rule: tunnelsid.data.design_factors of the factors, groups
    # within tolerance) and the weights they or the points' standard errors call for
    if replicate_factors is None:  # the factors searched always split groups
        group_vars = tsdata.design_factors(frame, factors, factors)
    else:
        group_vars = list(dict.fromkeys(replicate_factors))
        missing = [v for v in group_vars if v not in frame.columns]
        if missing:
            raise BadInput(f"replicate_factors: data has no column {missing[0]!r}")
    groups = tsdata.replicate_groups(frame, group_vars, replicate_tolerance) if group_vars else None
    w, winfo = resolve_weights(frame, response, weights, groups, mask)

    ss = SufficientStatistics(
        basis, response, method=opts.method, z_shift=float(np.mean(z)) if w is None else 0.0
    )
    step = max(int(chunk_rows), 1)
    for start in range(0, n, step):
        chunk = {v: c[start : start + step] for v, c in cols.items()}
        if w is None:
            ss.update(chunk)
        else:  # weighted: rows scaled by sqrt(w) (the constant becomes sqrt(w))
            sw = np.sqrt(w[start : start + step])
            ss.update_matrix(ss.basis.evaluate(chunk) * sw[:, None], chunk[response] * sw)

    # noise from replicates, the candidate covariates regressed out within groups
    pure = (0.0, 0)
    if group_vars and opts.noise_sigma is None:
        covar = [t for t in extra if set(t.variables) - set(group_vars)]
        pure = replicate_pure_error(
            frame,
            z,
            design_matrix(covar, frame) if covar else np.zeros((n, 0)),
            covar,
            group_vars,
            replicate_tolerance,
            w,
            groups=groups,
        )
    sel = opts.select(ss, pure, levels)
    # the selected terms on the same rows, with the replicate groups formed above
    fitted, fit_mask, terms, X, y = prepare(frame, response, sel.terms)
    model = fit_prepared(
        fitted,
        fit_mask,
        response,
        terms,
        X,
        y,
        None if groups is None else groups[fit_mask],
        sigma_max2=sel.bound.sigma_max2,
        method="MOF",
        replicate_factors=group_vars,
        replicate_tolerance=replicate_tolerance,
        weights=w if w is not None else None,
        data_rows=rows[mask][fit_mask],
    )
    model.info["weights"] = winfo
    model.info["replicate_factors_named"] = None if replicate_factors is None else list(group_vars)
    model.info["replicate_forced"] = list(factors)  # a diagnosis groups by them too
    model.info["n_excluded"] = int((~mask).sum())
    opts.record(model.info, sel, basis, spline_info)
    from .confirmation import attach_confirmation

    return attach_confirmation(model, held_out)


@dataclass(frozen=True)
class MofOptions:
    """The options of a MOF selection, checked once, and what they decide: the columns
    needed, the candidate basis, the noise of the bound and the selection, what the model's
    ``info`` records. The in-memory (:func:`fit_mof`) and the streamed
    (:func:`tunnelsid.model.streaming.fit_streamed`) fits both go through it."""

    factors: tuple[str, ...]
    max_order: int = 3
    per_factor: Mapping[str, int] | None = None
    candidates: tuple[Term, ...] = ()
    sigma_max2: float | None = None
    noise_sigma: float | None = None
    noise_bound: str = "bonferroni"
    alpha: float = 0.05
    force: tuple[str | Term, ...] = ("1",)
    max_terms: int | None = None
    prune: bool = True
    refine: bool = True
    method: str = "gram"

    @classmethod
    def of(
        cls,
        factors: Sequence[str] | str,
        max_order: int = 3,
        per_factor: Mapping[str, int] | None = None,
        candidates: Sequence[str | Term] = (),
        **options: Any,
    ) -> MofOptions:
        """The options from a fitter's arguments (``factors`` may be ``"alpha,beta"``); an
        unknown option is a BadInput naming it."""
        unknown = [k for k in options if k not in OPTION_NAMES]
        if unknown:
            listed = ", ".join(OPTION_NAMES)
            raise BadInput(f"fit: unknown MOF option {unknown[0]!r} (options: {listed})")
        if isinstance(factors, str):
            factors = [f.strip() for f in factors.split(",")]
        noise_sigma = options.get("noise_sigma")
        if noise_sigma is not None and (not np.isfinite(noise_sigma) or noise_sigma <= 0):
            raise BadInput(f"noise_sigma {noise_sigma}: must be a positive number")
        if options.get("method", "gram") not in ("gram", "qr"):
            raise BadInput(f"method {options['method']!r}: expected gram or qr")
        force = options.pop("force", ("1",))
        return cls(
            tuple(factors),
            int(max_order),
            per_factor,
            tuple(parse_terms(list(candidates))) if candidates else (),
            force=tuple(force) if force else (),
            **options,
        )

    def needed(self, response: str) -> list[str]:
        """The columns every fitted row must hold (finite)."""
        extra_vars = (v for t in self.candidates for v in t.variables)
        return list(dict.fromkeys([response, *self.factors, *extra_vars]))

    def basis(
        self,
        ranges: Mapping[str, Sequence[float]],
        extra: Sequence[Term],
        sums_of_squares: Sequence[float],
        n: int,
    ) -> CandidateBasis:
        """The candidates over the factors' ``ranges``; each ``extra`` candidate (the given
        ones, and spline hinges) scaled by its rms over the N fitted points (from its sum
        of squares); one zero at every point is a BadInput."""
        scale = None
        if extra:
            scale = [float(np.sqrt(ss / n)) for ss in sums_of_squares]
            for t, r in zip(extra, scale, strict=True):
                if r == 0:
                    raise BadInput(f"candidate {str(t)!r} is zero at every point")
        return CandidateBasis.build(
            self.factors, self.max_order, ranges, self.per_factor, extra, scale
        )

    def select(
        self,
        ss: SufficientStatistics,
        pure_error: tuple[float, int],
        levels: Mapping[str, Sequence[float]] | None,
    ) -> Selection:
        """MOF selection (:func:`tunnelsid.model.selection.select_terms`) with the noise the
        options name: ``noise_sigma`` (balance repeatability), else the replicates' pure
        error (SS_pe, df_pe), else the selection's own fallbacks (full-model residual,
        Morelli); ``levels`` restrict the candidates."""
        return ss.select(
            sigma_max2=self.sigma_max2,
            **bound_noise(self.noise_sigma, pure_error),
            noise_bound=self.noise_bound,
            alpha=self.alpha,
            force=self.force,
            max_terms=self.max_terms,
            prune=self.prune,
            refine=self.refine,
            levels=levels,
        )

    def record(
        self,
        info: dict[str, Any],
        sel: Selection,
        basis: CandidateBasis,
        splines: Mapping[str, Any] | None = None,
    ) -> None:
        """What a MOF model's ``info`` says about its selection: ``sigma_max2_source``,
        ``candidates`` (the basis, ``max_order``, ``per_factor``, ``splines``), ``selection``."""
        info["sigma_max2_source"] = sel.bound.source
        info["candidates"] = {
            **basis.to_json(),
            "max_order": int(self.max_order),
            "per_factor": dict(self.per_factor or {}),
            "splines": dict(splines or {}),
        }
        info["selection"] = sel.info()


#: The names :meth:`MofOptions.of` takes.
OPTION_NAMES = tuple(f.name for f in fields(MofOptions))


def factor_levels(frame: Any, factors: Sequence[str]) -> dict[str, np.ndarray]:
    """Distinct levels of each factor: one per replicate group of that factor alone
    (:func:`tunnelsid.data.replicate_groups`, commanded ``<f>_set`` values where present),
    valued at the group's mean commanded setting."""
    out = {}
    for f in factors:
        labels = tsdata.replicate_groups(frame, [f])
        col = f"{f}_set" if f"{f}_set" in frame.columns else f
        x = np.asarray(frame[col], dtype=float)
        _, inv = np.unique(labels, return_inverse=True)
        out[f] = np.bincount(inv, weights=x) / np.bincount(inv)
    return out
