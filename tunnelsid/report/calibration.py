"""The balance-calibration report: terms per bridge, load residuals and check loads, all in
percent of each component's capacity. Takes a ``tunnelsid.calibrate.BalanceFit`` and its
loadings table (the report reads the calibration; the calibration never imports the report)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import plotly.graph_objects as go

from ..balance import BRIDGES, COMPONENTS, invert_bridges
from .figures import _t, styled
from .html import Section, write_report


def check_loads_table(fit: Any) -> pd.DataFrame:
    """Per component: the largest and rms check-load error (% capacity) and the verdict."""
    check = fit.check
    rows = []
    for c in COMPONENTS:
        if check is None or not check.n:
            rows.append(
                {
                    "component": c,
                    "max error % cap": np.nan,
                    "rms error % cap": np.nan,
                    "tolerance % cap": np.nan,
                    "verdict": "no check loads",
                }
            )
            continue
        e = check.errors_pct[c].to_numpy()
        mx = float(np.abs(e).max())
        rows.append(
            {
                "component": c,
                "max error % cap": mx,
                "rms error % cap": float(np.sqrt(np.mean(e**2))),
                "non-iterative max % cap": float(np.abs(check.errors_pct_direct_fit[c]).max()),
                "tolerance % cap": check.tolerance_pct,
                "verdict": "pass" if mx <= check.tolerance_pct else "FAIL",
            }
        )
    return pd.DataFrame(rows)


def check_loads_figure(fit: Any) -> go.Figure:
    """Check-load errors per component (% capacity) with the tolerance band."""
    fig = go.Figure()
    check = fit.check
    if check is not None and check.n:
        for c in COMPONENTS:
            e = check.errors_pct[c].to_numpy()
            fig.add_trace(go.Box(y=e, name=_t(c), boxpoints="all", jitter=0.3))
        tol = check.tolerance_pct
        for y in (tol, -tol):
            fig.add_hline(y=y, line={"dash": "dot", "color": "firebrick"})
    return styled(
        fig,
        "check loads: predicted minus applied, % of capacity",
        y="error (% of capacity)",
        height=420,
        showlegend=False,
    )


def residuals_figure(fit: Any, loadings: pd.DataFrame) -> go.Figure:
    """Load residuals of the fitted loadings (iterative inverse) against the applied load."""
    cal = loadings[loadings["role"] == "calibration"]
    F = cal[list(COMPONENTS)].to_numpy(dtype=float)
    R = cal[list(BRIDGES)].to_numpy(dtype=float) - fit.intercepts
    err = 100.0 * (invert_bridges(R, fit.calibration)[0] - F) / fit.calibration.capacity
    fig = go.Figure()
    for i, c in enumerate(COMPONENTS):
        u = 100.0 * F[:, i] / fit.calibration.capacity[i]
        fig.add_trace(go.Scatter(x=u, y=err[:, i], mode="markers", name=_t(c), marker={"size": 5}))
    return styled(
        fig,
        "load residuals of the calibration loadings (iterative inverse)",
        x="applied load of the component (% of capacity)",
        y="residual (% of capacity)",
        height=440,
    )


def calibration_report(
    fit: Any, loadings: pd.DataFrame, path: str | os.PathLike, *, title: str = "balance calibration"
) -> Path:
    """Write the self-contained HTML report of a balance calibration."""
    summary = Section("Summary").add_html(f"<pre>{_t(fit.summary())}</pre>")
    terms = pd.DataFrame(
        {
            "bridge": list(fit.direct),
            "terms": [len(m.terms) for m in fit.direct.values()],
            "rms (mV/V)": [m.rms_fit for m in fit.direct.values()],
            "max VIF": [
                (m.info.get("collinearity") or {}).get("max_vif") for m in fit.direct.values()
            ],
            "condition number": [
                (m.info.get("collinearity") or {}).get("condition_number")
                for m in fit.direct.values()
            ],
            "model": [", ".join(str(t) for t in m.terms) for m in fit.direct.values()],
        }
    )
    resid = fit.residual_pct.reset_index(names="component")
    sections = [
        summary,
        Section("Check loads", anchor="check-loads")
        .add_text(
            "Independent loadings never used in the fit: the loads the calibration predicts from "
            "their bridge outputs against the loads applied."
        )
        .add_table(check_loads_table(fit))
        .add_figure(check_loads_figure(fit)),
        Section("Terms per bridge (direct form)").add_table(terms),
        Section("Load residuals and uncertainty (% of capacity)")
        .add_table(resid)
        .add_figure(residuals_figure(fit, loadings)),
    ]
    return write_report(path, title=title, sections=sections, subtitle="tunnelsid calibrate")
