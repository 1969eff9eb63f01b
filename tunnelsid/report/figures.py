"""Plotly figures of models, residuals and model histories (SVG traces only, no WebGL).

Pure functions: arrays and tables in, ``plotly.graph_objects.Figure`` out. Text placed in a
figure is HTML-escaped (plotly reads a subset of HTML in labels).
"""

from __future__ import annotations

import html
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from ..data import units_of

_TEMPLATE = "plotly_white"
_RESID_SCALE = "RdBu_r"


def _t(text: Any) -> str:
    return html.escape(str(text), quote=False)


def axis_label(var: str) -> str:
    """A variable's axis title with its units: ``alpha (deg)`` (unescaped text)."""
    u = units_of(var)
    return f"{var} ({u})" if u and u not in ("1",) else var


def styled(
    fig: go.Figure,
    title: str,
    *,
    x: str | None = None,
    y: str | None = None,
    height: int = 460,
    **layout: Any,
) -> go.Figure:
    """``fig`` in the report's one style: its template, the title and axis titles ``x``,
    ``y`` (text, escaped here), ``height`` px; ``layout``: further plotly layout keys."""
    axes = {k: _t(v) for k, v in (("xaxis_title", x), ("yaxis_title", y)) if v is not None}
    fig.update_layout(template=_TEMPLATE, title=_t(title), height=height, **axes, **layout)
    return fig


#: How outlying points (set aside in the diagnosis's tests) are drawn.
OUTLIER_MARKER = {"symbol": "x", "size": 11, "color": "crimson", "line": {"width": 2}}


def outlier_trace(x: np.ndarray, y: np.ndarray, **kw: Any) -> go.Scatter:
    """The points set aside as outliers, each a red cross; ``kw``: further trace keys."""
    return go.Scatter(
        x=x, y=y, mode="markers", name="outlier (set aside)", marker=OUTLIER_MARKER, **kw
    )


def _outlier_mask(n: int, outliers: Sequence[int]) -> np.ndarray:
    mask = np.zeros(n, dtype=bool)
    mask[[int(i) for i in outliers]] = True
    return mask


def measured_vs_predicted(
    measured: np.ndarray,
    predicted: np.ndarray,
    response: str,
    sigma: float | None = None,
    outliers: Sequence[int] = (),
) -> go.Figure:
    """Measured against predicted with the 1:1 line (and +-2 sigma lines when known);
    ``outliers`` (row indices) are marked with a red cross."""
    y = np.asarray(measured, dtype=float)
    yh = np.asarray(predicted, dtype=float)
    lo, hi = float(min(y.min(), yh.min())), float(max(y.max(), yh.max()))
    bad = _outlier_mask(y.size, outliers)
    fig = go.Figure()
    fig.add_trace(
        go.Scatter(
            x=yh[~bad], y=y[~bad], mode="markers", name="points", marker={"size": 6, "opacity": 0.7}
        )
    )
    if bad.any():
        fig.add_trace(outlier_trace(yh[bad], y[bad]))
    fig.add_trace(go.Scatter(x=[lo, hi], y=[lo, hi], mode="lines", name="1:1"))
    if sigma:
        for s, name in ((2 * sigma, "+2 sigma"), (-2 * sigma, "-2 sigma")):
            fig.add_trace(
                go.Scatter(
                    x=[lo, hi],
                    y=[lo + s, hi + s],
                    mode="lines",
                    name=name,
                    line={"dash": "dot", "color": "gray"},
                )
            )
    return styled(
        fig, f"{response}: measured vs model", x=f"model {response}", y=f"measured {response}"
    )


