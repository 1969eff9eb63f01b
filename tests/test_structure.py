"""The package's structure: stage imports follow the flow (DEVELOPING.md, "Layout").

The import graph is read from the source with its own AST walk: every ``import`` and
``from ... import`` anywhere in a module (inside functions too), and
``importlib.import_module("tunnelsid....")`` with a literal name.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import tunnelsid

PACKAGE = Path(tunnelsid.__file__).parent
STAGES = sorted(p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists())


def _stage_of(path: Path) -> str | None:
    """The stage package a module belongs to (None for top-level modules such as cli.py)."""
    parts = path.relative_to(PACKAGE).parts
    return parts[0] if len(parts) > 1 else None


def imported_modules(source: str, package: str) -> list[tuple[str, int]]:
    """Dotted names below ``tunnelsid`` that a module of ``package`` (e.g.
    ``tunnelsid.diagnose``) with this ``source`` imports, with their line numbers."""
    base_parts = package.split(".")
    out: list[tuple[str, int]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = base_parts[: len(base_parts) - (node.level - 1)]
                names = [".".join([*base, node.module])] if node.module else []
                if not node.module:  # from . import x, y: each name may be a module
                    names = [".".join([*base, a.name]) for a in node.names]
            else:
                names = [node.module or ""]
            out += [(n, node.lineno) for n in names]
        elif isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            out.append((node.args[0].value, node.lineno))
    return [(n, line) for n, line in out if n == "tunnelsid" or n.startswith("tunnelsid.")]


def stage_edges() -> dict[tuple[str, str], list[str]]:
    """(importing stage, imported stage) -> the ``file:line`` places of those imports."""
    edges: dict[tuple[str, str], list[str]] = defaultdict(list)
    for path in sorted(PACKAGE.rglob("*.py")):
        source = _stage_of(path)
        if source is None:
            continue
        package = ".".join(["tunnelsid", *path.relative_to(PACKAGE).parent.parts])
        for name, line in imported_modules(path.read_text(), package):
            parts = name.split(".")
            target = parts[1] if len(parts) > 1 else None
            if target in STAGES and target != source:
                edges[(source, target)].append(f"{path.relative_to(PACKAGE.parent)}:{line}")
    return dict(edges)


def find_cycle(edges: dict[tuple[str, str], list[str]]) -> list[str] | None:
    """One cycle of the directed graph as its list of nodes (first == last), or None."""
    adjacent: dict[str, list[str]] = defaultdict(list)
    for a, b in edges:
        adjacent[a].append(b)
    state: dict[str, int] = {}  # 1 on the current path, 2 finished
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(adjacent[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(adjacent):
        if start not in state and (found := visit(start)):
            return found
    return None


def test_the_walk_sees_imports_inside_functions_and_relative_ones():
    source = (
        "from ..model import fit\n"
        "from . import search\n"
        "import numpy\n"
        "def f():\n"
        "    from ..report.html import esc\n"
        "    import tunnelsid.rig.sim\n"
        "    importlib.import_module('tunnelsid.database.grid')\n"
    )
    names = sorted(imported_modules(source, "tunnelsid.diagnose"), key=lambda item: item[1])
    assert [n for n, _ in names] == [
        "tunnelsid.model",
        "tunnelsid.diagnose.search",
        "tunnelsid.report.html",
        "tunnelsid.rig.sim",
        "tunnelsid.database.grid",
    ]


def test_the_cycle_finder_finds_a_three_stage_cycle_and_none_in_a_chain():
    chain = {("a", "b"): [], ("b", "c"): []}
    assert find_cycle(chain) is None
    assert find_cycle({**chain, ("c", "a"): []}) == ["a", "b", "c", "a"]


def test_the_stage_import_graph_has_no_cycles():
    edges = stage_edges()
    assert ("workflows", "campaign") in edges  # the walk sees the real imports
    cycle = find_cycle(edges)
    if cycle:
        pairs = zip(cycle[:-1], cycle[1:], strict=True)
        steps = [f"{a} -> {b} ({', '.join(edges[(a, b)][:3])})" for a, b in pairs]
        raise AssertionError("stage import cycle: " + "; ".join(steps))


def test_no_stage_imports_a_workflow():
    offenders = {k: v for k, v in stage_edges().items() if k[1] == "workflows"}
    assert not offenders, f"workflows sit above the stages: {offenders}"
