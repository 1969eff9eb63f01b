"""tunnelsid: wind-tunnel campaigns from test matrix to aerodynamic database.

import tunnelsid as ts
model = ts.fit("points.csv", response="CL", factors=["alpha", "beta"], max_order=3)
d = ts.diagnose("points.csv", model)
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

from .data import load  # noqa: E402
from .errors import BadInput, RigFault, SafetyAbort  # noqa: E402
from .model import Model, fit  # noqa: E402

__all__ = [
    "BadInput",
    "Model",
    "RigFault",
    "SafetyAbort",
    "__version__",
    "design",
    "diagnose",
    "fit",
    "improve",
    "indicial",
    "load",
]


def design(spec: Any, **options: Any):
    """Build a test matrix from a design spec (dict, TOML text or path). See tunnelsid.design."""
    from .design import design as _design

    return _design(spec, **options)


def diagnose(data: Any, model: Any, **options: Any):
    """Compare a model with measurements and rank the missing effects. See tunnelsid.diagnose."""
    from .diagnose import diagnose as _diagnose

    return _diagnose(data, model, **options)


def improve(data: Any, model: Any, **options: Any):
    """The diagnosis loop: add significant missing effects while the validation error falls
    (confirmation error when there are confirmation points). See tunnelsid.diagnose.loop."""
    from .diagnose import improve as _improve

    return _improve(data, model, **options)


def indicial(data: Any, response: str, **options: Any):
    """Identify an indicial-function unsteady model. See tunnelsid.model.indicial."""
    from .model.indicial_identify import identify

    return identify(data, response=response, **options)
