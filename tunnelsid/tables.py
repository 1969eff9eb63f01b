"""The one gridded-table lookup: multilinear interpolation on breakpoint vectors.

Every table in tunnelsid is read through :func:`lookup`: the DAVE-ML reader's gridded
functions, JSBSim tables read back, the database's ``interpolate`` and its indicial tables,
the F-16 and GTM truths of the simulator and a database used as a truth. Beyond the end
breakpoints a dimension holds its end value (as JSBSim does and DAVE-ML does without
``extrapolate``) unless its ``extrapolate`` says to continue the end segment linearly.

For breakpoints b_i <= x <= b_{i+1} of one dimension, t = (x - b_i) / (b_{i+1} - b_i) and the
value is the sum over the 2^d corners of prod_k (t_k or 1 - t_k) times the corner's value.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

#: How a dimension reads between breakpoints: linear, or a step (DAVE-ML's discrete = the
#: nearer breakpoint, floor = the lower, ceiling = the upper).
INTERPOLATIONS = ("linear", "discrete", "floor", "ceiling")
#: Which ends a dimension extrapolates linearly beyond (linear interpolation only).
EXTRAPOLATIONS = ("neither", "min", "max", "both")


def bracket(
    breakpoints: np.ndarray,
    x: np.ndarray,
    *,
    extrapolate: str = "neither",
    interpolate: str = "linear",
    limits: tuple[float | None, float | None] = (None, None),
) -> tuple[np.ndarray, np.ndarray]:
    """Lower breakpoint index i and fraction t toward breakpoint i + 1, for every x.

    ``limits`` clip x first; then x is held at the end breakpoints unless ``extrapolate``
    lets t run below 0 or above 1 there. A step ``interpolate`` rounds t to 0 or 1.
    """
    bp = np.asarray(breakpoints, dtype=float)
    x = np.asarray(x, dtype=float)
    lo, hi = limits
    if lo is not None:
        x = np.maximum(x, lo)
    if hi is not None:
        x = np.minimum(x, hi)
    if extrapolate not in ("min", "both") or interpolate != "linear":
        x = np.maximum(x, bp[0])
    if extrapolate not in ("max", "both") or interpolate != "linear":
        x = np.minimum(x, bp[-1])
    n = bp.size
    if n == 1:
        return np.zeros(x.shape, dtype=np.intp), np.zeros(x.shape)
    i = np.clip(np.searchsorted(bp, x, side="right") - 1, 0, n - 2)
    t = (x - bp[i]) / (bp[i + 1] - bp[i])
    if interpolate == "discrete":
        t = (t >= 0.5).astype(float)
    elif interpolate == "floor":
        t = (t >= 1.0).astype(float)
    elif interpolate == "ceiling":
        t = (t > 0.0).astype(float)
    return i, t


def lookup(
    breakpoints: Sequence[np.ndarray],
    data: np.ndarray,
    xs: Sequence[Any],
    *,
    extrapolate: Sequence[str] | None = None,
    interpolate: Sequence[str] | None = None,
    limits: Sequence[tuple[float | None, float | None]] | None = None,
) -> np.ndarray:
    """``data`` (one axis per breakpoint vector, each strictly increasing) at ``xs``.

    ``xs`` broadcast together; the result has their broadcast shape, followed by any axes of
    ``data`` beyond the ``len(breakpoints)`` grid axes (components looked up together).
    ``extrapolate``, ``interpolate`` and ``limits`` are per dimension (see :func:`bracket`);
    the default is linear interpolation held at the ends.
    """
    d = len(breakpoints)
    bps = [np.asarray(b, dtype=float).ravel() for b in breakpoints]
    arrays = np.broadcast_arrays(*[np.asarray(x, dtype=float) for x in xs])
    if len(arrays) != d:
        raise ValueError(f"lookup: {d} breakpoint vectors but {len(arrays)} inputs")
    shape = arrays[0].shape if arrays else ()
    extrapolate = list(extrapolate or ["neither"] * d)
    interpolate = list(interpolate or ["linear"] * d)
    limits = list(limits or [(None, None)] * d)
    idx, frac = [], []
    for k in range(d):
        i, t = bracket(
            bps[k],
            arrays[k].ravel(),
            extrapolate=extrapolate[k],
            interpolate=interpolate[k],
            limits=limits[k],
        )
        idx.append(i)
        frac.append(t)
    data = np.asarray(data, dtype=float)
    extra = data.shape[d:]
    n = math.prod(shape)
    out = np.zeros((n,) + extra)
    for corner in itertools.product((0, 1), repeat=d):
        w = np.ones(n)
        index = []
        for k, c in enumerate(corner):
            if bps[k].size == 1:
                if c:
                    w = w * 0.0
                index.append(idx[k])
                continue
            w = w * (frac[k] if c else 1.0 - frac[k])
            index.append(idx[k] + c)
        if d and not np.any(w):
            continue
        out += w.reshape((n,) + (1,) * len(extra)) * data[tuple(index)]
    return out.reshape(shape + extra)
