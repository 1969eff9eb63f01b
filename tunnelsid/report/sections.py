"""Report sections for diagnoses, models and model histories."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..data import NO_REPLICATES
from . import figures
from .html import Section, esc, fmt, write_report


def suggestions_table(diagnosis: Any) -> pd.DataFrame:
    """The ranked missing effects as a table (one row per suggestion)."""
    rows = []
    for s in diagnosis.suggestions:
        rows.append(
            {
                "id": s.id,
                "effect": s.effect,
                "why": s.explanation,
                "terms": ", ".join(str(t) for t in s.terms),
                "rms after": s.rms_after,
                "PSE after": s.pse_after,
                "validation rms after": s.validation_rms_after,
                "p (corrected)": s.p_value,
                "significant": s.significant,
            }
        )
    cols = [
        "id",
        "effect",
        "why",
        "terms",
        "rms after",
        "PSE after",
        "validation rms after",
        "p (corrected)",
        "significant",
    ]
    return pd.DataFrame(rows, columns=cols)


def _suggestions_html(diagnosis: Any) -> str:
    table = suggestions_table(diagnosis)
    head = "".join(f"<th>{esc(c)}</th>" for c in table.columns)
    body = []
    for s, (_, row) in zip(diagnosis.suggestions, table.iterrows(), strict=True):
        cls = ' class="significant"' if s.significant else ""
        cells = "".join(f"<td>{esc(fmt(v))}</td>" for v in row.tolist())
        body.append(f"<tr{cls}>{cells}</tr>")
    return (
        f'<table class="data"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table>'
    )


def _pairs(diagnosis: Any, limit: int = 3) -> list[tuple[str, str]]:
    """Factor pairs for residual maps: model factor pairs, then (factor, suggested variable)."""
    factors = [f for f in diagnosis.factors if f in diagnosis.frame.columns]
    pairs = [(a, b) for i, a in enumerate(factors) for b in factors[i + 1 :]]
    for s in [s for s in diagnosis.suggestions if s.significant][:2]:
        for v in s.variables:
            if v not in factors and v in diagnosis.frame.columns and factors:
                pairs.append((factors[0], v))
    for w in diagnosis.worst:
        keys = list(w["where"])
        if len(keys) == 2 and tuple(keys) not in pairs and tuple(keys[::-1]) not in pairs:
            pairs.insert(0, (keys[0], keys[1]))
    return list(dict.fromkeys(pairs))[:limit]


def diagnosis_section(
    diagnosis: Any,
    *,
    title: str | None = None,
    slice_vars: Sequence[str] | None = None,
    fixed: Mapping[str, float] | None = None,
) -> Section:
    """Everything of a diagnosis: statement, statistics, worst regions, the suggestion table,
    measured vs predicted, residuals vs each variable, residual maps, and the model over a
    slice (``slice_vars``: one or two factors, default the two with most levels; ``fixed``:
    values of the other variables, default their most common level or median)."""
    d = diagnosis
    s = Section(title or f"Diagnosis of {d.response}", anchor="diagnosis")
    s.add_html(f'<p class="statement">{esc(d.statement)}</p>')
    lof = d.lack_of_fit or {}
    stats = pd.DataFrame(
        [
            ("points", d.frame.shape[0]),
            ("model terms", ", ".join(str(t) for t in d.model.terms)),
            ("rms residual", d.rms_residual),
            (
                "noise sigma (replicates)",
                d.noise_sigma if d.noise_sigma is not None else NO_REPLICATES,
            ),
            ("outliers set aside", len(d.outliers)),
            ("lack of fit F", lof.get("F")),
            ("lack of fit p", lof.get("p")),
            ("candidate groups searched", d.n_candidates),
            ("family-wise level", d.level),
            *_confirmation_rows(d.confirmation),
        ],
        columns=["quantity", "value"],
    )
    s.add_table(stats)
    if d.confirmation and d.held_out is not None:
        _add_confirmation(s, d.model, d.held_out, d.confirmation)
    s.add_html("<h3>Missing effects, best first</h3>")
    if d.suggestions:
        s.add_html(_suggestions_html(d))
    else:
        s.add_text("No candidate effect reduced the error.")
    s.add_html("<h3>Where the error exceeds the noise</h3>")
    if d.worst:
        worst = pd.DataFrame(
            [
                {
                    "region": ", ".join(
                        f"{k} {fmt(a)} .. {fmt(b)}" for k, (a, b) in w["where"].items()
                    ),
                    "rms": w["rms"],
                    "x noise": w["ratio"],
                    "points": w["n_points"],
                }
                for w in d.worst
            ]
        )
        s.add_table(worst)
    else:
        s.add_text("No region of the factor space has an error above the noise.")
    if d.outliers:
        s.add_html("<h3>Outliers (set aside in the tests; red crosses in the figures)</h3>")
        s.add_table(
            pd.DataFrame(
                [
                    {
                        "point": o.get("point"),
                        "row": o["row"],
                        "residual": o["residual"],
                        "studentised": o["studentised"],
                        "p (Bonferroni)": o["p_value"],
                    }
                    for o in d.outliers
                ]
            )
        )
    bad = [o["index"] for o in d.outliers]
    y = d.frame[d.response].to_numpy(dtype=float)
    s.add_figure(
        figures.measured_vs_predicted(y, d.predicted, d.response, d.noise_sigma, outliers=bad)
    )
    variables = list(dict.fromkeys(list(d.factors) + list(d.covariates)))
    s.add_figure(
        figures.residuals_vs(
            d.frame, d.residuals, variables, d.noise_sigma, response=d.response, outliers=bad
        )
    )
    for x, z in _pairs(d):
        s.add_figure(figures.residual_map(d.frame, d.residuals, x, z, d.worst, response=d.response))
    if d.factors:
        s.add_figure(_slice(d.model, d.frame, fixed, slice_vars))
    return s


def _slice(
    model: Any,
    frame: pd.DataFrame,
    fixed: Mapping[str, float] | None = None,
    slice_vars: Sequence[str] | None = None,
):
    if slice_vars:
        missing = [v for v in slice_vars if v not in frame.columns]
        if missing or not 1 <= len(slice_vars) <= 2:
            from ..errors import BadInput

            raise BadInput(f"slice {list(slice_vars)!r}: expected one or two data columns")
        x, z = slice_vars[0], (slice_vars[1] if len(slice_vars) > 1 else None)
        return figures.model_slice(model, frame, x, z, fixed)
    factors = [v for v in model.variables if v in frame.columns]
    spread = sorted(factors, key=lambda v: -np.unique(frame[v].to_numpy()).size)
    x = spread[0]
    z = spread[1] if len(spread) > 1 and np.unique(frame[spread[1]]).size >= 3 else None
    return figures.model_slice(model, frame, x, z, fixed)


def model_section(
    model: Any,
    data: Any = None,
    *,
    title: str | None = None,
    fixed: Mapping[str, float] | None = None,
    slice_vars: Sequence[str] | None = None,
) -> Section:
    """A model's coefficient table and statistics; with data, the model over a slice with
    the points on it (see :func:`diagnosis_section`) and measured vs predicted."""
    s = Section(title or f"Model of {model.response}")
    coef = pd.DataFrame(
        {
            "term": [str(t) for t in model.terms],
            "coefficient": list(model.coefficients),
            "std error": list(model.std_errors),
        }
    )
    s.add_text(
        f"{len(model.terms)} terms on {model.n_points} points: rms fit {fmt(model.rms_fit)},"
        f" PSE {fmt(model.pse)}, R^2 {fmt(model.r2, 6)}, noise sigma {fmt(model.noise_sigma)}."
    )
    s.add_table(coef)
    held_out = None
    if data is not None:
        from ..data import split_confirmation, to_frame

        frame, held_out = split_confirmation(to_frame(data))
        if held_out is not None and (model.confirmation or {}).get("source") == "table":
            held_out = None  # the model was judged on a user's table, not on these
    if model.confirmation:
        _add_confirmation(s, model, held_out, model.confirmation)
    if data is not None:
        missing = [v for v in [model.response, *model.variables] if v not in frame.columns]
        if not missing:
            s.add_figure(_slice(model, frame, fixed, slice_vars))
            s.add_figure(
                figures.measured_vs_predicted(
                    frame[model.response].to_numpy(dtype=float),
                    model.predict(frame),
                    model.response,
                    model.noise_sigma,
                )
            )
    return s


def history_section(
    history: Any, *, noise_sigma: float | None = None, title: str = "Model history"
) -> Section:
    """The error-history chart and table over model versions (a Model or its history rows)."""
    if hasattr(history, "terms") and hasattr(history, "history"):
        from ..model.history import history_rows

        if noise_sigma is None:
            noise_sigma = history.noise_sigma
        history = history_rows(history)
    rows: Sequence[Mapping[str, Any]] = list(history)
    s = Section(title, anchor="history")
    s.add_figure(figures.history_figure(rows, noise_sigma))
    table = pd.DataFrame(
        [
            {
                "version": h.get("label"),
                "terms": len(h.get("terms") or []),
                "rms fit": h.get("rms_fit"),
                "PSE": h.get("pse"),
                "validation rms": h.get("press_rms", h.get("validation_rms")),
                "lack-of-fit p": h.get("lack_of_fit_p"),
                "noise sigma": h.get("noise_sigma"),
                "confirmation rms": h.get("confirmation_rms"),
            }
            for h in rows
        ]
    )
    s.add_table(table)
    return s


def write_diagnosis(
    diagnosis: Any,
    path: str | os.PathLike,
    *,
    title: str | None = None,
    slice_vars: Sequence[str] | None = None,
    fixed: dict[str, float] | None = None,
) -> Path:
    """The self-contained HTML report of one ``Diagnosis``: its section, and the model
    history when the model has earlier versions. ``slice_vars``/``fixed``: the model-surface
    slice (see :func:`diagnosis_section`)."""
    sections = [diagnosis_section(diagnosis, slice_vars=slice_vars, fixed=fixed)]
    if len(diagnosis.history) > 1:
        sections.append(history_section(diagnosis.history, noise_sigma=diagnosis.noise_sigma))
    return write_report(
        path, title=title or f"tunnelsid diagnosis of {diagnosis.response}", sections=sections
    )


def _confirmation_rows(c: Mapping[str, Any] | None) -> list[tuple[str, Any]]:
    if not c or not c.get("n"):
        return []
    return [
        ("confirmation points (never fitted)", c["n"]),
        ("confirmation rms error", c["rms"]),
        ("rms error the 95 % intervals claim", c["expected_rms"]),
        ("inside their 95 % prediction intervals", f"{100 * c['coverage_95']:.0f} %"),
        ("joint test p (errors within the intervals)", c["p_value"]),
        ("coverage test p (binomial)", c["p_coverage"]),
        ("fails between the tested points", bool(c["fails_between_points"])),
    ]


def _add_confirmation(
    s: Section, model: Any, held_out: pd.DataFrame | None, c: Mapping[str, Any]
) -> None:
    """The confirmation statement, the points outside their intervals and, with the held-out
    rows, measured vs model with every point's 95 % prediction interval."""
    from ..model.linear import confirmation_line

    s.add_html("<h3>Between the tested points: confirmation</h3>")
    s.add_html(f'<p class="statement">{esc(c.get("statement") or confirmation_line(dict(c)))}</p>')
    if c.get("outside"):
        s.add_table(
            pd.DataFrame(
                [
                    {
                        "point": o.get("point"),
                        "where": ", ".join(f"{k} {fmt(v)}" for k, v in o["where"].items()),
                        "error": o["error"],
                        "error / s_pred": o["z"],
                    }
                    for o in c["outside"]
                ]
            )
        )
    if held_out is not None:
        from ..errors import BadInput
        from ..model.confirmation import confirmation_errors

        try:
            errors = confirmation_errors(model, held_out)
        except BadInput:  # the held-out rows lack a column this model needs: no figure
            return
        if len(errors):
            s.add_figure(figures.confirmation_figure(errors, model.response))
