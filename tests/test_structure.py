"""The package's shape: short functions, one list of collector kinds, imports in one direction."""

from __future__ import annotations

import ast
from pathlib import Path
from types import SimpleNamespace

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "torchrl_cdpp"
MAX_FUNCTION_LINES = 80


def _functions(path: Path):
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield node


def _imported_modules(path: Path) -> set[str]:
    """Every module an ``import`` or ``from ... import`` in the file names, at any depth."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def test_no_function_is_longer_than_80_lines():
    # From the def line to the last line of the body, docstring included (decorators aside).
    modules = sorted(PACKAGE.rglob("*.py"))
    assert len(modules) > 20
    offenders = [
        f"{path.relative_to(PACKAGE.parent)}:{node.lineno} {node.name} "
        f"({node.end_lineno - node.lineno + 1} lines)"
        for path in modules
        for node in _functions(path)
        if node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES
    ]
    assert not offenders, "functions longer than 80 lines:\n" + "\n".join(offenders)


def test_the_function_length_check_sees_a_long_function(tmp_path):
    path = tmp_path / "long.py"
    path.write_text("def f():\n" + "    x = 1\n" * 80)
    assert [node.end_lineno - node.lineno + 1 for node in _functions(path)] == [81]


def test_the_evaluation_and_the_setup_modules_do_not_import_the_trainer():
    # The trainer's steps import them: an import back would be a cycle.
    app = PACKAGE / "app"
    for name in ("evaluation", "devices", "envs", "collectors"):
        imported = _imported_modules(app / f"{name}.py")
        back = {
            m
            for m in imported
            if m.startswith(("torchrl_cdpp.app.trainer", "torchrl_cdpp.app.resume"))
        }
        assert not back, f"{name}.py imports {back}"


def test_one_list_of_collector_kinds_for_the_validation_and_the_collectors():
    from torchrl_cdpp.app import collectors, config

    assert collectors.COLLECTOR_KINDS is config.COLLECTOR_KINDS
    assert "ray" in collectors.COLLECTOR_KINDS
    cfg = SimpleNamespace(
        collector=SimpleNamespace(kind="bogus", frames_per_batch=10, num_workers=1)
    )
    with pytest.raises(config.ConfigError, match="collector.kind='bogus' is invalid") as err:
        collectors.make_collector(
            cfg, None, seed=0, total_frames=10, init_random_frames=0, policy_device="cpu"
        )
    for kind in collectors.COLLECTOR_KINDS:
        assert repr(kind) in str(err.value)
