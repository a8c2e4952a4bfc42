"""A helper of the import-graph tests (tests/test_checks.py, tests/app/test_registry.py)."""

from __future__ import annotations


def assert_acyclic(edges: dict[str, set[str]]) -> None:
    """Fails, naming the cycle, if the module graph ``edges`` (module -> imported) has one."""
    state: dict[str, str] = {}

    def visit(module: str, path: list[str]) -> None:
        state[module] = "open"
        for nxt in sorted(edges[module]):
            assert state.get(nxt) != "open", f"import cycle: {' -> '.join([*path, module, nxt])}"
            if nxt not in state:
                visit(nxt, [*path, module])
        state[module] = "done"

    for module in sorted(edges):
        if module not in state:
            visit(module, [])
