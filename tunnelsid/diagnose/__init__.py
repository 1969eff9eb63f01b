"""Diagnosis: where the model fails, which physical effect is missing, and the model history.

``diagnose(data, model) -> Diagnosis`` compares the model with the measurements (residuals,
noise from replicates, lack of fit against pure error, the worst regions of the factor space)
and ranks the missing effects found by the search in :mod:`tunnelsid.diagnose.search`.
``Diagnosis.add("s1")`` refits with a suggestion; ``expand_additions`` resolves the items of
``tunnelsid fit --add``.
"""

from __future__ import annotations

from .core import (
    Diagnosis,
    Suggestion,
    as_frame,
    as_model,
    diagnose,
    expand_additions,
    history_rows,
    refit_with,
    version_entry,
    worst_regions,
)

__all__ = [
    "Diagnosis",
    "Suggestion",
    "as_frame",
    "as_model",
    "diagnose",
    "expand_additions",
    "history_rows",
    "refit_with",
    "version_entry",
    "worst_regions",
]
