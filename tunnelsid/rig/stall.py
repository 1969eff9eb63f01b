"""A smooth-stall aircraft truth for the simulated tunnel (the ``python`` truth kind).

    [truth]
    kind = "python"
    function = "tunnelsid.rig.stall:smooth_stall"

A generic low-aspect-ratio model whose lift curve bends over smoothly near alpha = 14 deg
and breaks down beyond it: no tables, no kinks, every coefficient infinitely smooth, but
with a feature far sharper than a global cubic can follow over alpha -4..20 deg. The stall
blend is the logistic ``s(alpha) = 1 / (1 + exp(-(alpha - ALPHA_STALL) / WIDTH))``: 12 % to
88 % over ALPHA_STALL -/+ 2 WIDTH. Wind-axis CL, CD, CY and body-axis Cl, Cm, Cn (moment
reference centre); angles in deg. Used by the tunnel-time benchmark and the sequential
strategy's tests, where a truth with a known stall and no table interpolation is wanted.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

#: Stall angle (deg) and the logistic width of the break (deg).
ALPHA_STALL = 14.0
WIDTH = 1.0


def stall_blend(alpha: np.ndarray) -> np.ndarray:
    """s(alpha) = 1 / (1 + exp(-(alpha - ALPHA_STALL) / WIDTH)): 0 attached, 1 stalled."""
    return 1.0 / (1.0 + np.exp(-(np.asarray(alpha, dtype=float) - ALPHA_STALL) / WIDTH))


def smooth_stall(state: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """CL, CD, CY (wind axes) and Cl, Cm, Cn (body axes) at ``state`` (alpha, beta, de deg).

    Attached: CL = 0.075 (alpha + 1.5) + 0.012 de; stalled the lift falls off, elevator
    power halves and the nose pitches down (Cm break); drag rises with CL^2 and beyond the
    stall with the separated area; beta enters through side force, roll and yaw, and
    reduces lift quadratically.
    """
    a = np.asarray(state.get("alpha", 0.0), dtype=float)
    b = np.asarray(state.get("beta", 0.0), dtype=float)
    de = np.asarray(state.get("de", 0.0), dtype=float)
    s = stall_blend(a)
    x = a - ALPHA_STALL
    # softplus(x) = log(1 + e^x): the smooth ramp that grows past the stall
    ramp = WIDTH * np.logaddexp(0.0, x / WIDTH)
    cl_attached = 0.075 * (a + 1.5)
    CL = cl_attached - 0.09 * ramp + 0.012 * de * (1.0 - 0.5 * s) - 0.0006 * b**2
    CD = 0.022 + 0.06 * CL**2 + 0.012 * ramp + 0.00025 * b**2 + 0.00002 * de**2
    CY = -0.014 * b + 0.0002 * a * b
    Cl = -0.0018 * b - 0.00008 * a * b
    Cm = 0.04 - 0.011 * a - 0.018 * de * (1.0 - 0.45 * s) - 0.012 * ramp + 0.00005 * b**2
    Cn = 0.0022 * b - 0.00004 * a * b
    return {"CL": CL, "CD": CD, "CY": CY, "Cl": Cl, "Cm": Cm, "Cn": Cn}
