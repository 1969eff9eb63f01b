"""Model versions: the history a refitted model carries, and the one refit that extends it.

``model.history`` lists the earlier versions, oldest first; each row is a
:func:`version_entry`: ``label, terms, n_terms, rms_fit, pse, press_rms, validation_rms,
lack_of_fit_p, noise_sigma, confirmation_rms`` (``press_rms = validation_rms =
sqrt(PRESS / N)``; ``confirmation_rms`` the rms error at the held-out confirmation points;
None where unknown). :func:`refit_with` is how a model gains terms (``tunnelsid fit --add``,
``Diagnosis.add``); the report draws :func:`history_rows`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from ..terms import Term
from ..validate import finite_or_none
from .linear import Model, fit_terms


def version_entry(model: Model, label: str | None = None) -> dict[str, Any]:
    """One row of the model history: label, terms, rms_fit, PSE, validation rms, LOF p.

    Without ``label``: the model's ``info["label"]``, else ``start`` for a model without
    history, else ``v<n>`` (n = its version number).
    """
    press_rms = None
    if model.press is not None and model.n_points > 0:
        press_rms = finite_or_none(math.sqrt(model.press / model.n_points))
    lof = model.lack_of_fit or {}
    if label is None:
        label = model.info.get("label") or ("start" if not model.history else None)
        label = label or f"v{len(model.history) + 1}"
    return {
        "label": str(label),
        "terms": [str(t) for t in model.terms],
        "n_terms": len(model.terms),
        "rms_fit": finite_or_none(model.rms_fit),
        "pse": finite_or_none(model.pse),
        "press_rms": press_rms,
        "validation_rms": press_rms,
        "lack_of_fit_p": finite_or_none(lof.get("p")),
        "noise_sigma": finite_or_none(model.noise_sigma),
        "confirmation_rms": finite_or_none((model.confirmation or {}).get("rms")),
    }


def history_rows(model: Model) -> list[dict[str, Any]]:
    """``model.history`` followed by the model's own entry (oldest first)."""
    return [dict(h) for h in model.history] + [version_entry(model)]


def refit_with(
    data: Any,
    base: Model,
    additions: Sequence[Term],
    *,
    label: str | None = None,
    source: str | None = None,
    exclude_nonfinite: bool = False,
) -> Model:
    """Least squares on ``base.terms + additions``; the result's history ends with ``base``.

    The refit keeps the base's replicate rule (the factors named or searched, the
    tolerance; groups follow the terms, so an added factor splits them) and its noise
    bound on PSE when that came from the noise (replicates, a given sigma), not from the
    base's own residual.
    ``info["label"]`` is ``label`` or ``+ <added terms>``; ``info["added_terms"]`` lists
    them and ``info["added_from"]`` holds ``source`` (e.g. the suggestion id).
    """
    added = [t for t in additions if t not in base.terms]
    keep_bound = base.info.get("sigma_max2_source") not in (None, "residual")
    new = fit_terms(
        data,
        base.response,
        list(base.terms) + added,
        exclude_nonfinite=exclude_nonfinite,
        sigma_max2=base.info.get("sigma_max2") if keep_bound else None,
        method="least squares (base + additions)",
        replicate_factors=base.info.get("replicate_factors_named"),
        replicate_tolerance=base.info.get("replicate_tolerance"),
        replicate_forced=base.info.get("replicate_forced") or (),
    )
    new.history = history_rows(base)
    names = [str(t) for t in added]
    new.info["label"] = label or ("+ " + ", ".join(names) if names else "refit")
    new.info["added_terms"] = names
    if source:
        new.info["added_from"] = source
    return new
