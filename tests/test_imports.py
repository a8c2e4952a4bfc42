"""The package's imports: no cycle, counting the imports inside functions, and no hidden ones.

A function-level import of one of the package's modules is allowed for two reasons, said in a
``# lazy: ...`` comment on its line or the line above (:data:`import_graph.LAZY_REASON`): an
optional dependency (Ray, W&B, DM Control's OpenGL choice) or a heavy import kept off the
start-up path. Dodging an import cycle is not a reason: the graph below counts those imports.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from import_graph import assert_acyclic, import_graph, package_imports

PACKAGE = Path(__file__).resolve().parents[1] / "torchrl_cdpp"
IMPORTS = package_imports(PACKAGE)
GRAPH = import_graph(IMPORTS)


def _edges_of(module: str) -> set[str]:
    return GRAPH.get(f"torchrl_cdpp.{module}", set())


def test_the_graph_is_read_from_the_whole_package() -> None:
    # The walk sees the app's layers, so that an empty graph cannot pass the tests below.
    assert {"torchrl_cdpp.app.settings", "torchrl_cdpp.app.algorithms"} <= _edges_of("app.config")
    assert "torchrl_cdpp.app.resume" in _edges_of("app.trainer")  # `from app import resume`
    assert "torchrl_cdpp.app.algorithms.base" in _edges_of("app.algorithms")
    assert len(GRAPH) > 30


def test_the_package_has_no_import_cycle_counting_function_level_imports() -> None:
    assert_acyclic(GRAPH)


def test_every_function_level_import_of_the_package_says_why_it_is_lazy() -> None:
    unexplained = [
        f"{imp.module}:{imp.line} imports {imp.target} inside a function without a "
        "'# lazy: optional dependency' or '# lazy: off the start-up path' comment"
        for imp in IMPORTS
        if imp.in_function and imp.reason is None
    ]
    assert not unexplained, "\n".join(unexplained)


def test_the_bottom_of_the_app_imports_nothing_of_the_app() -> None:
    # settings.py is what the algorithms, the devices and the config are built on.
    upward = {m for m in _edges_of("app.settings") if m.startswith("torchrl_cdpp.app")}
    assert not upward, upward
    # The algorithms' base imports neither the registry nor the config that reads it.
    base = _edges_of("app.algorithms.base")
    assert not base & {"torchrl_cdpp.app.algorithms", "torchrl_cdpp.app.config"}, base


# -- the checks see what they check --------------------------------------------------------


def _package(tmp_path: Path, files: dict[str, str]) -> Path:
    package = tmp_path / "pkg"
    for name, text in files.items():
        path = package / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return package


def test_a_cycle_through_a_function_level_import_is_found(tmp_path) -> None:
    package = _package(
        tmp_path,
        {
            "__init__.py": "",
            "a.py": "from pkg.b import g\n",
            "b.py": "def g():\n    from pkg import a  # lazy: off the start-up path\n",
        },
    )
    imports = package_imports(package)
    lazy = [imp for imp in imports if imp.in_function]
    assert [(imp.module, imp.target, imp.reason) for imp in lazy] == [
        ("pkg.b", "pkg.a", "# lazy: off the start-up path")
    ]
    with pytest.raises(AssertionError, match=r"import cycle: pkg\.a -> pkg\.b -> pkg\.a"):
        assert_acyclic(import_graph(imports))


def test_a_lazy_import_without_an_allowed_reason_is_found(tmp_path) -> None:
    package = _package(
        tmp_path,
        {
            "__init__.py": "",
            "a.py": "",
            "sub/__init__.py": "from .c import x\n",
            "sub/c.py": "x = 1\n",
            "b.py": (
                "def f():\n"
                "    # lazy: a cycle with a\n"
                "    from pkg import a\n"
                "def g():\n"
                "    # lazy: optional dependency (W&B's)\n"
                "    from pkg.sub import x\n"
            ),
        },
    )
    imports = {(imp.module, imp.target): imp for imp in package_imports(package)}
    assert imports["pkg.b", "pkg.a"].reason is None  # a cycle is no reason
    assert imports["pkg.b", "pkg.sub"].reason == "# lazy: optional dependency"
    assert imports["pkg.sub", "pkg.sub.c"].in_function is False  # a relative import
