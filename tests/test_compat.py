"""The supported TorchRL / tensordict releases (``torchrl_cdpp._compat``), checked where they are
declared (pyproject.toml, the CI Makefile, the README) and against the installed release: every
name the project imports from TorchRL or tensordict exists there."""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

from torchrl_cdpp._compat import (
    ATOMIC_WEIGHT_SYNC,
    SUPPORTED_RELEASES,
    installed_releases,
    minor_release,
)

ROOT = Path(__file__).resolve().parents[1]
LIBRARIES = ("torchrl", "tensordict")
# Where the project's own code lives (tests import theirs at collection anyway).
SOURCES = ("torchrl_cdpp", "examples", "benchmarks")


def declared_requirements() -> dict[str, Requirement]:
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requirements = [Requirement(line) for line in project["dependencies"]]
    return {req.name: req for req in requirements if req.name in LIBRARIES}


def test_the_installed_releases_are_a_supported_pair():
    installed = installed_releases()
    assert installed["torchrl"] == installed["tensordict"], installed  # released in pairs
    assert installed["torchrl"] in SUPPORTED_RELEASES, installed


def test_pyproject_declares_exactly_the_supported_releases():
    requirements = declared_requirements()
    assert set(requirements) == set(LIBRARIES)
    oldest, newest = Version(SUPPORTED_RELEASES[0]), Version(SUPPORTED_RELEASES[-1])
    below = f"{oldest.major}.{oldest.minor - 1}.99"
    above = f"{newest.major}.{newest.minor + 1}.0"
    for name, req in requirements.items():
        for release in SUPPORTED_RELEASES:
            for patch in (f"{release}.0", f"{release}.99"):
                assert req.specifier.contains(patch), f"{name}: {req.specifier} excludes {patch}"
        for outside in (below, above):
            assert not req.specifier.contains(outside), f"{name}: {req.specifier} has {outside}"


def test_ci_and_readme_name_the_supported_releases():
    makefile = (ROOT / "Makefile").read_text()
    pinned = dict(re.findall(r"^TORCHRL_(CURRENT|PREVIOUS) \?= (\S+)$", makefile, re.M))
    # The full suite runs on the newest release, the fast tier on the oldest.
    assert pinned == {"CURRENT": SUPPORTED_RELEASES[-1], "PREVIOUS": SUPPORTED_RELEASES[0]}
    readme = (ROOT / "README.md").read_text()
    assert f"Tested with TorchRL and tensordict {' and '.join(SUPPORTED_RELEASES)}" in readme


def test_minor_release():
    assert minor_release("0.14.1") == "0.14" and minor_release("2.13.0+cpu") == "2.13"
    with pytest.raises(ValueError, match="full_version='dev'"):
        minor_release("dev")


def test_atomic_weight_sync_is_told_apart_by_the_release():
    # TorchRL 0.15's SharedMemWeightSyncScheme takes `atomic`; 0.14's does not.
    from torchrl.weight_update import SharedMemWeightSyncScheme

    assert ATOMIC_WEIGHT_SYNC is (installed_releases()["torchrl"] != "0.14")
    if ATOMIC_WEIGHT_SYNC:
        assert SharedMemWeightSyncScheme(atomic=True).atomic is True
    else:
        with pytest.raises(TypeError, match="atomic"):
            SharedMemWeightSyncScheme(atomic=True)


def _imported_names() -> set[tuple[str, str | None]]:
    """``(module, name)`` for every TorchRL / tensordict import in the project's sources."""
    found = set()
    for source in SOURCES:
        for path in (ROOT / source).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.ImportFrom) and node.module and not node.level:
                    if node.module.split(".")[0] in LIBRARIES:
                        found |= {(node.module, alias.name) for alias in node.names}
                elif isinstance(node, ast.Import):
                    found |= {
                        (alias.name, None)
                        for alias in node.names
                        if alias.name.split(".")[0] in LIBRARIES
                    }
    return found


def test_every_torchrl_and_tensordict_name_the_project_imports_exists():
    # Including the imports inside functions (collectors, envs, loggers), which only some
    # code paths reach.
    names = _imported_names()
    assert len(names) > 30, names  # the scan found the project's imports
    missing = []
    for module_name, name in sorted(names, key=str):
        module = importlib.import_module(module_name)
        if name is None or hasattr(module, name):
            continue
        try:  # a submodule: `from torchrl.envs import libs`
            importlib.import_module(f"{module_name}.{name}")
        except ImportError:
            missing.append(f"from {module_name} import {name}")
    assert not missing, f"missing in torchrl/tensordict {installed_releases()}: {missing}"
