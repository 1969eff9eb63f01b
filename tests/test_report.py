"""The HTML report: self-contained, escaped, and rendered by a real headless Chromium."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import plotly.graph_objects as go
import pytest
from conftest import render_in_chromium

from tunnelsid.diagnose import diagnose
from tunnelsid.errors import BadInput
from tunnelsid.model import fit_terms
from tunnelsid.report import (
    Section,
    diagnosis_section,
    figure_section,
    history_section,
    model_section,
    render_report,
    table_section,
    text_section,
    write_report,
)


def two_step_campaign(seed: int = 5):
    """A Cl campaign whose start model misses the alpha*beta coupling; returns the
    diagnosis of the start model and the diagnosis after adding the top suggestion."""
    rng = np.random.default_rng(seed)
    A, B = np.meshgrid(np.arange(-4.0, 20.1, 2.0), [-10.0, -5.0, 0.0, 5.0, 10.0], indexing="ij")
    grid = pd.DataFrame({"alpha": A.ravel(), "beta": B.ravel()})
    df = pd.concat([grid, grid.iloc[::3], grid.iloc[::3]], ignore_index=True)
    df = df.sample(frac=1.0, random_state=seed).reset_index(drop=True)
    df["time"] = 30.0 * np.arange(len(df))
    sigma = 2e-4
    df["Cl"] = -1.2e-3 * df.beta - 5e-5 * df.alpha * df.beta + rng.normal(0, sigma, len(df))
    start = fit_terms(df, "Cl", ["1", "alpha", "beta"])
    d1 = diagnose(df, start)
    d2 = diagnose(df, d1.add("s1"))
    return df, d1, d2


def test_report_is_one_file_with_plotly_embedded_and_text_escaped(tmp_path):
    df, d1, d2 = two_step_campaign()
    hostile = "<script>alert('x')</script>"
    sections = [
        text_section(f"Notes {hostile}", f"operator wrote {hostile}"),
        table_section("Points", df.head(5).assign(note=hostile)),
        diagnosis_section(d2),
        history_section(d2.model),
    ]
    path = write_report(tmp_path / "r.html", title=f"Campaign {hostile}", sections=sections)
    text = path.read_text(encoding="utf-8")
    assert "alert('x')</script>" not in text  # every piece of user text is escaped
    assert "&lt;script&gt;" in text
    assert "<script src=" not in text and '<link rel="stylesheet" href=' not in text
    assert "Plotly.newPlot" in text and len(text) > 3_000_000  # plotly.js is inside
    assert list(tmp_path.iterdir()) == [path]  # written atomically: no temporary left


def test_history_rows_carry_every_version_and_fall_to_the_noise():
    _, d1, d2 = two_step_campaign()
    rows = d2.history
    assert [r["label"] for r in rows][0] == "start"
    assert rows[-1]["label"].startswith("+ s1")
    # the acceptance rule of issue 7: from above 2x the noise to within 20 % of it
    assert rows[0]["rms_fit"] > 2 * d2.noise_sigma
    assert rows[-1]["rms_fit"] < 1.2 * d2.noise_sigma
    for key in ("rms_fit", "pse", "press_rms", "validation_rms", "lack_of_fit_p", "noise_sigma"):
        assert all(key in r for r in rows)
    assert rows[-1]["press_rms"] < rows[0]["press_rms"]
    json.dumps(d2.to_json())  # plain JSON all the way down


def test_report_rejects_bad_arguments(tmp_path):
    with pytest.raises(BadInput, match="html"):
        write_report(tmp_path / "r.txt", title="x", sections=[])
    with pytest.raises(BadInput, match="Section"):
        render_report("x", ["not a section"])
    with pytest.raises(BadInput, match="DataFrame"):
        Section("t").add_table([1, 2, 3])


@pytest.mark.browser
def test_report_renders_in_headless_chromium_without_console_errors(tmp_path):
    df, d1, d2 = two_step_campaign()
    fig = go.Figure(go.Bar(x=["a", "b"], y=[1, 2]))
    sections = [
        diagnosis_section(d1),
        history_section(d2.model),
        model_section(d2.model, df),
        figure_section("A custom figure", fig, text="built by the caller"),
    ]
    path = write_report(tmp_path / "report.html", title="Diagnosis", sections=sections)
    n_figures = sum(1 for s in sections for kind, _ in s.blocks if kind == "figure")
    page = render_in_chromium(path, tmp_path / "profile", n_figures)
    assert page.n_plots == page.n_rendered == n_figures
    assert page.n_scatter_points > 0, "every scatter figure drew its points"
    assert page.errors == [], page.errors
