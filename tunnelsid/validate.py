"""Validation of values read from TOML files (rig files, campaign files, grids).

Each check raises :class:`BadInput` with ``where`` (file and field) in a one-line message.
"""

from __future__ import annotations

import math
from typing import Any

from .errors import BadInput


def number(v: Any, where: str, *, positive: bool = False, nonneg: bool = False) -> float:
    """A finite number (not a bool), optionally > 0 or >= 0."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise BadInput(f"{where}: expected a number, got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise BadInput(f"{where}: expected a finite number, got {v!r}")
    if positive and x <= 0:
        raise BadInput(f"{where}: must be > 0, got {v!r}")
    if nonneg and x < 0:
        raise BadInput(f"{where}: must be >= 0, got {v!r}")
    return x


def integer(v: Any, where: str, *, minimum: int | None = None) -> int:
    """An integer (not a bool), optionally >= ``minimum``."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise BadInput(f"{where}: expected an integer, got {v!r}")
    if minimum is not None and v < minimum:
        raise BadInput(f"{where}: must be >= {minimum}, got {v}")
    return int(v)