def residuals_vs(
    frame: pd.DataFrame,
    residuals: np.ndarray,
    variables: Sequence[str],
    sigma: float | None = None,
    *,
    response: str = "",
    color: str | None = None,
    outliers: Sequence[int] = (),
) -> go.Figure:
    """Residuals against each variable, one panel each, with +-2 sigma lines; ``outliers``
    (row indices) are marked with a red cross."""
    variables = [v for v in variables if v in frame.columns][:12]
    if not variables:
        variables = ["_index"]
        frame = frame.assign(_index=np.arange(len(frame)))
    cols = min(3, len(variables))
    rows = int(np.ceil(len(variables) / cols))
    fig = make_subplots(rows=rows, cols=cols, subplot_titles=[_t(v) for v in variables])
    e = np.asarray(residuals, dtype=float)
    bad = _outlier_mask(e.size, outliers)
    marker: dict[str, Any] = {"size": 5, "opacity": 0.75}
    if color and color in frame.columns:
        marker.update(color=frame[color].to_numpy(dtype=float), colorscale="Viridis")
    for k, v in enumerate(variables):
        r, c = k // cols + 1, k % cols + 1
        x = frame[v].to_numpy(dtype=float)
        fig.add_trace(
            go.Scatter(x=x, y=e, mode="markers", marker=marker, showlegend=False, name=_t(v)),
            row=r,
            col=c,
        )
        if bad.any():
            fig.add_trace(outlier_trace(x[bad], e[bad], showlegend=k == 0), row=r, col=c)
        if sigma:
            xs = [float(np.min(x)), float(np.max(x))]
            for s in (2 * sigma, -2 * sigma):
                fig.add_trace(
                    go.Scatter(
                        x=xs,
                        y=[s, s],
                        mode="lines",
                        line={"dash": "dot", "color": "gray"},
                        showlegend=False,
                        hoverinfo="skip",
                    ),
                    row=r,
                    col=c,
                )
        fig.update_xaxes(title_text=_t(axis_label(v)), row=r, col=c)
    return styled(
        fig,
        f"{response} residuals (measured - model) against each variable",
        height=max(320, 280 * rows),
    )


def residual_map(
    frame: pd.DataFrame,
    residuals: np.ndarray,
    x: str,
    z: str,
    worst: Sequence[Mapping[str, Any]] = (),
    *,
    response: str = "",
) -> go.Figure:
    """Residuals over the (x, z) plane as colour, worst regions drawn as boxes."""
    e = np.asarray(residuals, dtype=float)
    lim = float(np.max(np.abs(e))) or 1.0
    fig = go.Figure(
        go.Scatter(
            x=frame[x].to_numpy(dtype=float),
            y=frame[z].to_numpy(dtype=float),
            mode="markers",
            marker={
                "size": 9,
                "color": e,
                "colorscale": _RESID_SCALE,
                "cmin": -lim,
                "cmax": lim,
                "colorbar": {"title": {"text": "residual"}},
                "line": {"width": 0.5, "color": "#444"},
            },
            text=[f"residual {v:.3g}" for v in e],
            name="residual",
        )
    )
    xr_ = [float(frame[x].min()), float(frame[x].max())]
    zr_ = [float(frame[z].min()), float(frame[z].max())]
    for w in worst:
        where = w["where"]
        if not set(where) & {x, z} or not set(where) <= {x, z}:
            continue
        x0, x1 = where.get(x, xr_)
        z0, z1 = where.get(z, zr_)
        fig.add_shape(
            type="rect",
            x0=x0,
            x1=x1,
            y0=z0,
            y1=z1,
            line={"color": "#d62728", "width": 2},
            fillcolor="rgba(214,39,40,0.08)",
        )
    return styled(
        fig,
        f"{response} residual map over {x} and {z} (red boxes: error above noise)",
        x=axis_label(x),
        y=axis_label(z),
    )


