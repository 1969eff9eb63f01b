"""DAVE-ML (ANSI/AIAA S-119) models: a reader that evaluates them and a writer.

Reader: ``read_daveml(path) -> DaveModel``. It parses ``variableDef`` (inputs, constants,
MathML ``calculation`` build-ups, ``minValue``/``maxValue`` limits), ``breakpointDef``,
``griddedTableDef`` (data flattened with the last breakpoint varying fastest),
``ungriddedTableDef``, ``function`` (both the breakpoint-reference form and the simple
``independentVarPts``/``dependentVarPts`` form; linear, discrete, floor and ceiling
interpolation; extrapolation as each ``independentVarRef`` says) and ``checkData`` static
shots. MathML is interpreted node by node; nothing is ever passed to ``eval``.

    model = read_daveml("F16_aero.dml")
    model.evaluate({"vt": 300.0, "alpha": np.linspace(0, 20, 5), ...})["cx"]
    all(r.ok for r in model.check())

Writer: ``write_daveml(path, header=..., inputs=..., outputs=..., tables=..., check_shots=...,
uncertainty=...)`` writes a DAVE-ML 2.0 file of gridded tables on shared breakpoints, with
units, ``normalPDF``/``uniformPDF`` uncertainty and ``checkData`` static shots whose expected
values come from evaluating the written file with this reader. ``write_database_daveml`` does
the same for an xarray database (one variable per coefficient on grid dimensions).
``structure_problems(path)`` checks a file against the S-119 content model of the elements
this writer emits (used where the DTD is not at hand).
"""

from .elements import DAVEML_NS, DEFAULT_TOL, MATHML_NS
from .model import CheckResult, DaveModel
from .reader import parse_daveml, read_daveml
from .schema import structure_problems
from .writer import database_coefficients, daveml_units, write_database_daveml, write_daveml

__all__ = [
    "DAVEML_NS",
    "DEFAULT_TOL",
    "MATHML_NS",
    "CheckResult",
    "DaveModel",
    "database_coefficients",
    "daveml_units",
    "parse_daveml",
    "read_daveml",
    "structure_problems",
    "write_daveml",
    "write_database_daveml",
]
