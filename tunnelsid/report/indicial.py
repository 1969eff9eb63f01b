"""Figures of indicial (unsteady) models: C-alpha hysteresis loops, oscillation components."""

from __future__ import annotations

import math
from typing import Any

import pandas as pd

from ..errors import BadInput
from ..model.indicial import DEG, IndicialModel, hysteresis_loops
from .figures import styled


def loops_figure(
    model: IndicialModel,
    data: Any,
    *,
    reference: IndicialModel | None = None,
    max_runs: int = 12,
    title: str | None = None,
):
    """Measured and predicted hysteresis loops (C against alpha), one panel per run, as a
    plotly Figure; ``reference`` (e.g. the quasi-steady model) is drawn dashed."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    loops = hysteresis_loops(data, model.response, model)[:max_runs]
    if not loops:
        raise BadInput("loops figure: no runs in the data")
    cols = min(3, len(loops))
    rows = math.ceil(len(loops) / cols)
    fig = make_subplots(rows=rows, cols=cols, subplot_titles=[f"run {lp['run']}" for lp in loops])
    ref_runs = {r.run: r for r in reference.runs_of(data)} if reference else {}
    for i, lp in enumerate(loops):
        r, c = divmod(i, cols)
        first = i == 0
        fig.add_trace(
            go.Scattergl(
                x=lp["alpha"],
                y=lp["measured"],
                mode="markers",
                marker={"size": 3, "color": "#999"},
                name="measured",
                legendgroup="measured",
                showlegend=first,
            ),
            row=r + 1,
            col=c + 1,
        )
        fig.add_trace(
            go.Scatter(
                x=lp["alpha"],
                y=lp["predicted"],
                mode="lines",
                line={"color": "#1f77b4"},
                name="indicial model",
                legendgroup="model",
                showlegend=first,
            ),
            row=r + 1,
            col=c + 1,
        )
        if reference is not None:
            fig.add_trace(
                go.Scatter(
                    x=lp["alpha"],
                    y=reference.simulate_run(ref_runs[lp["run"]]),
                    mode="lines",
                    line={"color": "#d62728", "dash": "dash"},
                    name="quasi-steady",
                    legendgroup="reference",
                    showlegend=first,
                ),
                row=r + 1,
                col=c + 1,
            )
        fig.update_xaxes(title_text="alpha (deg)", row=r + 1, col=c + 1)
        fig.update_yaxes(title_text=model.response, row=r + 1, col=c + 1)
    return styled(
        fig,
        title or f"{model.response} hysteresis loops: measured and predicted",
        height=300 * rows + 80,
    )


def components_figure(components: pd.DataFrame, response: str):
    """In-phase and out-of-phase components against reduced frequency, one trace per alpha0."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    fig = make_subplots(
        rows=1, cols=2, subplot_titles=["in-phase (per rad)", "out-of-phase (per rad)"]
    )
    for a0, g in components.groupby(components["alpha0"].round(1)):
        g = g.sort_values("k")
        for col, name in ((1, "in_phase_rad"), (2, "out_of_phase_rad")):
            fig.add_trace(
                go.Scatter(
                    x=g["k"],
                    y=g[name],
                    mode="lines+markers",
                    name=f"alpha0 = {a0:g} deg",
                    legendgroup=str(a0),
                    showlegend=col == 1,
                    error_y={"array": g[name.replace("_rad", "_std")] / DEG},
                ),
                row=1,
                col=col,
            )
    fig.update_xaxes(title_text="reduced frequency k = omega l / V")
    return styled(fig, f"{response}: oscillation components", height=450)
