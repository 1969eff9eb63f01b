"""The ``tunnelsid`` command: a thin layer over the Python API (CONVENTIONS, "Command line").

Each stage registers its subcommands from its own ``cli`` module, and the commands that chain
stages (demo, fit --add, diagnose --html, regenerate) from ``tunnelsid.workflows``; heavy
imports happen inside the command functions so ``tunnelsid --help`` stays fast.
Exit codes: 0 ok, 2 bad input, 3 rig fault or safety abort, 1 anything else.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from collections.abc import Sequence
from typing import Any

from . import __version__
from .errors import TunnelsidError

#: Modules that define ``register(subparsers)``; each adds its subcommands with
#: ``set_defaults(func=...)``, where ``func(args) -> int``.
COMMAND_MODULES = (
    "tunnelsid.workflows.demo",
    "tunnelsid.design.cli",
    "tunnelsid.rig.cli",
    "tunnelsid.campaign.cli",
    "tunnelsid.workflows.fit_cli",
    "tunnelsid.workflows.diagnose_cli",
    "tunnelsid.workflows.calibrate_cli",
    "tunnelsid.workflows.indicial_cli",
    "tunnelsid.database.cli",
    "tunnelsid.workflows.regeneration",
)


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line and exit 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    """``--json``: print exactly one JSON object on stdout and nothing else there."""
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object on stdout (logs go to stderr)"
    )


def emit(args: argparse.Namespace, payload: dict[str, Any], text: str) -> None:
    """Print ``payload`` as JSON when ``--json`` was given, else the human ``text``."""
    if getattr(args, "json", False):
        sys.stdout.write(json.dumps(payload, allow_nan=False, default=_json_default) + "\n")
    else:
        sys.stdout.write(text.rstrip("\n") + "\n")
    sys.stdout.flush()


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="tunnelsid",
        description="Wind-tunnel test automation and aerodynamic system identification.",
    )
    parser.add_argument("--version", action="version", version=f"tunnelsid {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except TunnelsidError as exc:
        sys.stderr.write(f"tunnelsid {args.command}: error: {_one_line(exc)}\n")
        return exc.exit_code
    except KeyboardInterrupt:
        sys.stderr.write("tunnelsid: interrupted\n")
        return 130
    except Exception as exc:  # noqa: BLE001 - the last line of defence: one line, exit 1
        sys.stderr.write(
            f"tunnelsid {args.command}: internal error: {type(exc).__name__}: {_one_line(exc)}\n"
        )
        if "--debug" in sys.argv or __import__("os").environ.get("TUNNELSID_DEBUG"):
            raise
        return 1


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


if __name__ == "__main__":
    raise SystemExit(main())
