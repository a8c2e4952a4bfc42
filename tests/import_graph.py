"""Helpers of the import-graph tests (tests/test_imports.py, tests/test_checks.py).

:func:`package_imports` reads every ``import`` of a package's modules with :mod:`ast`, at any
depth (inside functions too), without importing anything; :func:`assert_acyclic` fails on a
cycle of the graph they make.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass
from pathlib import Path

#: The comment a function-level import of the package needs, on its line or the line above:
#: ``# lazy: optional dependency (...)`` or ``# lazy: off the start-up path (...)``. Dodging an
#: import cycle is not among them.
LAZY_REASON = re.compile(r"#\s*lazy:\s*(optional dependency|off the start-up path)\b")


@dataclass(frozen=True)
class Import:
    """One import statement of ``module`` naming the package's ``target`` module."""

    module: str
    target: str
    line: int
    in_function: bool
    reason: str | None  # the LAZY_REASON comment on the line or the line above, if any


def module_name(path: Path, root: Path) -> str:
    """``root/pkg/app/config.py`` -> ``pkg.app.config`` (a package's ``__init__`` is its name)."""
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _targets(node: ast.Import | ast.ImportFrom, module: str, is_package: bool, known) -> set:
    """The package's modules an import names: ``from a import b`` is ``a.b`` when that is one."""
    if isinstance(node, ast.Import):
        return {alias.name for alias in node.names if alias.name in known}
    base = node.module or ""
    if node.level:  # relative: from the module's own package
        parts = module.split(".")
        anchor = parts if is_package else parts[:-1]
        anchor = anchor[: len(anchor) - node.level + 1]
        base = ".".join([*anchor, base] if base else anchor)
    found = {f"{base}.{alias.name}" for alias in node.names if f"{base}.{alias.name}" in known}
    if len(found) < len(node.names) and base in known:
        found.add(base)  # a name defined in the module ``base`` itself
    return found


def _function_level(tree: ast.Module) -> set[int]:
    """The ids of the import nodes that sit inside a function (or a method)."""
    inside = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            inside |= {id(n) for n in ast.walk(node) if isinstance(n, ast.Import | ast.ImportFrom)}
    return inside


def package_imports(package: Path) -> list[Import]:
    """Every import, at any depth, by which a module of ``package`` names another of its modules."""
    root = package.parent
    paths = {module_name(p, root): p for p in sorted(package.rglob("*.py"))}
    found = []
    for module, path in paths.items():
        source = path.read_text()
        lines = source.splitlines()
        tree = ast.parse(source, filename=str(path))
        lazy = _function_level(tree)
        for node in ast.walk(tree):
            if not isinstance(node, ast.Import | ast.ImportFrom):
                continue
            nearby = lines[max(node.lineno - 2, 0) : node.end_lineno]
            match = next((m for line in nearby if (m := LAZY_REASON.search(line))), None)
            for target in _targets(node, module, path.name == "__init__.py", paths):
                if target != module:
                    found.append(
                        Import(module, target, node.lineno, id(node) in lazy, match and match[0])
                    )
    return found


def import_graph(imports: list[Import]) -> dict[str, set[str]]:
    """``module -> the modules it imports``, every module of the imports a key."""
    edges: dict[str, set[str]] = {}
    for imp in imports:
        edges.setdefault(imp.module, set()).add(imp.target)
        edges.setdefault(imp.target, set())
    return edges


def assert_acyclic(edges: dict[str, set[str]]) -> None:
    """Fails, naming the cycle, if the module graph ``edges`` (module -> imported) has one."""
    state: dict[str, str] = {}

    def visit(module: str, path: list[str]) -> None:
        state[module] = "open"
        for nxt in sorted(edges.get(module, ())):
            assert state.get(nxt) != "open", f"import cycle: {' -> '.join([*path, module, nxt])}"
            if nxt not in state:
                visit(nxt, [*path, module])
        state[module] = "done"

    for module in sorted(edges):
        if module not in state:
            visit(module, [])
