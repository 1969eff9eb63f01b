"""The self-contained HTML report (plotly, with plotly.js embedded so it works offline).

``write_diagnosis(d, "report.html")`` writes the report of one diagnosis. Build a report from
sections and write it atomically:

    from tunnelsid.report import write_report, diagnosis_section, history_section
    write_report("report.html", title="CL", sections=[diagnosis_section(d),
                                                       history_section(model)])

Section builders: :func:`diagnosis_section`, :func:`model_section`, :func:`history_section`,
:func:`table_section`, :func:`text_section`, :func:`figure_section`; or a :class:`Section`
filled with ``add_text`` / ``add_table`` / ``add_figure``. Figures live in
:mod:`tunnelsid.report.figures`.
"""

from __future__ import annotations

from .html import (
    Section,
    esc,
    figure_section,
    render_report,
    table_section,
    text_section,
    write_report,
)
from .sections import (
    diagnosis_section,
    history_section,
    model_section,
    suggestions_table,
    write_diagnosis,
)

__all__ = [
    "Section",
    "diagnosis_section",
    "esc",
    "figure_section",
    "history_section",
    "model_section",
    "render_report",
    "suggestions_table",
    "table_section",
    "text_section",
    "write_diagnosis",
    "write_report",
]
