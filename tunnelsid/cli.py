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
from collections.abc import Callable, Sequence
from pathlib import Path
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


def add_command(
    sub: argparse._SubParsersAction,
    name: str,
    run: Callable[[argparse.Namespace], int],
    *,
    help: str,
    description: str,
) -> argparse.ArgumentParser:
    """The one way a command is declared: subcommand ``name`` of ``sub`` running
    ``run(args) -> int``, with ``--json`` (:func:`add_json_flag`); the command's own
    arguments go on the parser returned."""
    parser = sub.add_parser(name, help=help, description=description)
    add_json_flag(parser)
    parser.set_defaults(func=run)
    return parser


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    """``--json``: print exactly one JSON object on stdout and nothing else there."""
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object on stdout (logs go to stderr)"
    )


def progress_bar(total: int, unit: str, *, enabled: bool = True) -> Any:
    """A command's progress bar: tqdm on stderr (stdout stays for ``--json``), gone when
    closed; ``enabled=False`` draws nothing."""
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, file=sys.stderr, disable=not enabled, leave=False)


def emit(args: argparse.Namespace, payload: dict[str, Any], text: str) -> None:
    """Print ``payload`` as JSON when ``--json`` was given, else the human ``text``."""
    if getattr(args, "json", False):
        from .validate import json_plain

        sys.stdout.write(json.dumps(json_plain(payload), allow_nan=False) + "\n")
    else:
        sys.stdout.write(text.rstrip("\n") + "\n")
    sys.stdout.flush()


#: (command, option dest) -> kind written there (None: from the file name's suffix), checked
#: by :func:`tunnelsid.outputs.check_output` before the command runs: nothing that is not the
#: kind's earlier output is replaced without ``--force``, no directory where a file goes, no
#: file where a folder goes (a ``folder`` is tunnelsid's when it holds the ``MARKER``; with
#: ``--resume`` the command checks the folder it continues itself).
OUTPUTS: dict[tuple[str, str], str | None] = {
    ("design", "output"): None,
    ("fit", "output"): "json",
    ("diagnose", "output"): "json",
    ("diagnose", "html"): "html",
    ("indicial", "output"): "json",
    ("indicial", "figure"): "html",
    ("reduce", "output"): None,
    ("database", "out"): None,
    ("export", "out"): None,
    ("calibrate", "out"): "folder",
    ("regenerate", "out"): "folder",
}
#: Outputs that are a journalled folder of the command's own (it checks one it is given by
#: its journal): :func:`tunnelsid.outputs.check_output`'s ``owns_journal``.
JOURNAL_OWNERS = {("calibrate", "out")}
_SUFFIX_KINDS = {
    ".csv": "csv",
    ".nc": "netcdf",
    ".zarr": "zarr",
    ".json": "json",
    ".html": "html",
    ".xml": "xml",
    ".dml": "xml",
}


def _check_outputs(args: argparse.Namespace) -> None:
    """Refuse output paths that would destroy an input (before any work is done)."""
    from .outputs import check_output

    for (command, dest), kind in OUTPUTS.items():
        value = getattr(args, dest, None) if args.command == command else None
        if not value or getattr(args, "resume", False):
            continue
        if command == "export":
            if getattr(args, "aircraft", None):
                continue  # a folder written into, checked file by file
            from .database.exports import OUTPUT_KINDS, format_of

            kind = OUTPUT_KINDS[format_of(value, args.format)]
        kind = kind or _SUFFIX_KINDS.get(Path(value).suffix.lower())
        if kind:
            flag = "--" + dest if dest in ("html", "figure", "out") else "-o"
            check_output(
                value,
                kind,
                force=bool(getattr(args, "force", False)),
                what=flag,
                owns_journal=(command, dest) in JOURNAL_OWNERS,
            )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="tunnelsid",
        description="Wind-tunnel test automation and aerodynamic system identification.",
    )
    parser.add_argument("--version", action="version", version=f"tunnelsid {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    for command in sorted({c for c, _ in OUTPUTS}):
        if command in sub.choices:
            sub.choices[command].add_argument(
                "--force",
                action="store_true",
                help="replace an existing output even if it is not tunnelsid's earlier output"
                " of that kind",
            )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        _check_outputs(args)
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
