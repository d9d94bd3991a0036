"""The import graph of common/ and services/: no cycle, and no unexplained late import.

Every module's source is read with ``ast`` (nothing is imported). Its top-level
imports are those that run when it is imported: in the module body, including
under a top-level ``if``, ``try``, ``with`` or ``class``, but not in a function
nor under ``if TYPE_CHECKING:``. An edge goes from a module to the project
module it names (``from pkg import mod`` names ``pkg.mod`` when that is a
module, else ``pkg``). A cycle is a set of modules that can only be imported in
one order. The graph of top-level imports must have none, and neither may the
graph that adds the imports inside functions: a lazy import that closes a loop
only hides the cycle until the function runs.

An import of a project module inside a function is allowed when a comment on
its line, or on the comment line just above it (or above its group of imports),
says why it is late.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "services")


def project_modules() -> dict[str, Path]:
    """Dotted module name -> source file, for every module of PACKAGES."""
    modules: dict[str, Path] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _import_time_nodes(body: list[ast.stmt]) -> list[ast.Import | ast.ImportFrom]:
    """The import statements that run when a module with this body is imported."""
    found: list[ast.Import | ast.ImportFrom] = []
    for node in body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            found.append(node)
        elif isinstance(node, ast.If):
            if not _is_type_checking(node.test):
                found += _import_time_nodes(node.body)
            found += _import_time_nodes(node.orelse)
        elif isinstance(node, ast.Try):
            for block in (node.body, node.orelse, node.finalbody):
                found += _import_time_nodes(block)
            for handler in node.handlers:
                found += _import_time_nodes(handler.body)
        elif isinstance(node, ast.With | ast.ClassDef):
            found += _import_time_nodes(node.body)
    return found


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The project module that importing ``name`` runs (its longest known prefix)."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in modules:
            return candidate
        parts.pop()
    return None


def _base(module: str, path: Path, node: ast.ImportFrom) -> str:
    """The absolute module a ``from ... import`` names, relative levels resolved."""
    if not node.level:
        return node.module or ""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    package = package[: len(package) - (node.level - 1)]
    return ".".join(package + ([node.module] if node.module else []))


def _function_imports(body: list[ast.stmt], in_function: bool = False) -> list[ast.Import | ast.ImportFrom]:
    """The imports inside functions (at any depth), but not under ``if TYPE_CHECKING:``."""
    found: list[ast.Import | ast.ImportFrom] = []
    for node in body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            if in_function:
                found.append(node)
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            found += _function_imports(node.body, True)
        elif isinstance(node, ast.If) and _is_type_checking(node.test):
            found += _function_imports(node.orelse, in_function)
        else:
            for field in ("body", "orelse", "finalbody", "handlers", "cases"):
                block = getattr(node, field, None)
                if isinstance(block, list):
                    found += _function_imports([b for b in block if isinstance(b, ast.stmt)], in_function)
                    for sub in block:  # except handlers and match cases hold statements
                        if isinstance(sub, ast.ExceptHandler | ast.match_case):
                            found += _function_imports(sub.body, in_function)
    return found


@functools.cache
def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


def import_graph(modules: dict[str, Path], *, in_functions: bool = False) -> dict[str, set[str]]:
    """Module -> the project modules its top-level statements import (and, with
    ``in_functions``, those its functions import too)."""
    graph: dict[str, set[str]] = {}
    for module, path in modules.items():
        tree = _tree(path)
        nodes = _import_time_nodes(tree.body)
        if in_functions:
            nodes += _function_imports(tree.body)
        targets: set[str] = set()
        for node in nodes:
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            else:
                base = _base(module, path, node)
                names = [f"{base}.{alias.name}" for alias in node.names] or [base]
            for name in names:
                target = _resolve(name, modules)
                if target is not None and target != module:
                    targets.add(target)
        graph[module] = targets
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def late_imports(modules: dict[str, Path]) -> list[tuple[str, int, str, bool]]:
    """(file, line, statement, explained) for every import of a project module
    inside a function; explained when a comment is on one of its lines or on the
    comment line just above it (or above the imports it is grouped with)."""
    found: list[tuple[str, int, str, bool]] = []
    for path in modules.values():
        source = path.read_text(encoding="utf-8")
        lines = source.splitlines()
        for node in _function_imports(_tree(path).body):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            else:
                names = [node.module or ""] if not node.level else [PACKAGES[0]]
            if not any(name.split(".")[0] in PACKAGES for name in names):
                continue
            statement = lines[node.lineno - 1 : node.end_lineno or node.lineno]
            k = node.lineno - 2  # the line above, past the imports of the same group
            while k >= 0 and lines[k].strip().startswith(("from ", "import ")):
                k -= 1
            above = lines[k].strip() if k >= 0 else ""
            explained = any("#" in line for line in statement) or above.startswith("#")
            rel = str(path.relative_to(ROOT))
            found.append((rel, node.lineno, lines[node.lineno - 1].strip(), explained))
    return sorted(found)


def test_graph_sees_the_project() -> None:
    modules = project_modules()
    graph = import_graph(modules)
    assert "common.messages" in graph and "services.cli" in graph
    # a known top-level edge, so an empty graph cannot pass the cycle test
    assert "common.messages" in graph["common.keys"] or "common.errors" in graph["common.messages"]


def _report(found: list[list[str]]) -> str:
    return "\n".join(" <-> ".join(c) for c in found)


def test_no_import_cycle() -> None:
    found = cycles(import_graph(project_modules()))
    assert found == [], "import cycles among top-level imports:\n" + _report(found)


def test_no_import_cycle_through_late_imports() -> None:
    found = cycles(import_graph(project_modules(), in_functions=True))
    assert found == [], "import cycles closed by imports inside functions:\n" + _report(found)


def test_late_imports_say_why() -> None:
    bare = [f"{f}:{n}: {text}" for f, n, text, explained in late_imports(project_modules()) if not explained]
    assert bare == [], (
        "imports of our own modules inside functions without a comment saying why "
        "(move them to the top, or say why they are late):\n" + "\n".join(bare)
    )
