"""tunnelsid.database has no import cycles between its own modules, imports no stage that runs
before it in a way that closes a loop (rig, campaign), and has no ImportError fallbacks
around its in-package imports; every module of the DAVE-ML package stays under 600 lines."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

from test_structure import PACKAGE, find_cycle, imported_modules

DATABASE = PACKAGE / "database"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _package_of(path: Path) -> str:
    return ".".join(path.relative_to(PACKAGE.parent).parent.parts)


def database_module_edges() -> dict[tuple[str, str], list[str]]:
    """(module, imported module) inside tunnelsid.database -> the places of those imports."""
    modules = {_module_name(p) for p in DATABASE.rglob("*.py")}
    edges: dict[tuple[str, str], list[str]] = defaultdict(list)
    for path in sorted(DATABASE.rglob("*.py")):
        source = _module_name(path)
        for name, line in imported_modules(path.read_text(), _package_of(path)):
            # "from .daveml import read_daveml" names the package; a submodule import its file
            while name not in modules and "." in name:
                name = name.rsplit(".", 1)[0]
            if name in modules and name != source:
                edges[(source, name)].append(f"{path.relative_to(PACKAGE.parent)}:{line}")
    return dict(edges)


def test_the_walk_sees_the_database_modules_importing_each_other():
    edges = database_module_edges()
    assert ("tunnelsid.database.exports", "tunnelsid.database.daveml") in edges
    assert ("tunnelsid.database.daveml.writer", "tunnelsid.database.daveml.reader") in edges


def test_database_modules_import_each_other_without_cycles():
    edges = database_module_edges()
    cycle = find_cycle(edges)
    if cycle:
        pairs = zip(cycle[:-1], cycle[1:], strict=True)
        raise AssertionError(
            "import cycle: " + "; ".join(f"{a} -> {b} ({edges[(a, b)][0]})" for a, b in pairs)
        )


def test_database_imports_neither_the_rig_nor_the_campaign():
    for path in sorted(DATABASE.rglob("*.py")):
        for name, line in imported_modules(path.read_text(), _package_of(path)):
            assert not name.startswith(("tunnelsid.rig", "tunnelsid.campaign")), (path, line)


def test_no_import_error_fallbacks_around_in_package_imports():
    for path in sorted(DATABASE.rglob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if not isinstance(node, ast.Try):
                continue
            caught = [ast.unparse(h.type) for h in node.handlers if h.type is not None]
            if not any("ImportError" in c or "ModuleNotFoundError" in c for c in caught):
                continue
            inner = imported_modules(ast.unparse(ast.Module(node.body, [])), _package_of(path))
            assert not inner, f"{path.name}:{node.lineno} hides an in-package import error"


def test_daveml_modules_are_split_by_job_and_each_under_600_lines():
    files = {p.stem: len(p.read_text().splitlines()) for p in (DATABASE / "daveml").glob("*.py")}
    assert {"reader", "mathml", "writer", "schema"} <= set(files)
    assert max(files.values()) < 600, files
