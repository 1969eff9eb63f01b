"""MathML content markup of DAVE-ML calculations, interpreted node by node (never
``eval``): arithmetic, relations, piecewise, roots and logs on numpy arrays."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from typing import Any

import numpy as np

from ...errors import BadInput
from .elements import children, local_name, text_of

_NARY = {
    "plus": lambda a: _reduce(np.add, a),
    "times": lambda a: _reduce(np.multiply, a),
    "max": lambda a: _reduce(np.maximum, a),
    "min": lambda a: _reduce(np.minimum, a),
    "and": lambda a: _reduce(np.logical_and, a),
    "or": lambda a: _reduce(np.logical_or, a),
    "xor": lambda a: _reduce(np.logical_xor, a),
}
_UNARY = {
    "abs": np.abs,
    "exp": np.exp,
    "ln": np.log,
    "sin": np.sin,
    "cos": np.cos,
    "tan": np.tan,
    "sec": lambda x: 1.0 / np.cos(x),
    "csc": lambda x: 1.0 / np.sin(x),
    "cot": lambda x: 1.0 / np.tan(x),
    "arcsin": np.arcsin,
    "arccos": np.arccos,
    "arctan": np.arctan,
    "sinh": np.sinh,
    "cosh": np.cosh,
    "tanh": np.tanh,
    "floor": np.floor,
    "ceiling": np.ceil,
    "not": np.logical_not,
}
_BINARY = {
    "divide": np.divide,
    "power": np.power,
    "quotient": lambda a, b: np.trunc(np.divide(a, b)),
    "rem": np.fmod,
    "atan2": np.arctan2,
}
_RELATION = {
    "eq": np.equal,
    "neq": np.not_equal,
    "lt": np.less,
    "leq": np.less_equal,
    "gt": np.greater,
    "geq": np.greater_equal,
}
_CONSTANTS = {
    "pi": math.pi,
    "exponentiale": math.e,
    "true": True,
    "false": False,
    "notanumber": math.nan,
    "infinity": math.inf,
}


def _reduce(op: Any, args: list[Any]) -> Any:
    out = args[0]
    for a in args[1:]:
        out = op(out, a)
    return out


def _math_refs(el: ET.Element) -> set[str]:
    """varIDs that a MathML tree refers to with ``ci``."""
    return {text_of(c) for c in el.iter() if local_name(c.tag) == "ci"}


def _cn_value(el: ET.Element, where: str) -> float:
    kind = el.get("type", "real")
    parts = [p.strip() for p in _cn_parts(el)]
    try:
        if kind == "e-notation" and len(parts) == 2:
            return float(parts[0]) * 10.0 ** float(parts[1])
        if kind == "rational" and len(parts) == 2:
            return float(parts[0]) / float(parts[1])
        return float(parts[0])
    except (ValueError, IndexError):
        raise BadInput(f"{where}: bad MathML number {text_of(el)!r}") from None


def _cn_parts(el: ET.Element) -> list[str]:
    """Text of a ``cn`` split at ``<sep/>``."""
    parts = [el.text or ""]
    for c in el:
        if local_name(c.tag) == "sep":
            parts.append(c.tail or "")
        else:
            parts[-1] += c.tail or ""
    return parts


def _operator_name(el: ET.Element) -> str:
    name = local_name(el.tag)
    if name == "csymbol":  # DAVE-ML's atan2 and friends
        return text_of(el) or (el.get("definitionURL") or "").rsplit("#", 1)[-1]
    return name


def _eval_math(el: ET.Element, env: Mapping[str, Any], where: str) -> Any:
    tag = local_name(el.tag)
    if tag in ("math", "semantics"):
        kids = children(el)
        if not kids:
            raise BadInput(f"{where}: empty MathML")
        return _eval_math(kids[0], env, where)
    if tag == "cn":
        return _cn_value(el, where)
    if tag == "ci":
        name = text_of(el)
        if name not in env:
            raise BadInput(f"{where}: MathML refers to undefined variable {name!r}")
        return env[name]
    if tag in _CONSTANTS:
        return _CONSTANTS[tag]
    if tag == "piecewise":
        return _eval_piecewise(el, env, where)
    if tag != "apply":
        raise BadInput(f"{where}: MathML element <{tag}> is not supported")
    kids = children(el)
    if not kids:
        raise BadInput(f"{where}: empty MathML <apply>")
    op = _operator_name(kids[0])
    if op == "piecewise" and len(kids) == 1:
        return _eval_piecewise(kids[0], env, where)
    qualifiers = {
        local_name(k.tag): k for k in kids[1:] if local_name(k.tag) in ("degree", "logbase")
    }
    args = [_eval_math(k, env, where) for k in kids[1:] if local_name(k.tag) not in qualifiers]
    try:
        return _apply(op, args, qualifiers, env, where)
    except (TypeError, IndexError):
        raise BadInput(f"{where}: MathML <{op}> with {len(args)} arguments") from None


def _apply(op: str, args: list[Any], qualifiers: dict, env: Mapping, where: str) -> Any:
    if op in _NARY:
        return _NARY[op](args)
    if op == "minus":
        return np.negative(args[0]) if len(args) == 1 else np.subtract(args[0], args[1])
    if op in _UNARY:
        (x,) = args
        return _UNARY[op](x)
    if op in _BINARY:
        a, b = args
        return _BINARY[op](a, b)
    if op in _RELATION:
        pairs = [_RELATION[op](args[i], args[i + 1]) for i in range(len(args) - 1)]
        return _reduce(np.logical_and, pairs)
    if op == "root":
        n = (
            _eval_math(children(qualifiers["degree"])[0], env, where)
            if "degree" in qualifiers
            else 2.0
        )
        if float(n).is_integer() and int(n) % 2 == 1:  # odd roots of negatives are real
            return np.sign(args[0]) * np.power(np.abs(args[0]), 1.0 / n)
        return np.power(args[0], 1.0 / n)
    if op == "log":
        base = (
            _eval_math(children(qualifiers["logbase"])[0], env, where)
            if "logbase" in qualifiers
            else 10.0
        )
        return np.log(args[0]) / np.log(base)
    raise BadInput(f"{where}: MathML operator <{op}> is not supported")


def _eval_piecewise(el: ET.Element, env: Mapping[str, Any], where: str) -> Any:
    pieces = []
    otherwise: Any = math.nan
    for c in children(el):
        kind = local_name(c.tag)
        kids = children(c)
        if kind == "piece" and len(kids) == 2:
            pieces.append((_eval_math(kids[0], env, where), _eval_math(kids[1], env, where)))
        elif kind == "otherwise" and kids:
            otherwise = _eval_math(kids[0], env, where)
        else:
            raise BadInput(f"{where}: malformed MathML <{kind}> in <piecewise>")
    out = otherwise
    for value, cond in reversed(pieces):  # the first true piece wins
        out = np.where(cond, value, out)
    return out