def model_slice(
    model: Any,
    frame: pd.DataFrame,
    x: str,
    z: str | None = None,
    fixed: Mapping[str, float] | None = None,
    *,
    n: int = 60,
) -> go.Figure:
    """The model over a slice: a curve in ``x`` (z None) or a contour over (x, z), with the
    data points near the slice (other variables within 10 % of their range of the fixed
    values, which default to the medians)."""
    variables = list(model.variables)
    fixed = dict(fixed or {})
    levels_of = None
    for v in variables:
        if v in fixed or v in (x, z):
            continue
        col = frame[v].to_numpy(dtype=float)
        levels = np.unique(col)
        if z is None and levels_of is None and levels.size <= 4:
            levels_of = (v, levels)  # a curve per level (sweep direction, block, ...)
            continue
        # discrete variables sit at their most common level, continuous at the median
        if levels.size <= 12:
            values, counts = np.unique(col, return_counts=True)
            fixed[v] = float(values[np.argmax(counts)])
        else:
            fixed[v] = float(np.median(col))
    if levels_of is not None:
        return _curves_by_level(model, frame, x, fixed, levels_of, n)
    near = np.ones(len(frame), dtype=bool)
    for v, val in fixed.items():
        if v in frame.columns:
            col = frame[v].to_numpy(dtype=float)
            span = float(np.ptp(col)) or 1.0
            near &= np.abs(col - val) <= 0.1 * span + 1e-12
    pts = frame.loc[near]
    xs = np.linspace(float(frame[x].min()), float(frame[x].max()), n)
    fixed_text = ", ".join(f"{k} = {v:.3g}" for k, v in fixed.items())
    title = f"{model.response} model" + (f" at {fixed_text}" if fixed_text else "")
    if z is None:
        grid = pd.DataFrame({x: xs, **{k: np.full(n, v) for k, v in fixed.items()}})
        lo, hi = model.interval(grid, 0.95, "prediction")
        fig = go.Figure()
        fig.add_trace(
            go.Scatter(
                x=np.concatenate([xs, xs[::-1]]),
                y=np.concatenate([hi, lo[::-1]]),
                fill="toself",
                line={"width": 0},
                fillcolor="rgba(31,119,180,0.15)",
                name="95 % prediction band",
                hoverinfo="skip",
            )
        )
        fig.add_trace(go.Scatter(x=xs, y=model.predict(grid), mode="lines", name="model"))
        if model.response in pts.columns:
            fig.add_trace(
                go.Scatter(
                    x=pts[x],
                    y=pts[model.response],
                    mode="markers",
                    name="measured",
                    marker={"size": 6, "color": "#d62728"},
                )
            )
        return styled(fig, title, x=axis_label(x), y=model.response)
    zs = np.linspace(float(frame[z].min()), float(frame[z].max()), n)
    X, Z = np.meshgrid(xs, zs)
    grid = pd.DataFrame({x: X.ravel(), z: Z.ravel(), **{k: v for k, v in fixed.items()}})
    surf = model.predict(grid).reshape(X.shape)
    vals = [surf.min(), surf.max()]
    if model.response in pts.columns and len(pts):
        vals += [float(pts[model.response].min()), float(pts[model.response].max())]
    fig = go.Figure(
        go.Contour(
            x=xs,
            y=zs,
            z=surf,
            colorscale="Viridis",
            zmin=min(vals),
            zmax=max(vals),
            contours={"coloring": "heatmap", "showlabels": True},
            colorbar={"title": {"text": _t(model.response)}},
            name="model",
        )
    )
    if model.response in pts.columns and len(pts):
        fig.add_trace(
            go.Scatter(
                x=pts[x],
                y=pts[z],
                mode="markers",
                name="measured (colour = value)",
                marker={
                    "size": 10,
                    "color": pts[model.response],
                    "colorscale": "Viridis",
                    "cmin": min(vals),
                    "cmax": max(vals),
                    "line": {"width": 1.5, "color": "white"},
                },
                text=[f"{model.response} {v:.4g}" for v in pts[model.response]],
            )
        )
    return styled(fig, title, x=axis_label(x), y=axis_label(z), height=500)


def _curves_by_level(model, frame, x, fixed, levels_of, n):
    """The model against ``x``, one curve (and its points) per level of a discrete variable."""
    var, levels = levels_of
    near = np.ones(len(frame), dtype=bool)
    for v, val in fixed.items():
        col = frame[v].to_numpy(dtype=float)
        near &= np.abs(col - val) <= 0.1 * (float(np.ptp(col)) or 1.0) + 1e-12
    xs = np.linspace(float(frame[x].min()), float(frame[x].max()), n)
    fig = go.Figure()
    palette = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd"]
    for k, level in enumerate(levels):
        colr = palette[k % len(palette)]
        grid = pd.DataFrame(
            {x: xs, var: np.full(n, level), **{a: np.full(n, b) for a, b in fixed.items()}}
        )
        name = _t(f"{var} = {level:g}")
        fig.add_trace(
            go.Scatter(
                x=xs,
                y=model.predict(grid),
                mode="lines",
                name=f"model, {name}",
                line={"color": colr},
            )
        )
        pts = frame.loc[near & (frame[var].to_numpy(dtype=float) == level)]
        if model.response in pts.columns and len(pts):
            fig.add_trace(
                go.Scatter(
                    x=pts[x],
                    y=pts[model.response],
                    mode="markers",
                    name=f"measured, {name}",
                    marker={"size": 6, "color": colr},
                )
            )
    fixed_text = ", ".join(f"{k} = {v:.3g}" for k, v in fixed.items())
    title = f"{model.response} model by {var}" + (f" at {fixed_text}" if fixed_text else "")
    return styled(fig, title, x=axis_label(x), y=model.response)


