"""A structural check of DAVE-ML files against the S-119 content model of the elements
the writer emits (used where the DTD, with its MathML 2 module, is not at hand)."""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .elements import DAVEML_NS, MATHML_NS, child, children, local_name, numbers, text_of

_ROOT_ORDER = (
    "fileHeader",
    "variableDef",
    "breakpointDef",
    "griddedTableDef",
    "ungriddedTableDef",
    "function",
    "checkData",
)
_VARDEF_ORDER = (
    "description",
    "provenance",
    "calculation",
    "isInput",
    "isState",
    "isStateDeriv",
    "isOutput",
    "isStdAIAA",
    "uncertainty",
)
_GT_ORDER = ("description", "provenance", "breakpointRefs", "uncertainty", "dataTable")
_FN_ORDER = ("description", "provenance", "independentVarRef", "dependentVarRef", "functionDefn")
_SHOT_ORDER = ("description", "provenance", "checkInputs", "internalValues", "checkOutputs")
_HEADER_ORDER = (
    "author",
    "creationDate",
    "fileVersion",
    "description",
    "reference",
    "modificationRecord",
    "provenance",
)


def _in_order(el: ET.Element, order: Sequence[str], where: str, problems: list[str]) -> None:
    last = -1
    for c in children(el):
        name = local_name(c.tag)
        if name not in order:
            problems.append(f"{where}: <{name}> is not allowed here")
            continue
        pos = order.index(name)
        if pos < last:
            problems.append(f"{where}: <{name}> is out of order")
        last = pos


def structure_problems(source: str | os.PathLike | bytes) -> list[str]:
    """Problems with a DAVE-ML file against the S-119 content model of the elements this
    module writes (element order, required attributes, ID uniqueness and references,
    table sizes, signal shapes). An empty list means none was found. This is the check
    used where the DTD (with its MathML 2 module) is not at hand."""
    text = source if isinstance(source, bytes) else Path(source).read_bytes()
    problems: list[str] = []
    root = ET.fromstring(text)
    if root.tag != f"{{{DAVEML_NS}}}DAVEfunc":
        return [f"root is {root.tag}, expected {{{DAVEML_NS}}}DAVEfunc"]
    _in_order(root, _ROOT_ORDER, "DAVEfunc", problems)
    fh = children(root, "fileHeader")
    if len(fh) != 1:
        problems.append("DAVEfunc needs exactly one fileHeader")
    else:
        _in_order(fh[0], _HEADER_ORDER, "fileHeader", problems)
        if not children(fh[0], "author") or not children(fh[0], "creationDate"):
            problems.append("fileHeader needs an author and a creationDate")
        for a in children(fh[0], "author"):
            if not a.get("name") or not a.get("org"):
                problems.append("author needs name and org")
    ids: dict[str, str] = {}

    def declare(kind: str, value: str | None) -> None:
        if not value:
            problems.append(f"{kind} without its ID attribute")
        elif value in ids:
            problems.append(f"ID {value!r} declared twice ({ids[value]} and {kind})")
        else:
            ids[value] = kind

    variables = children(root, "variableDef")
    if not variables:
        problems.append("DAVEfunc needs at least one variableDef")
    for v in variables:
        where = f"variableDef {v.get('varID')!r}"
        declare("variableDef", v.get("varID"))
        for attr in ("name", "units"):
            if not v.get(attr):
                problems.append(f"{where}: missing {attr}")
        _in_order(v, _VARDEF_ORDER, where, problems)
        calc = child(v, "calculation")
        if calc is not None:
            kids = children(calc)
            if len(kids) != 1 or kids[0].tag != f"{{{MATHML_NS}}}math":
                problems.append(f"{where}: calculation must hold one MathML <math>")
    bp_sizes: dict[str, int] = {}
    for b in children(root, "breakpointDef"):
        declare("breakpointDef", b.get("bpID"))
        vals = child(b, "bpVals")
        if vals is None:
            problems.append(f"breakpointDef {b.get('bpID')!r}: no bpVals")
        else:
            bp_sizes[b.get("bpID", "")] = numbers(text_of(vals), "bpVals").size
    for g in children(root, "griddedTableDef"):
        where = f"griddedTableDef {g.get('gtID')!r}"
        declare("griddedTableDef", g.get("gtID"))
        _in_order(g, _GT_ORDER, where, problems)
        refs = [r.get("bpID") for r in g.iter(f"{{{DAVEML_NS}}}bpRef")]
        if any(r not in bp_sizes for r in refs):
            problems.append(f"{where}: bpRef to an undefined breakpointDef")
            continue
        n = int(np.prod([bp_sizes[r] for r in refs]))
        got = numbers(text_of(child(g, "dataTable")), where).size
        if got != n:
            problems.append(f"{where}: {got} values, breakpoints need {n}")
        unc = child(g, "uncertainty")
        if unc is not None:
            if unc.get("effect") not in ("additive", "multiplicative", "percentage", "absolute"):
                problems.append(f"{where}: uncertainty needs a valid effect")
            pdfs = children(unc)
            if len(pdfs) != 1 or local_name(pdfs[0].tag) not in ("normalPDF", "uniformPDF"):
                problems.append(f"{where}: uncertainty holds one normalPDF or uniformPDF")
            elif local_name(pdfs[0].tag) == "normalPDF" and pdfs[0].get("numSigmas") is None:
                problems.append(f"{where}: normalPDF needs numSigmas")
    for f in children(root, "function"):
        where = f"function {f.get('name')!r}"
        if not f.get("name"):
            problems.append("function without a name")
        _in_order(f, _FN_ORDER, where, problems)
        for r in children(f, "independentVarRef") + children(f, "dependentVarRef"):
            if r.get("varID") not in ids or ids[r.get("varID")] != "variableDef":
                problems.append(f"{where}: refers to undefined variable {r.get('varID')!r}")
        for r in f.iter(f"{{{DAVEML_NS}}}griddedTableRef"):
            if ids.get(r.get("gtID", "")) != "griddedTableDef":
                problems.append(f"{where}: refers to undefined table {r.get('gtID')!r}")
    cd = children(root, "checkData")
    for shot in cd[0].iter(f"{{{DAVEML_NS}}}staticShot") if cd else ():
        where = f"staticShot {shot.get('name')!r}"
        if not shot.get("name"):
            problems.append("staticShot without a name")
        _in_order(shot, _SHOT_ORDER, where, problems)
        if child(shot, "checkOutputs") is None:
            problems.append(f"{where}: no checkOutputs")
        for block in ("checkInputs", "checkOutputs"):
            for s in children(child(shot, block) or ET.Element("x"), "signal"):
                names = [local_name(c.tag) for c in children(s)]
                head = names[:2]
                if head != ["signalName", "signalUnits"] or "signalValue" not in names:
                    problems.append(
                        f"{where}: {block} signal needs signalName, signalUnits, signalValue"
                    )
                if block == "checkOutputs" and "tol" not in names:
                    problems.append(f"{where}: checkOutputs signal needs a tol")
    return problems
