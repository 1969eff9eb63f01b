"""Diagnosis: where the model fails and which physical effect is missing.

``diagnose(data, model) -> Diagnosis`` compares the model with the measurements (residuals,
noise from replicates, lack of fit against pure error, the worst regions of the factor space)
and ranks the missing effects found by the search in :mod:`tunnelsid.diagnose.search`:

- higher orders of each model factor; interactions of two and three factors;
- breaks: hinge terms ``max(x-c,0)^k`` / ``max(c-x,0)^k`` with the knot c scanned over each
  factor's range and refined; a factor's derivative changing past a break in another
  (``beta*max(alpha-c,0)``);
- every other numeric column (qbar, mach, time, temperatures, any covariate) alone, squared,
  with its own breaks and multiplying each model term;
- the sweep direction as an offset, multiplying each model term and past a break;
- labels (block, run, configuration, any integer column of 3-12 levels) as offsets and
  level-dependent slopes, in the term syntax via ``v, max(v-l_2,0), ...`` (see search);
- time histories (a ``time`` column, runs by ``run``): the rate ``<x>_dot`` and first-order
  lag states ``<x>_dot_lag<N>ms`` with the time constant scanned and refined
  (:mod:`tunnelsid.diagnose.derived`).

``Diagnosis.add("s1")`` refits with a suggestion (the model's history extended, see
:mod:`tunnelsid.model.history`); ``expand_additions`` resolves the items of
``tunnelsid fit --add``; ``tunnelsid.report.write_diagnosis(d, path)`` writes its report.
``improve(data, model)`` is the diagnosis loop (add the best significant suggestion while
the validation error falls; ``tunnelsid fit --improve``). Confirmation points (held out of
every fit) are judged in :mod:`tunnelsid.diagnose.confirmation`.
"""

from __future__ import annotations

from .._stage import make_callable
from .core import (
    Diagnosis,
    Suggestion,
    as_frame,
    as_model,
    diagnose,
    expand_additions,
    worst_regions,
)
from .derived import derive_columns
from .loop import Improvement, improve

__all__ = [
    "Diagnosis",
    "Improvement",
    "Suggestion",
    "as_frame",
    "as_model",
    "derive_columns",
    "diagnose",
    "expand_additions",
    "improve",
    "worst_regions",
]

make_callable(__name__, diagnose)  # ts.diagnose(data, model) after `import tunnelsid.diagnose`