def history_figure(
    history: Sequence[Mapping[str, Any]], noise_sigma: float | None = None
) -> go.Figure:
    """rms fit, validation (PRESS) rms and sqrt(PSE) over the model versions, the noise floor,
    and the lack-of-fit p (right axis, log)."""
    labels = [_t(h.get("label", f"v{i + 1}")) for i, h in enumerate(history)]

    def col(key: str, f=lambda v: v) -> list[float | None]:
        out = []
        for h in history:
            v = h.get(key)
            out.append(None if v is None else f(float(v)))
        return out

    fig = make_subplots(specs=[[{"secondary_y": True}]])
    fig.add_trace(
        go.Scatter(x=labels, y=col("rms_fit"), mode="lines+markers", name="rms fit"),
        secondary_y=False,
    )
    fig.add_trace(
        go.Scatter(
            x=labels, y=col("press_rms"), mode="lines+markers", name="validation rms (PRESS)"
        ),
        secondary_y=False,
    )
    fig.add_trace(
        go.Scatter(
            x=labels,
            y=col("pse", lambda v: float(np.sqrt(max(v, 0.0)))),
            mode="lines+markers",
            name="sqrt(PSE)",
        ),
        secondary_y=False,
    )
    if noise_sigma:
        fig.add_trace(
            go.Scatter(
                x=[labels[0], labels[-1]],
                y=[noise_sigma, noise_sigma],
                mode="lines",
                name="noise floor (replicates)",
                line={"dash": "dash", "color": "black"},
            ),
            secondary_y=False,
        )
    p = col("lack_of_fit_p", lambda v: max(v, 1e-300))
    if any(v is not None for v in p):
        fig.add_trace(
            go.Scatter(
                x=labels, y=p, mode="lines+markers", name="lack-of-fit p", line={"dash": "dot"}
            ),
            secondary_y=True,
        )
        fig.update_yaxes(type="log", title_text="lack-of-fit p", secondary_y=True)
    fig.update_yaxes(title_text="error (response units)", rangemode="tozero", secondary_y=False)
    return styled(fig, "Model versions: the error falls to the noise floor", height=440)


def confirmation_figure(errors: Any, response: str) -> go.Figure:
    """Confirmation points: measured against the model with each point's 95 % prediction
    interval as an error bar (``errors``: ``tunnelsid.model.confirmation.confirmation_errors``);
    points outside their interval are drawn apart."""
    fig = go.Figure()
    inside = errors["inside"].to_numpy(dtype=bool)
    for mask, name, colour in ((inside, "inside", "#2a7"), (~inside, "outside", "#c33")):
        if not mask.any():
            continue
        rows = errors[mask]
        yh = rows["predicted"].to_numpy(dtype=float)
        fig.add_trace(
            go.Scatter(
                x=yh,
                y=rows["observed"].to_numpy(dtype=float),
                mode="markers",
                name=f"{name} the 95 % interval ({int(mask.sum())})",
                marker={"size": 7, "color": colour},
                error_x={
                    "type": "data",
                    "symmetric": False,
                    "array": rows["upper"].to_numpy(dtype=float) - yh,
                    "arrayminus": yh - rows["lower"].to_numpy(dtype=float),
                    "thickness": 1,
                },
            )
        )
    v = np.concatenate([errors["observed"].to_numpy(float), errors["predicted"].to_numpy(float)])
    lo, hi = float(v.min()), float(v.max())
    fig.add_trace(go.Scatter(x=[lo, hi], y=[lo, hi], mode="lines", name="1:1"))
    return styled(
        fig,
        f"{response}: confirmation points (never fitted) against the model",
        x=f"model {response} with its 95 % prediction interval",
        y=f"measured {response}",
    )
