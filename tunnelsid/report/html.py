"""One self-contained HTML report: sections of escaped text, tables and plotly figures.

plotly.js is embedded once, so the file works offline. Every piece of user text (titles,
column names, table cells, labels) is HTML-escaped here; figure JSON is written by
``plotly.io.to_json``, which escapes ``<`` and ``>`` so it cannot close the script element.

    write_report("report.html", title="CL model", sections=[
        text_section("Campaign", "96 points, 3 replicates"),
        table_section("Points", frame.head(20)),
        figure_section("Lift curve", fig),
    ])
"""

from __future__ import annotations

import html
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .. import __version__
from ..data import write_text
from ..errors import BadInput


@dataclass
class Section:
    """A titled part of the report: blocks of safe HTML (already escaped) and figures."""

    title: str
    blocks: list[tuple[str, Any]] = field(default_factory=list)  # ("html", str) | ("figure", fig)
    anchor: str | None = None

    def add_html(self, fragment: str) -> Section:
        """Append HTML that the caller built from escaped text (see :func:`esc`)."""
        self.blocks.append(("html", fragment))
        return self

    def add_text(self, text: str) -> Section:
        """Append a paragraph of plain text (escaped; blank lines split paragraphs)."""
        for para in str(text).split("\n\n"):
            if para.strip():
                self.blocks.append(("html", f"<p>{esc(para.strip())}</p>"))
        return self

    def add_figure(self, fig: Any, caption: str | None = None) -> Section:
        """Append a plotly figure (a ``plotly.graph_objects.Figure`` or its dict)."""
        self.blocks.append(("figure", fig))
        if caption:
            self.blocks.append(("html", f'<p class="caption">{esc(caption)}</p>'))
        return self

    def add_table(self, table: pd.DataFrame, *, digits: int = 4, max_rows: int = 200) -> Section:
        """Append a table (cells escaped; floats to ``digits`` significant digits)."""
        self.blocks.append(("html", table_html(table, digits=digits, max_rows=max_rows)))
        return self


def esc(text: Any) -> str:
    """HTML-escape any value's text."""
    return html.escape(str(text), quote=True)


def fmt(x: Any, digits: int = 4) -> str:
    """A number to ``digits`` significant digits; None and NaN as an en dash."""
    if x is None:
        return "\u2013"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        if not math.isfinite(float(x)):
            return "\u2013"
        return f"{float(x):.{digits}g}"
    return str(x)


def table_html(table: pd.DataFrame, *, digits: int = 4, max_rows: int = 200) -> str:
    """An escaped HTML table of a DataFrame (at most ``max_rows`` rows, then a note)."""
    if not isinstance(table, pd.DataFrame):
        raise BadInput(f"table: expected a pandas DataFrame, got {type(table).__name__}")
    head = "".join(f"<th>{esc(c)}</th>" for c in table.columns)
    rows = []
    for _, row in table.head(max_rows).iterrows():
        cells = "".join(f"<td>{esc(fmt(v, digits))}</td>" for v in row.tolist())
        rows.append(f"<tr>{cells}</tr>")
    note = ""
    if len(table) > max_rows:
        note = f'<p class="caption">first {max_rows} of {len(table)} rows</p>'
    return (
        f'<table class="data"><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(rows)}</tbody></table>{note}"
    )


# -- section builders ----------------------------------------------------------------------


def text_section(title: str, text: str) -> Section:
    """A section of plain text paragraphs."""
    return Section(title).add_text(text)


def table_section(title: str, table: pd.DataFrame, *, text: str | None = None) -> Section:
    """A section holding one table (and an optional paragraph before it)."""
    s = Section(title)
    if text:
        s.add_text(text)
    return s.add_table(table)


def figure_section(title: str, fig: Any, *, text: str | None = None) -> Section:
    """A section holding one plotly figure (and an optional paragraph before it)."""
    s = Section(title)
    if text:
        s.add_text(text)
    return s.add_figure(fig)


# -- rendering -------------------------------------------------------------------------------

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;color:#1b1b1b;
background:#fafafa}
header{background:#15324b;color:#fff;padding:18px 32px}
header h1{margin:0;font-size:22px} header p{margin:4px 0 0;opacity:.8;font-size:13px}
nav{padding:8px 32px;background:#e8eef3;font-size:13px}
nav a{margin-right:14px;color:#15324b}
main{padding:8px 32px 40px;max-width:1300px}
section{background:#fff;border:1px solid #dde3e8;border-radius:6px;margin:18px 0;
padding:6px 22px 18px}
h2{font-size:18px;color:#15324b} h3{font-size:15px}
table.data{border-collapse:collapse;font-size:13px;margin:8px 0}
table.data th,table.data td{border:1px solid #d0d7de;padding:3px 8px;text-align:left;
vertical-align:top}
table.data th{background:#f0f3f6}
tr.significant td{background:#fff4e5}
.caption{font-size:12px;color:#555}
.statement{font-size:15px;padding:8px 12px;border-left:4px solid #15324b;background:#f3f6f9}
.figure{width:100%;min-height:420px}
"""


def render_report(title: str, sections: Sequence[Section], *, subtitle: str | None = None) -> str:
    """The report as one HTML string (plotly.js embedded)."""
    import plotly.io as pio
    from plotly.offline import get_plotlyjs

    for s in sections:
        if not isinstance(s, Section):
            raise BadInput(f"report sections: expected Section objects, got {type(s).__name__}")
    nav, body, scripts = [], [], []
    k = 0
    for i, s in enumerate(sections):
        anchor = s.anchor or f"section-{i + 1}"
        nav.append(f'<a href="#{esc(anchor)}">{esc(s.title)}</a>')
        parts = [f'<section id="{esc(anchor)}"><h2>{esc(s.title)}</h2>']
        for kind, value in s.blocks:
            if kind == "html":
                parts.append(value)
                continue
            k += 1
            div = f"fig-{k}"
            fig_json = pio.to_json(value, validate=True, pretty=False)
            parts.append(f'<div id="{div}" class="figure"></div>')
            scripts.append(
                f"(function(){{var f={fig_json};"
                f"Plotly.newPlot('{div}',f.data,f.layout||{{}},"
                "{responsive:true,displaylogo:false});})();"
            )
        parts.append("</section>")
        body.append("".join(parts))
    sub = esc(subtitle) if subtitle else f"tunnelsid {esc(__version__)}"
    plotly_js = get_plotlyjs().replace("</script", "<\\/script")
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{esc(title)}</title>"
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<style>{_CSS}</style>"
        f"<script>{plotly_js}</script></head><body>"
        f"<header><h1>{esc(title)}</h1><p>{sub}</p></header>"
        f"<nav>{''.join(nav)}</nav><main>{''.join(body)}</main>"
        f"<script>{''.join(scripts)}</script></body></html>\n"
    )


def write_report(
    path: str | os.PathLike,
    *,
    title: str,
    sections: Sequence[Section],
    subtitle: str | None = None,
) -> Path:
    """Write the self-contained HTML report atomically; returns the path."""
    path = Path(path)
    if path.suffix.lower() not in (".html", ".htm"):
        raise BadInput(f"report {path}: expected a .html file name")
    out = write_text(path, render_report(title, sections, subtitle=subtitle))
    os.chmod(out, 0o644)  # a report is for reading (the atomic temporary file is 0600)
    return out
