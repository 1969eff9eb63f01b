"""DAVE-ML and MathML namespaces, the tolerance of check shots, and the XML helpers
the reader, MathML evaluator, writer and schema check share (the element builder
:func:`sub_element` also serves the JSBSim writer)."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

from ...errors import BadInput

DAVEML_NS = "http://daveml.org/2010/DAVEML"
MATHML_NS = "http://www.w3.org/1998/Math/MathML"
DTD_PUBLIC = "-//AIAA//DTD for Flight Dynamic Models - Functions 2.0//EN"
DTD_SYSTEM = "http://www.daveml.org/DTDs/2p0/DAVEfunc.dtd"

#: Tolerance written into check shots when the caller gives none (absolute, as S-119 says).
DEFAULT_TOL = 1e-6


def sub_element(parent: ET.Element, tag: str, text: str | None = None, **attrs: Any) -> ET.Element:
    """A child ``<tag>`` of ``parent`` with ``text`` and the attributes not None (the one
    element builder of the DAVE-ML and JSBSim writers); ElementTree escapes text and
    attribute values when written."""
    el = ET.SubElement(parent, tag, {k: v for k, v in attrs.items() if v is not None})
    if text is not None:
        el.text = text
    return el


def local_name(tag: Any) -> str:
    """Element tag without its namespace ('{ns}apply' -> 'apply'); '' for comments."""
    if not isinstance(tag, str):
        return ""
    return tag.rsplit("}", 1)[-1]


def children(el: ET.Element, name: str | None = None) -> list[ET.Element]:
    return [c for c in el if local_name(c.tag) and (name is None or local_name(c.tag) == name)]


def child(el: ET.Element, name: str) -> ET.Element | None:
    for c in el:
        if local_name(c.tag) == name:
            return c
    return None


def text_of(el: ET.Element | None) -> str:
    return "" if el is None else "".join(el.itertext()).strip()


def numbers(text: str, where: str) -> np.ndarray:
    """Comma- or white-space-separated numbers (comments already dropped by the parser)."""
    parts = [p for p in re.split(r"[\s,]+", text.strip()) if p]
    try:
        return np.array([float(p) for p in parts], dtype=float)
    except ValueError as exc:
        raise BadInput(f"{where}: not a list of numbers ({exc})") from None
