"""Data reduction: balance bridges to loads, tares, moment transfer, axes, coefficients.

``reduce_points(raw_samples, config, zeros=..., tare=...) -> xr.Dataset`` (dimension point);
the single steps are pure functions in :mod:`tunnelsid.reduce.steps`, their sign
conventions frozen by hand-computed vectors in ``tests/test_reduce.py``.
"""

from .chain import ReductionConfig, reduce_points, stack_samples
from .steps import (
    BRIDGES,
    COMPONENTS,
    Calibration,
    TarePolar,
    WeightTare,
    fit_weight_tare,
    loads_from_bridges,
)

__all__ = [
    "BRIDGES",
    "COMPONENTS",
    "Calibration",
    "ReductionConfig",
    "TarePolar",
    "WeightTare",
    "fit_weight_tare",
    "loads_from_bridges",
    "reduce_points",
    "stack_samples",
]
