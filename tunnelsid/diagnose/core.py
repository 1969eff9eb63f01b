"""Diagnosis of a model against measurements: residuals, noise, lack of fit, worst regions,
and the ranked missing effects (CONVENTIONS, JSON shape "Diagnosis").

    >>> d = diagnose(points, model)          # doctest: +SKIP
    >>> d.suggestions[0].effect, d.suggestions[0].terms
    ('sideslip/alpha coupling', [Term('alpha*beta')])
    >>> better = d.add("s1")                 # the refit, with the history of versions
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import xarray as xr
from scipy import stats

from .. import data as tsdata
from ..errors import BadInput
from ..model.history import history_rows, refit_with
from ..model.linear import Model
from ..terms import Term, design_matrix, format_number, parse_terms, term_variables
from ..validate import finite_or_none, json_plain
from .derived import LAG_NAME, derive_columns
from .search import Searcher, build_families, column_roles, describe, nice_step


@dataclass
class Suggestion:
    """One missing effect: its terms, the refit's error and the significance test.

    ``p_single`` is the partial-F p of the effect's first-chosen group (its best single
    group) added to the model's terms and to the terms of the better-ranked significant
    suggestions (for s1: to the model's terms alone);
    ``p_value = min(1, m * p_single)`` is Bonferroni-corrected over the m candidate groups
    searched; ``significant`` is ``p_value < level``. ``F`` and ``df`` are the test of the
    terms added to the model alone.
    """

    id: str
    effect: str
    explanation: str
    kind: str
    variables: list[str]
    terms: list[Term]
    rms_after: float
    pse_after: float
    p_value: float
    significant: bool
    p_single: float
    F: float
    df: tuple[int, int]
    test_against: str
    explained: float  # fraction of the residual sum of squares the terms remove
    validation_rms_after: float | None = None
    knot: float | None = None
    #: recorded columns almost collinear with the effect's covariates (|r| > 0.95)
    aliases: list[str] = field(default_factory=list)
    #: rms error at the confirmation points of the model refitted with these terms
    confirmation_rms_after: float | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "effect": self.effect,
            "explanation": self.explanation,
            "kind": self.kind,
            "variables": list(self.variables),
            "terms": [str(t) for t in self.terms],
            "rms_after": finite_or_none(self.rms_after),
            "pse_after": finite_or_none(self.pse_after),
            "validation_rms_after": finite_or_none(self.validation_rms_after),
            "p_value": finite_or_none(self.p_value),
            "significant": bool(self.significant),
            "p_single": finite_or_none(self.p_single),
            "F": finite_or_none(self.F),
            "df": [int(self.df[0]), int(self.df[1])],
            "test_against": self.test_against,
            "explained": finite_or_none(self.explained),
            "knot": finite_or_none(self.knot),
            "aliases": list(self.aliases),
            "confirmation_rms_after": finite_or_none(self.confirmation_rms_after),
        }


#: Keys of each outlier in the diagnosis JSON.
OUTLIER_KEYS = ("point", "row", "residual", "studentised", "p_value")


@dataclass
class Diagnosis:
    """The comparison of a model with measurements. See :func:`diagnose`."""

    response: str
    model: Model
    frame: pd.DataFrame
    predicted: np.ndarray
    residuals: np.ndarray
    rms_residual: float
    noise_sigma: float | None
    lack_of_fit: dict[str, Any] | None
    suggestions: list[Suggestion]
    worst: list[dict[str, Any]]
    n_candidates: int
    level: float
    factors: list[str]
    covariates: list[str]
    rms_refit: float
    options: dict[str, Any] = field(default_factory=dict)
    #: bad points (see :func:`find_outliers`), set aside in the noise, tests and regions
    outliers: list[dict[str, Any]] = field(default_factory=list)
    #: the weights used (tunnelsid.model.weights: source, test, p-value)
    weights: dict[str, Any] = field(default_factory=dict)
    #: the model on the held-out confirmation points (tunnelsid.diagnose.confirmation), or None
    confirmation: dict[str, Any] | None = None
    #: the held-out confirmation rows (never fitted; a refit is judged on them)
    held_out: pd.DataFrame | None = None

    # -- queries -------------------------------------------------------------------------
    @property
    def at_noise_floor(self) -> bool:
        """True when no candidate effect is significant."""
        return not any(s.significant for s in self.suggestions)

    @property
    def fails_between_points(self) -> bool:
        """True when the confirmation points show errors the model's intervals do not allow."""
        return bool(self.confirmation and self.confirmation.get("fails_between_points"))

    @property
    def statement(self) -> str:
        """What is missing, or that the model is at the noise floor at the tested points,
        and the outlying points set aside in the tests; with confirmation points, whether it
        holds its bounds between them (first when it fails there)."""
        text = self._fit_statement()
        if not self.confirmation:
            return text
        if self.fails_between_points:
            tested = text[0].lower() + text[1:]
            out = f"{self.confirmation['statement']} At the tested points: {tested}"
            inside = self._outliers_in_failing_region()
            if inside:
                out += (
                    f" The outlying {outlier_text(inside)} lie where the model fails between"
                    " the points: they may be its error there, not bad points."
                )
            return out
        return f"{text} {self.confirmation['statement']}"

    def _outliers_in_failing_region(self) -> list[dict[str, Any]]:
        """The outliers whose nearest confirmation point (factors scaled by their range)
        lies outside its 95 % prediction interval: where the model fails between points."""
        if not self.outliers or self.held_out is None:
            return []
        from ..model.confirmation import confirmation_errors

        errors = confirmation_errors(self.model, self.held_out)
        names = [f for f in self.factors if f in errors.columns and f in self.frame.columns]
        if errors.empty or not names:
            return []
        span = np.array([np.ptp(self.frame[f].to_numpy(dtype=float)) or 1.0 for f in names])
        C = errors[names].to_numpy(dtype=float) / span
        out = []
        for o in self.outliers:
            x = self.frame.iloc[int(o["index"])][names].to_numpy(dtype=float) / span
            if not errors["inside"].iloc[int(np.argmin(np.sum((C - x) ** 2, axis=1)))]:
                out.append(o)
        return out

    def _fit_statement(self) -> str:
        text = self._statement()
        if self.outliers:
            k = len(self.outliers)
            text += (
                f" {k} outlying point{'s' if k > 1 else ''} ({outlier_text(self.outliers)})"
                f" set aside in these tests (externally studentised residuals, Bonferroni over"
                f" the {self.frame.shape[0]} points)."
            )
        return text

    def _statement(self) -> str:
        sigma = self.noise_sigma
        noise = tsdata.NO_REPLICATES if sigma is None else f"noise {sigma:.3g}"
        if self.at_noise_floor and self.noise_sigma is None:
            return (
                f"No candidate effect is significant at the {self.level:g} family-wise level"
                f" ({self.n_candidates} candidate groups searched; rms {self.rms_residual:.3g};"
                f" {noise})."
            )
        if self.at_noise_floor:
            text = (
                f"The model is at the noise floor: no candidate effect is significant at the"
                f" {self.level:g} family-wise level ({self.n_candidates} candidate groups"
                f" searched; rms {self.rms_residual:.3g}, {noise})."
            )
            lof = self.lack_of_fit
            if lof and lof.get("p") is not None and lof["p"] < self.level:
                text += (
                    f" But the lack-of-fit test against pure error fails (p = {lof['p']:.2g}):"
                    " an effect outside the searched families may be missing."
                )
            return text
        s = self.suggestions[0]
        return (
            f"The model misses {s.effect} ({s.id}): adding {', '.join(map(str, s.terms))}"
            f" takes the rms from {self.rms_refit:.3g} to {s.rms_after:.3g} ({noise})."
        )

    @property
    def history(self) -> list[dict[str, Any]]:
        """The model's earlier versions and the model itself, oldest first."""
        return history_rows(self.model)

    def suggestion(self, key: str) -> Suggestion:
        """A suggestion by id (``s1``) or by its effect name (case-insensitive)."""
        found = _match_suggestion(self.suggestions, key)
        if found is None:
            raise BadInput(
                f"suggestion {key!r}: not found (have "
                + ", ".join(f"{s.id} {s.effect!r}" for s in self.suggestions)
                + ")"
            )
        return found

    def add(self, key: str, *, label: str | None = None) -> Model:
        """The model refit with the suggestion's terms added; its history holds this model."""
        s = self.suggestion(key)
        return self.refit(s.terms, label=label or f"+ {s.id}: {s.effect}", source=s.id)

    def refit(
        self, terms: Sequence[Term | str], *, label: str | None = None, source: str | None = None
    ) -> Model:
        """The model refit on this diagnosis's data (derived states included) with ``terms``
        added; its history ends with the diagnosed model."""
        new = [t for t in parse_terms(list(terms)) if t not in self.model.terms]
        model = refit_with(self.frame, self.model, new, label=label, source=source)
        if self.held_out is not None:
            from ..model.confirmation import attach_confirmation

            attach_confirmation(model, self.held_out, source=self.confirmation["source"])
            model.history[-1]["confirmation_rms"] = self.confirmation.get("rms")
        # the base version's noise and lack of fit as this diagnosis measured them (its
        # replicate groups also separate the sweep directions)
        if self.lack_of_fit is not None:
            model.history[-1]["lack_of_fit_p"] = finite_or_none(self.lack_of_fit["p"])
        if self.noise_sigma is not None:
            model.history[-1]["noise_sigma"] = finite_or_none(self.noise_sigma)
        return model

    # -- output --------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        """The CONVENTIONS "Diagnosis" shape, plus statement, counts and the history."""
        lof = None
        if self.lack_of_fit:
            lof = {
                k: finite_or_none(v) if isinstance(v, float) else v
                for k, v in self.lack_of_fit.items()
            }
        return {
            "response": self.response,
            "n_points": int(self.frame.shape[0]),
            "model_terms": [str(t) for t in self.model.terms],
            "rms_residual": finite_or_none(self.rms_residual),
            "noise_sigma": finite_or_none(self.noise_sigma),
            "outliers": [json_plain({k: o[k] for k in OUTLIER_KEYS}) for o in self.outliers],
            "noise": "replicates" if self.noise_sigma is not None else tsdata.NO_REPLICATES,
            "weights": json_plain(self.weights),
            "replicate_factors": list(self.options.get("replicate_groups_by") or []),
            "lack_of_fit": lof,
            "suggestions": [s.to_json() for s in self.suggestions],
            "worst": [json_plain(w) for w in self.worst],
            "at_noise_floor": self.at_noise_floor,
            "statement": self.statement,
            "n_candidates": int(self.n_candidates),
            "level": float(self.level),
            "history": json_plain(self.history),
            "confirmation": json_plain(self.confirmation),
            "fails_between_points": self.fails_between_points,
        }

    def summary(self) -> str:
        """A text report for people."""
        lines = [
            f"Diagnosis of {self.response}: model of {len(self.model.terms)} terms on"
            f" {self.frame.shape[0]} points",
            f"  rms residual {self.rms_residual:.4g}   "
            + (
                tsdata.NO_REPLICATES
                if self.noise_sigma is None
                else f"noise sigma from replicates {self.noise_sigma:.4g}"
            ),
        ]
        if self.weights:
            from ..model.weights import weights_text

            lines.append(f"  {weights_text(self.weights)}")
        if self.outliers:
            lines.append(
                f"  outliers (externally studentised, Bonferroni over the {self.frame.shape[0]}"
                f" points at {self.level:g}); set aside in the noise, the tests and the regions:"
            )
            for o in self.outliers:
                lines.append(
                    f"    {outlier_text([o])}: residual {o['residual']:+.4g},"
                    f" studentised {o['studentised']:+.1f}, p {o['p_value']:.2g}"
                )
        lof = self.lack_of_fit
        if lof:
            lines.append(
                f"  lack of fit against pure error: F = {lof['F']:.3g}, p = {lof['p']:.3g}"
                f" (df {lof['df_lof']}, {lof['df_pe']})"
            )
        if self.confirmation:
            from ..model.linear import confirmation_line

            lines.append("  " + confirmation_line(self.confirmation))
        if self.worst:
            lines.append("  worst regions (error above the noise):")
            for w in self.worst:
                lines.append(
                    f"    {region_text(w['where'])}: rms {w['rms']:.3g} ({w['ratio']:.1f} x)"
                )
        lines.append(
            f"  missing effects, best first ({self.n_candidates} candidate groups searched,"
            f" family-wise level {self.level:g}):"
        )
        if not self.suggestions:
            lines.append("    (no candidate reduced the error)")
        for s in self.suggestions:
            flag = "SIGNIFICANT" if s.significant else "not significant"
            lines.append(
                f"    {s.id}: {s.effect} [{', '.join(map(str, s.terms))}]  rms after"
                f" {s.rms_after:.4g}  PSE after {s.pse_after:.4g}  p {s.p_value:.2g}  {flag}"
            )
            lines.append(f"        {s.explanation}")
        lines.append("  " + self.statement)
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()


# --------------------------------------------------------------------------------------
# the entry point


def diagnose(
    data: Any,
    model: Any,
    *,
    level: float = 0.01,
    exclude: Sequence[str] = (),
    max_suggestions: int = 10,
    knots: int = 40,
    f_enter: float = 4.0,
    exclude_nonfinite: bool = False,
    replicate_factors: Sequence[str] | None = None,
    replicate_tolerance: float | dict[str, float] | None = None,
    weights: str | np.ndarray | None = "auto",
    confirm: Any = None,
) -> Diagnosis:
    """Compare ``model`` with ``data`` and rank the missing effects.

    ``data``: DataFrame, point-table Dataset, dynamic (run, time) Dataset or path;
    ``model``: a Model, its JSON dict or a path. ``level``: family-wise significance level of
    the suggestions (Bonferroni over the candidate groups searched). ``exclude``: columns not
    to search. ``knots``: about how many knot positions to scan per factor.
    Replicate groups (noise, lack of fit, the tests' denominators) follow the one rule of
    :func:`tunnelsid.data.replicate_groups`: over ``replicate_factors`` when named, else the
    design factors of the terms tested (and the factors a MOF fit searched), within
    ``replicate_tolerance`` (a fraction of each factor's range or factor -> tolerance; by
    default what the model was fitted with). ``weights``: as in
    :func:`tunnelsid.model.fit_terms` (default the rule of :mod:`tunnelsid.model.weights`);
    with unequal weights the refits, noise, tests and regions are weighted. Bad points
    (:func:`find_outliers`) are named and set aside in all of them. The search is described
    in :mod:`tunnelsid.diagnose.search`.

    Confirmation points of ``data`` (its ``confirmation`` column) and the rows of
    ``confirm`` (a user's own confirmation table) are held out of the residual analysis and
    of every refit; ``Diagnosis.confirmation`` says whether the model holds its 95 %
    prediction intervals there, and where and what to do when it does not
    (:mod:`tunnelsid.diagnose.confirmation`).
    """
    model = as_model(model)
    if not 0 < level < 1:
        raise BadInput(f"level {level!r}: expected a probability between 0 and 1")
    raw = as_frame(data)
    in_data = bool(tsdata.confirmation_mask(raw).any())
    raw, held_out = tsdata.split_confirmation(raw, confirm)
    frame, lags = derive_columns(raw, model.variables, names=model.variables)
    resp = model.response
    if resp not in frame.columns:
        raise BadInput(f"data has no column {resp!r} (the model's response)")
    unknown = [c for c in exclude if c not in frame.columns]
    if unknown:
        raise BadInput(f"exclude: data has no column {unknown[0]!r}")
    needed = [resp, *model.variables]
    from ..model.linear import finite_rows

    mask = finite_rows(frame, needed, exclude_nonfinite=exclude_nonfinite)
    frame = frame.loc[mask].reset_index(drop=True)
    n = frame.shape[0]
    if n <= len(model.terms):
        raise BadInput(f"{n} points cannot test a model of {len(model.terms)} terms")
    y = frame[resp].to_numpy(dtype=float)
    predicted = model.predict(frame)
    residuals = y - predicted
    rms = float(np.sqrt(np.mean(residuals**2)))

    # weights (unequal noise) and bad points (point tables): the outliers are named, then
    # set aside in every test, and the weights decided again without them. A point is an
    # outlier of the model with its significant missing effects in, when those effects do
    # not hang on one flagged point: candidates of the model's own terms are tested again
    # given the effects the search finds on all the points that stay significant with any
    # one candidate left out (a hysteresis branch is no outlier, a spike fitted by a
    # spurious break is).
    replicate = replicate_options(model, replicate_factors, replicate_tolerance)
    w, _ = _weights(frame, model, replicate, weights, mask)
    data_rows = np.flatnonzero(mask)

    def flag(extra: Sequence[Term] = ()) -> list[dict[str, Any]]:
        return find_outliers(frame, model, level, data_rows, residuals, w, extra=extra, source=data)

    search_args = (raw, resp, model, exclude, knots, lags, level, f_enter, replicate, weights)
    outliers = flag()
    result = _search(frame, mask, [], search_args)
    if outliers:
        credited = _robust_terms(result, frame, outliers, w, replicate, f_enter, level)
        outliers = flag(credited)
        if outliers:
            result = _search(frame, mask, outliers, search_args)
    searcher = result["searcher"]
    noise = result["noise"]
    diag_frame = result["frame"] if not outliers else frame  # every point, outliers marked
    suggestions = result["suggestions"][:max_suggestions]
    confirmation = None
    if held_out is not None:
        from .confirmation import assess_confirmation

        source = "campaign+table" if in_data and confirm is not None else "campaign"
        source = "table" if confirm is not None and not in_data else source
        confirmation = assess_confirmation(model, held_out, diag_frame, level=level, source=source)
        _confirmation_after(diag_frame, model, held_out, suggestions)
    return Diagnosis(
        response=resp,
        model=model,
        frame=diag_frame,
        predicted=predicted,
        residuals=residuals,
        rms_residual=rms,
        noise_sigma=noise,
        lack_of_fit=_lack_of_fit(searcher),
        suggestions=suggestions,
        worst=result["worst"],
        n_candidates=result["m"],
        level=level,
        factors=list(model.variables),
        covariates=result["covariates"],
        rms_refit=float(np.sqrt(searcher.rss0 / searcher.n)),
        outliers=outliers,
        weights=result["weights"],
        options={
            "exclude": list(exclude),
            "knots": knots,
            "f_enter": f_enter,
            **replicate,
            "replicate_groups_by": list(searcher.groups_for(searcher.base_vars)[0]),
        },
        confirmation=confirmation,
        held_out=held_out,
    )


def _robust_terms(
    result: dict[str, Any],
    frame: pd.DataFrame,
    candidates: list[dict[str, Any]],
    weights: np.ndarray | None,
    replicate: dict[str, Any],
    f_enter: float,
    level: float,
) -> list[Term]:
    """Terms of the significant suggestions of ``result`` (a search on all points) that stay
    significant (partial F of their terms added to the model's, Bonferroni over the same
    candidate groups) with each outlier candidate left out in turn: effects that do not
    hang on one point."""
    significant = [sg for sg in result["suggestions"] if sg.significant]
    if not significant:
        return []
    model_terms = result["searcher"].base
    resp = result["searcher"].response
    m = result["m"]
    alive = list(significant)
    for c in candidates:
        keep = np.ones(frame.shape[0], dtype=bool)
        keep[c["index"]] = False
        sub = frame.loc[keep].reset_index(drop=True)
        sw = None if weights is None else weights[keep] / np.mean(weights[keep])
        searcher = Searcher(sub, resp, model_terms, f_enter=f_enter, weights=sw, **replicate)
        alive = [sg for sg in alive if searcher.conditional_p([], sg.terms) * m < level]
        if not alive:
            break
    out: list[Term] = []
    for sg in alive:
        out += [t for t in sg.terms if t not in out]
    return out


def _search(
    frame: pd.DataFrame, mask: np.ndarray, outliers: list[dict[str, Any]], args: tuple
) -> dict[str, Any]:
    """Noise, missing-effect search and worst regions on the points of ``frame`` that are
    not ``outliers`` (the weights decided on those points)."""
    raw, resp, model, exclude, knots, lags, level, f_enter, replicate, weights = args
    n = frame.shape[0]
    keep = np.ones(n, dtype=bool)
    keep[[o["index"] for o in outliers]] = False
    kept_rows = mask.copy()
    kept_rows[np.flatnonzero(mask)[~keep]] = False
    if outliers:
        frame = frame.loc[keep].reset_index(drop=True)
    w, winfo = _weights(frame, model, replicate, weights, kept_rows)
    n_kept = int(keep.sum())
    sw = np.ones(n_kept) if w is None else np.sqrt(w)
    residuals = frame[resp].to_numpy(dtype=float) - model.predict(frame)

    searcher = Searcher(frame, resp, model.terms, f_enter=f_enter, weights=w, **replicate)
    p0 = searcher.p0
    noise2 = searcher.s2_pe0
    noise = math.sqrt(noise2) if noise2 is not None else None
    resid_var = searcher.rss0 / (n_kept - p0) if n_kept > p0 else float(np.var(searcher.y))
    sigma_max2 = noise2 if noise2 is not None else resid_var

    families = build_families(frame, resp, model.terms, exclude=exclude, knots=knots, lags=lags)
    m = max(sum(len(f.groups) for f in families), 1)
    results = [r for r in (searcher.search(f, sigma_max2) for f in families) if r is not None]
    frame = searcher.frame  # holds any lag state the search polished
    suggestions = _rank(frame, model, searcher, results, m, level, sigma_max2, set(raw.columns))

    factors = list(model.variables)
    lag_cols = [c for c in frame.columns if isinstance(c, str) and LAG_NAME.match(c)]
    roles = column_roles(frame, resp, factors, list(exclude) + lag_cols)
    covariates = list(dict.fromkeys(roles["numeric"] + roles["sweep"] + roles["category"]))
    worst = worst_regions(
        frame,
        residuals * sw,  # standardised to a point of average weight
        factors,
        noise if noise is not None else math.sqrt(resid_var),
        level,
        sigma_df=searcher.df_pe0 if noise is not None else n_kept - p0,
        colour=searcher.colour(residuals * sw),
    )
    return {
        "frame": frame,
        "searcher": searcher,
        "noise": noise,
        "suggestions": suggestions,
        "worst": worst,
        "m": m,
        "covariates": covariates,
        "weights": winfo,
    }


def _weights(frame, model, replicate, weights, data_mask):
    """Weights of the diagnosis's points by the rule of tunnelsid.model.weights, from the
    replicate groups of the model's terms."""
    from ..model.linear import replicate_group_vars, resolve_weights

    gv = replicate_group_vars(
        frame, model.terms, replicate["replicate_factors"], replicate["replicate_forced"]
    )
    groups = tsdata.replicate_groups(frame, gv, replicate["replicate_tolerance"]) if gv else None
    return resolve_weights(frame, model.response, weights, groups, data_mask)


def find_outliers(
    frame: pd.DataFrame,
    model: Model,
    level: float,
    data_rows: np.ndarray,
    residuals: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    extra: Sequence[Term] = (),
    source: Any = None,
) -> list[dict[str, Any]]:
    """Bad points of a point table: :func:`tunnelsid.model.stats.outlier_test` on the
    model's terms refitted to ``frame`` (externally studentised residuals, Bonferroni over
    the points at ``level``). Each: ``point`` (the table's point/step label or None),
    ``row`` (row of the data as given), ``residual`` (of the diagnosed model),
    ``studentised``, ``p_value``, and ``index`` (row of ``frame``); ``extra`` terms (the
    significant missing effects) join the model's in the refit; ``source``: the data as
    given, whose labels name the points. Time histories (runs of
    correlated samples) are not tested: [] for them."""
    from ..model import stats as mstats
    from .derived import run_slices

    if run_slices(frame) is not None:
        return []
    terms = list(model.terms) + [t for t in extra if t not in model.terms]
    X = design_matrix(terms, frame)
    y = frame[model.response].to_numpy(dtype=float)
    flagged = mstats.outlier_test(X, y, level=level, weights=weights)
    rows = [int(data_rows[f["row"]]) for f in flagged]
    labels = tsdata.point_labels(
        frame if source is None else source,
        rows if source is not None else [f["row"] for f in flagged],
    )
    return [
        {
            "point": lab,
            "row": int(data_rows[f["row"]]),
            "residual": float(residuals[f["row"]]),
            "studentised": f["studentised"],
            "p_value": f["p_value"],
            "index": int(f["row"]),
        }
        for f, lab in zip(flagged, labels, strict=True)
    ]


def outlier_text(outliers: Sequence[dict[str, Any]]) -> str:
    """``point 17 (row 16)`` ... for sentences."""
    return ", ".join(
        f"point {o['point']} (row {o['row']})" if o.get("point") is not None else f"row {o['row']}"
        for o in outliers
    )


def replicate_options(
    model: Model,
    replicate_factors: Sequence[str] | None = None,
    replicate_tolerance: float | dict[str, float] | None = None,
) -> dict[str, Any]:
    """The replicate-group settings of a diagnosis: the user's, else those the model was
    fitted with (``model.info``: factors named, factors a MOF fit searched, tolerance)."""
    info = model.info or {}
    named = replicate_factors
    if named is None and info.get("replicate_factors_named") is not None:
        named = list(info["replicate_factors_named"])
    tol = replicate_tolerance
    if tol is None:
        tol = info.get("replicate_tolerance")
    return {
        "replicate_factors": None if named is None else list(named),
        "replicate_forced": list(info.get("replicate_forced") or []),
        "replicate_tolerance": tol,
    }


def _confirmation_after(
    frame: pd.DataFrame, model: Model, held_out: pd.DataFrame, suggestions: Sequence[Suggestion]
) -> None:
    """Each suggestion's ``confirmation_rms_after``: the model refitted on the fitted points
    with the suggestion's terms, evaluated at the confirmation points (None where they lack
    a column the terms need, e.g. a lag state derived from time histories); the refit is
    :meth:`Diagnosis.refit`'s, so adding the suggestion gives exactly this error."""
    for s in suggestions:
        terms = list(model.terms) + [t for t in s.terms if t not in model.terms]
        needed = [model.response, *term_variables(terms)]
        if any(c not in held_out.columns for c in needed):
            continue
        rows = held_out[np.all(np.isfinite(held_out[needed].to_numpy(dtype=float)), axis=1)]
        if rows.empty:
            continue
        try:
            refit = refit_with(frame, model, s.terms, exclude_nonfinite=True)
        except BadInput:
            continue
        e = rows[model.response].to_numpy(dtype=float) - refit.predict(rows)
        s.confirmation_rms_after = float(np.sqrt(np.mean(e**2)))


def _lack_of_fit(s: Searcher) -> dict[str, Any] | None:
    """F = (SS_lof / df_lof) / (SS_pe / df_pe), SS_lof = RSS - SS_pe, for the model's terms."""
    if s.s2_pe0 is None:
        return None
    df_lof = s.n - s.p0 - s.df_pe0
    if df_lof <= 0:
        return None
    ss_lof = max(s.rss0 - s.ss_pe0, 0.0)
    F = (ss_lof / df_lof) / s.s2_pe0
    return {
        "F": float(F),
        "p": float(stats.f.sf(F, df_lof, s.df_pe0)),
        "df_lof": int(df_lof),
        "df_pe": int(s.df_pe0),
        "ss_lof": float(ss_lof),
        "ss_pe": float(s.ss_pe0),
    }


#: Effects in the model's own factor space.
FACTOR_KINDS = ("order", "interaction", "break", "break_coupling")
#: Effects of other recorded columns (sweep direction, time, temperatures, blocks). In a
#: randomised run order these correlate with the factors (a point at high alpha is mostly
#: approached from below, so the sweep direction is a step function of alpha), so they can
#: stand in for missing factor-space structure; they are tested given the significant
#: factor-space effects and flagged only for what those cannot explain.
COVARIATE_KINDS = ("covariate", "sweep", "category")


def _factor_space_terms(rows, m: int, level: float, n_free: int) -> list[Term]:
    """Terms of every factor-space effect significant on its own, best PSE first, while
    at least 10 residual degrees of freedom remain (``n_free`` = points - model terms).

    Covariate effects are tested given all of them: a covariate that correlates with the
    factors must not be credited with structure the factors themselves explain.
    """
    terms: list[Term] = []
    for _, r in rows:
        p = r.p_first if r.p_first is not None else r.p_single
        if r.family.kind not in FACTOR_KINDS or p * m >= level:
            continue
        new = [t for t in r.terms if t not in terms]
        if len(terms) + len(new) > n_free - 10:
            break
        terms += new
    return terms


def _flexible_factor_basis(frame: pd.DataFrame, model: Model) -> list[Term]:
    """A smooth-function basis in the model's design factors, beyond the model's terms.

    Per factor: the next power of the factor and slope breaks at its quartiles. A covariate
    effect is credited only with what this basis cannot explain, i.e. with a dependence on
    the covariate at the same factor values, not with the factors' own missing shape.
    """
    from ..terms import polynomial_terms
    from .search import hinge

    out: list[Term] = []
    set_factors = set(tsdata.design_factors(frame, model.variables))
    factors = [
        v for v in model.variables if v in set_factors or tsdata.variable_role(frame, v) == "factor"
    ]
    for f in factors:
        x = frame[f].to_numpy(dtype=float)
        if np.unique(x).size < 5:
            continue
        order = max((t.power_of(f) for t in model.terms), default=0)
        out.append(parse_terms(f"{f}^{order + 1}")[0])
        for q in np.quantile(x, [0.25, 0.5, 0.75]):
            out.append(hinge(f, float(q), +1, 1))
    # and every product of the factors one order above the model's (the interactions a
    # covariate times a factor product could otherwise stand in for)
    degree = max(
        (t.degree for t in model.terms if not any(f.is_hinge for f in t.factors)), default=1
    )
    out += [t for t in polynomial_terms(factors, degree + 1) if t.degree == degree + 1]
    return out


def _aliases(
    frame: pd.DataFrame, variables: Sequence[str], skip: set[str], threshold: float = 0.95
) -> list[tuple[str, float]]:
    """Recorded covariates almost collinear (|r| > threshold) with a suggestion's covariates.

    Time, temperatures and run order all rise together through a test: a drift found in one
    may be any of them, and the suggestion says so instead of picking one silently.
    """
    roles = column_roles(frame, "", [], [])
    candidates = [c for c in roles["numeric"] if c not in skip and c not in variables]
    out: list[tuple[str, float]] = []
    for v in variables:
        if v in skip or v not in frame.columns:
            continue
        x = frame[v].to_numpy(dtype=float)
        if np.ptp(x) == 0:
            continue
        for c in candidates:
            y = frame[c].to_numpy(dtype=float)
            if np.ptp(y) == 0:
                continue
            rho = float(np.corrcoef(x, y)[0, 1])
            if abs(rho) > threshold and c not in (a for a, _ in out):
                out.append((c, rho))
    return out


def _rank(frame, model, searcher, results, m, level, sigma_max2, recorded) -> list[Suggestion]:
    """Order by PSE; test each effect given the better-ranked significant ones."""
    n, p0 = searcher.n, searcher.p0
    seen: set[frozenset] = set()
    rows = []
    for r in results:
        key = frozenset(r.terms)
        if key in seen:
            continue
        seen.add(key)
        pse = r.rss / n + 2.0 * sigma_max2 * (p0 + r.q + r.knots) / n
        rows.append((pse, r))
    rows.sort(key=lambda row: row[0])
    factor_terms = _factor_space_terms(rows, m, level, n - p0)
    factor_terms += [
        t
        for t in _flexible_factor_basis(frame, model)
        if t not in factor_terms and t not in model.terms
    ][: max(0, n - p0 - len(factor_terms) - 15)]
    accepted: list[Term] = []
    tested = []
    for pse, r in rows:
        first = r.first_terms or r.terms
        p_first = r.p_first if r.p_first is not None else r.p_single
        given = list(accepted)
        if r.family.kind in COVARIATE_KINDS:
            given += [t for t in factor_terms if t not in given]
        p_single = p_first if not given else searcher.conditional_p(given, first)
        p_adj = min(1.0, p_single * m)
        significant = p_adj < level
        if significant:
            accepted += [t for t in r.terms if t not in accepted]
        tested.append((not significant, pse, r, p_single, p_adj))
    tested.sort(key=lambda row: (row[0], row[1]))
    out = []
    for i, (not_sig, pse, r, p_single, p_adj) in enumerate(tested, start=1):
        effect, why = describe(r)
        variables = list(dict.fromkeys(source_column(v, recorded) for v in term_variables(r.terms)))
        aliases: list[tuple[str, float]] = []
        if r.family.kind in COVARIATE_KINDS:
            aliases = _aliases(frame, variables, set(model.variables) | {model.response})
            if aliases:
                names = ", ".join(f"{c} (r = {rho:+.2f})" for c, rho in aliases)
                why = f"{why}; in this test it cannot be told apart from {names}"
        val = searcher.press_rms(r.terms)
        out.append(
            Suggestion(
                id=f"s{i}",
                effect=effect,
                explanation=why,
                kind=r.family.kind,
                variables=variables,
                terms=list(r.terms),
                rms_after=float(np.sqrt(r.rss / n)),
                pse_after=float(pse),
                p_value=float(p_adj),
                significant=not not_sig,
                p_single=float(p_single),
                F=float(r.F),
                df=(r.df_num, r.df_den),
                test_against=r.denominator,
                explained=float(1.0 - r.rss / searcher.rss0) if searcher.rss0 > 0 else 0.0,
                validation_rms_after=val,
                knot=r.knot,
                aliases=[c for c, _ in aliases],
            )
        )
    return out


def source_column(name: str, recorded: set[str]) -> str:
    """The data column a derived state comes from: ``alpha_dot_lag200ms`` -> ``alpha_dot``
    (or ``alpha`` when the rate itself was derived); other names are their own source."""
    m = LAG_NAME.match(name)
    if m:
        name = f"{m.group('x')}_dot"
    if name not in recorded and name.endswith("_dot") and name[:-4] in recorded:
        return name[:-4]
    return name


# --------------------------------------------------------------------------------------
# regions where the error exceeds the noise


def worst_regions(
    frame: pd.DataFrame,
    residuals: np.ndarray,
    factors: Sequence[str],
    sigma: float,
    level: float = 0.01,
    max_regions: int = 6,
    sigma_df: int | None = None,
    colour: float = 1.0,
) -> list[dict[str, Any]]:
    """Boxes of the factor space whose rms residual exceeds the noise.

    Each factor's range is cut into 1-2-5 bins (and each pair of factors into a grid); a
    box with n_b >= 3 points is flagged when sum(e^2)/sigma^2 > chi2_{n_b} at ``level``
    Bonferroni-corrected over all boxes (with an estimated sigma of ``sigma_df`` degrees of
    freedom, (sum(e^2)/n_b)/sigma^2 > F_{n_b, sigma_df} instead; ``colour`` > 1, the
    long-run variance ratio of coloured residuals, divides the degrees of freedom n_b). A box
    stays flagged only when it also is with its largest residual left out (no region is
    named for one point: bad points are the outlier test's). Returns the flagged
    boxes, worst rms first:
    ``[{"where": {"alpha": [12, 16]}, "rms": ..., "ratio": rms/sigma, "n_points": ...}]``.
    """
    if not sigma or sigma <= 0 or not factors:
        return []
    e = np.asarray(residuals, dtype=float)
    n = e.size
    cuts = {}
    for x in factors:
        v = frame[x].to_numpy(dtype=float)
        nb = int(np.clip(round(n / 12), 3, 8))
        cuts[x] = (v, _edges(v, nb))
    span = {x: (float(np.min(cuts[x][0])), float(np.max(cuts[x][0]))) for x in factors}
    boxes = []
    for x in factors:
        v, edges = cuts[x]
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            boxes.append(({x: [a, b]}, _in(v, a, b, edges)))
    fl = list(factors)
    for i, x in enumerate(fl):
        for z in fl[i + 1 :]:
            vx, ex = cuts[x][0], _edges(cuts[x][0], 4)
            vz, ez = cuts[z][0], _edges(cuts[z][0], 4)
            for a, b in zip(ex[:-1], ex[1:], strict=True):
                for c, d in zip(ez[:-1], ez[1:], strict=True):
                    boxes.append(({x: [a, b], z: [c, d]}, _in(vx, a, b, ex) & _in(vz, c, d, ez)))
    boxes = [(w, m) for w, m in boxes if m.sum() >= 3]
    if not boxes:
        return []

    def box_p(ss: float, nb: int) -> float:
        nb_eff = max(nb / colour, 1.0)  # coloured residuals: sum(e^2)/sigma^2 ~ c chi2(n/c)
        if sigma_df:
            return float(stats.f.sf(ss / nb / sigma**2, nb_eff, sigma_df)) * len(boxes)
        return float(stats.chi2.sf(ss / sigma**2 / colour, nb_eff)) * len(boxes)

    out = []
    for where, m in boxes:
        nb = int(m.sum())
        e2 = e[m] ** 2
        ss = float(np.sum(e2))
        p = box_p(ss, nb)
        # not driven by one point: still flagged with its largest residual left out
        if p < level and box_p(ss - float(np.max(e2)), nb - 1) < level:
            r = math.sqrt(ss / nb)
            out.append(
                {
                    "where": {
                        k: [max(float(a), span[k][0]), min(float(b), span[k][1])]
                        for k, (a, b) in where.items()
                    },
                    "rms": r,
                    "ratio": r / sigma,
                    "n_points": nb,
                    "p_value": min(p, 1.0),
                }
            )
    out.sort(key=lambda w: -w["rms"])
    return out[:max_regions]


def _edges(v: np.ndarray, nb: int) -> np.ndarray:
    lo, hi = float(np.min(v)), float(np.max(v))
    if hi <= lo:
        return np.array([lo, hi])
    step = nice_step(hi - lo, nb)
    a = math.floor(lo / step + 1e-9) * step
    b = math.ceil(hi / step - 1e-9) * step
    return np.round(np.arange(a, b + step / 2, step), 10)


def _in(v: np.ndarray, a: float, b: float, edges: np.ndarray) -> np.ndarray:
    last = b >= edges[-1] - 1e-12
    return (v >= a) & ((v <= b) if last else (v < b))


def region_text(where: dict[str, Sequence[float]]) -> str:
    return ", ".join(f"{k} {format_number(a)} .. {format_number(b)}" for k, (a, b) in where.items())


# --------------------------------------------------------------------------------------
# --add items for `tunnelsid fit --add`

_ID = re.compile(r"^s\d+$", re.IGNORECASE)


def expand_additions(
    data: Any, model: Any, items: Iterable[str], *, diagnosis: Diagnosis | None = None
) -> list[Term]:
    """Resolve ``--add`` items to the terms to add to ``model``.

    Each item is a suggestion id (``s1``), an effect name (``"sideslip/alpha coupling"``,
    matched case-insensitively, also by its leading words such as ``"stall break"``) or a
    comma-separated term list (``"alpha*beta,alpha^2*beta"``). Ids and names run
    :func:`diagnose` on ``data`` and ``model`` once (or use ``diagnosis``). Terms already in
    the model, or given twice, are dropped.
    """
    model = as_model(model)
    frame = None
    out: list[Term] = []
    for raw in items:
        item = str(raw).strip()
        if not item:
            raise BadInput("--add: empty item")
        terms: list[Term] | None = None
        if not _ID.match(item):
            try:
                terms = parse_terms(item)
            except BadInput:
                terms = None
            if terms is not None:
                frame = frame if frame is not None else as_frame(data)
                missing = [v for v in term_variables(terms) if v not in frame.columns]
                if missing:
                    raise BadInput(f"--add {item!r}: data has no column {missing[0]!r}")
        if terms is None:
            if diagnosis is None:
                diagnosis = diagnose(data, model)
            terms = diagnosis.suggestion(item).terms
            frame = frame if frame is not None else as_frame(data)
            derived = [v for v in term_variables(terms) if v not in frame.columns]
            if derived:
                raise BadInput(
                    f"--add {item!r}: its terms use {', '.join(derived)}, derived from the time"
                    " histories and not in the data; refit with `tunnelsid diagnose DATA"
                    f" --model MODEL.json --add {item} -o NEW.json` (or Diagnosis.add)"
                )
        for t in terms:
            if t not in model.terms and t not in out:
                out.append(t)
    return out


def _match_suggestion(suggestions: Sequence[Suggestion], key: str) -> Suggestion | None:
    k = " ".join(key.lower().split())
    for s in suggestions:
        if s.id.lower() == k:
            return s
    for s in suggestions:
        if s.effect.lower() == k:
            return s
    for s in suggestions:
        e = s.effect.lower()
        if e.startswith(k) or e.split(":")[0].strip() == k:
            return s
    return None


# --------------------------------------------------------------------------------------
# inputs


def as_model(model: Any) -> Model:
    """A Model from a Model, its JSON dict, a JSON string or a path."""
    if isinstance(model, Model):
        return model
    if isinstance(model, (dict, str, os.PathLike)):
        return Model.from_json(model)
    raise BadInput(f"model: expected a Model, a JSON dict or a path, got {type(model).__name__}")


def as_frame(data: Any) -> pd.DataFrame:
    """A point table as a DataFrame; dynamic (run, time) Datasets are flattened to rows.

    A dynamic Dataset becomes one row per (run, time) sample with ``run`` and ``time``
    columns, as the CONVENTIONS dynamic CSV form.
    """
    if isinstance(data, pd.DataFrame):
        return data.reset_index(drop=True)
    ds = tsdata.load(data) if not isinstance(data, xr.Dataset) else data
    if "point" in ds.dims:
        return tsdata.to_frame(ds)
    if "time" in ds.dims:
        keep = [k for k, v in ds.data_vars.items() if set(v.dims) <= set(ds.dims) and v.ndim]
        df = ds[keep].to_dataframe().reset_index()
        return df
    raise BadInput(f"data: expected a point dimension or (run, time), got dims {dict(ds.sizes)}")
