"""Values at the boundary: numbers and integers read from TOML files (rig files, campaign
files, grids, design specs), the one TOML reader and the one JSON-plain converter.

Each check raises :class:`BadInput` with ``where`` (file and field) in a one-line message.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

from .errors import BadInput


def number(
    v: Any,
    where: str,
    *,
    positive: bool = False,
    nonneg: bool = False,
    maximum: float | None = None,
) -> float:
    """A finite number (not a bool), optionally > 0 or >= 0, and <= ``maximum``."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise BadInput(f"{where}: expected a number, got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise BadInput(f"{where}: expected a finite number, got {v!r}")
    if positive and x <= 0:
        raise BadInput(f"{where}: must be > 0, got {v!r}")
    if nonneg and x < 0:
        raise BadInput(f"{where}: must be >= 0, got {v!r}")
    if maximum is not None and x > maximum:
        raise BadInput(f"{where}: must be <= {maximum:g}, got {v!r}")
    return x


def integer(v: Any, where: str, *, minimum: int | None = None, maximum: int | None = None) -> int:
    """An integer (not a bool), optionally >= ``minimum`` and <= ``maximum``."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise BadInput(f"{where}: expected an integer, got {v!r}")
    if minimum is not None and v < minimum:
        raise BadInput(f"{where}: must be >= {minimum}, got {v}")
    if maximum is not None and v > maximum:
        raise BadInput(f"{where}: must be <= {maximum}, got {v}")
    return int(v)


def numbers(v: Any, where: str, *, size: int | None = None, finite: bool = True) -> list[float]:
    """A list of numbers (not bools). ``finite``: NaN and inf refused; else null, NaN and
    inf are kept as floats (null as NaN). ``size``: the length it must have."""
    if not isinstance(v, (list, tuple)):
        raise BadInput(f"{where}: expected a list of numbers, got {_quote(v)}")
    out = []
    for i, x in enumerate(v):
        if x is None and not finite:
            out.append(math.nan)
            continue
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise BadInput(f"{where}[{i}]: expected a number, got {_quote(x)}")
        if finite and not math.isfinite(x):
            raise BadInput(f"{where}[{i}]: expected a finite number, got {x!r}")
        out.append(float(x))
    if size is not None and len(out) != size:
        raise BadInput(f"{where}: expected {size} numbers, got {len(out)}")
    return out


def optional_number(v: Any, where: str) -> float:
    """A number or null (NaN), for statistics a file may leave out."""
    if v is None:
        return math.nan
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise BadInput(f"{where}: expected a number or null, got {_quote(v)}")
    return float(v)


def value_ranges(v: Any, where: str) -> dict[str, list[float]]:
    """A model's ``ranges`` (the box of its fitted data): ``{name: [low, high]}``, finite,
    low <= high; null or absent: none."""
    if v is None:
        return {}
    if not isinstance(v, dict):
        raise BadInput(f"{where}: expected a table of [low, high] pairs, got {_quote(v)}")
    out = {}
    for name, pair in v.items():
        lo, hi = numbers(pair, f"{where}.{name}", size=2)
        if lo > hi:
            raise BadInput(f"{where}.{name}: low {lo:g} is above high {hi:g}")
        out[str(name)] = [lo, hi]
    return out


def finite_or_none(x: Any) -> float | None:
    """``x`` as a float; None when it is None, NaN or infinite (what JSON holds as null)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _quote(v: Any, limit: int = 60) -> str:
    """``repr(v)`` cut to ``limit`` characters (a message stays one short line)."""
    text = repr(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def read_text(source: str | os.PathLike, what: str, kind: str) -> tuple[str, str]:
    """The one reader of an input text file: ``(text, where)``, ``where`` = ``{what}
    {path}`` for later messages. One wording for every failure, each a one-line
    :class:`BadInput`: ``{where}: no such file`` / ``is a directory, not a {kind} file`` /
    ``unreadable ({reason})`` / ``not a UTF-8 text file``."""
    path = Path(source)
    where = f"{what} {path}"
    if not path.exists():
        raise BadInput(f"{where}: no such file")
    if path.is_dir():
        raise BadInput(f"{where}: is a directory, not a {kind} file")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise BadInput(f"{where}: unreadable ({exc.strerror or exc})") from None
    try:
        return data.decode("utf-8"), where
    except UnicodeDecodeError:
        raise BadInput(f"{where}: not a UTF-8 text file") from None


def read_toml(source: str | os.PathLike, what: str) -> tuple[dict[str, Any], str]:
    """The one TOML reader: a file's tables and its text, ``what`` naming it in errors
    (:func:`read_text`'s wording, then ``not valid TOML ({reason})``)."""
    text, where = read_text(source, what, "TOML")
    return parse_toml(text, where), text


def parse_toml(text: str, where: str) -> dict[str, Any]:
    """TOML text as tables; ``where`` names it in the one-line :class:`BadInput`."""
    import tomllib

    if "\x00" in text:
        raise BadInput(f"{where}: not a text file (NUL bytes)")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"{where}: not valid TOML ({' '.join(str(exc).split())})") from None


def json_plain(obj: Any, *, nonfinite: str = "null") -> Any:
    """The one JSON-plain helper: ``obj`` with numpy scalars and arrays, tuples, paths and
    terms turned into plain JSON types (dict keys as text).

    ``nonfinite``: what NaN and +-inf become: ``"null"`` (strict JSON, what ``--json``
    prints and model files hold) or ``"keep"`` (floats, for ``json.dumps(allow_nan=True)``
    where a journal stores them). Other objects become ``str(obj)``.
    """
    if nonfinite not in ("null", "keep"):
        raise ValueError(f"nonfinite {nonfinite!r}: expected 'null' or 'keep'")
    if isinstance(obj, dict):
        return {str(k): json_plain(v, nonfinite=nonfinite) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [json_plain(v, nonfinite=nonfinite) for v in obj]
    if obj is None or isinstance(obj, (str, bool)):
        return obj
    if hasattr(obj, "tolist") and hasattr(obj, "dtype"):  # numpy arrays and scalars
        return json_plain(obj.tolist(), nonfinite=nonfinite)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        if nonfinite == "null" and not math.isfinite(obj):
            return None
        return float(obj)
    return str(obj)
