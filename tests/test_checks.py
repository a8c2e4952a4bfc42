"""The core's validators (torchrl_cdpp/_checks.py) and the core's import structure."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import torch
from import_graph import assert_acyclic

from torchrl_cdpp._checks import (
    AUTO,
    check_choice,
    check_count,
    check_flag,
    check_mc_dtype,
    check_non_negative,
    check_positive,
    check_target_entropy,
    check_temperature,
    check_unit_interval,
)
from torchrl_cdpp.operators import check_operator

CORE = Path(__file__).resolve().parents[1] / "torchrl_cdpp"
# What the core never imports: the app and the libraries only the app needs.
APP_ONLY = {"hydra", "omegaconf", "wandb", "gymnasium", "gym", "dm_control", "mujoco", "tqdm"}


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: check_count(0), "num_samples must be an integer >= 1, got 0."),
        (lambda: check_count(2.5, "annealing_num_steps"), "annealing_num_steps must be an integer"),
        (lambda: check_count(True), "num_samples must be an integer >= 1, got True."),
        (lambda: check_flag(0, "separate_losses"), "separate_losses must be True or False, got 0."),
        (lambda: check_flag("yes", "flag"), "flag must be True or False, got 'yes'."),
        (lambda: check_positive(0.0, "eta"), "eta must be a finite number > 0, got 0.0."),
        (lambda: check_positive(float("inf"), "lr"), "lr must be a finite number > 0, got inf."),
        (lambda: check_positive(torch.ones(2), "eta"), "eta must be a scalar"),
        (lambda: check_non_negative(-1, "alpha"), "alpha must be a finite number >= 0, got -1."),
        (lambda: check_non_negative(float("nan"), "noise_std"), "noise_std must be a finite"),
        (lambda: check_unit_interval(1.5, "gamma"), "gamma must be in (0, 1], got 1.5."),
        (lambda: check_unit_interval(0, "gamma"), "gamma must be in (0, 1], got 0."),
        (lambda: check_temperature(0.0, "eta"), "eta must be a finite number > 0 or 'auto'"),
        (
            lambda: check_temperature(-1.0, "beta", allow_zero=True),
            "beta must be a finite number >= 0 or 'auto', got -1.0.",
        ),
        (lambda: check_target_entropy(1.0, "t"), "t must be a number in the open interval (0, 1)"),
        (lambda: check_mc_dtype(torch.float64), "mc_dtype must be None (the critic's own dtype)"),
        (lambda: check_choice("avg", "reduction", ("mean",)), "reduction must be one of ('mean',)"),
        (lambda: check_operator("max"), "operator must be one of ['boltzmann', 'mellowmax']"),
    ],
)
def test_errors_name_the_parameter_the_value_and_what_is_allowed(call, message):
    with pytest.raises(ValueError) as info:
        call()
    assert str(info.value).startswith(message)


def test_accepted_values_come_back_normalised():
    assert check_count(3) == 3
    assert check_positive(torch.tensor(0.5), "eta") == 0.5
    assert check_non_negative(np.float32(0.25), "noise_std") == 0.25
    assert check_unit_interval(1, "gamma") == 1.0 and type(check_unit_interval(1, "g")) is float
    assert (
        check_temperature(AUTO, "eta") == "auto" and check_temperature(0, "b", allow_zero=True) == 0
    )
    assert check_target_entropy(0.9, "t") == 0.9
    assert check_mc_dtype(None) is None and check_mc_dtype(torch.bfloat16) is torch.bfloat16
    assert check_operator("mellowmax") == "mellowmax"


def _core_imports() -> dict[str, set[str]]:
    """For each core module, the modules it imports (anywhere in it, functions included)."""
    graph = {}
    for path in sorted(CORE.glob("*.py")):
        name = f"torchrl_cdpp.{path.stem}" if path.stem != "__init__" else "torchrl_cdpp"
        imported = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.module and not node.level:
                imported.add(node.module)
                imported |= {
                    f"{node.module}.{alias.name}"
                    for alias in node.names
                    if (CORE / f"{alias.name}.py").is_file() and node.module == "torchrl_cdpp"
                }
            elif isinstance(node, ast.Import):
                imported |= {alias.name for alias in node.names}
        graph[name] = imported
    return graph


def test_the_core_imports_nothing_of_the_app_and_has_no_import_cycle():
    graph = _core_imports()
    assert {"torchrl_cdpp._checks", "torchrl_cdpp.loss", "torchrl_cdpp.actor"} <= set(graph)
    for module, imported in graph.items():
        upward = {m for m in imported if m.startswith("torchrl_cdpp.app")}
        foreign = {m for m in imported if m.split(".")[0] in APP_ONLY}
        assert not upward and not foreign, (module, upward | foreign)
    # Depth-first search over the core's own modules (the package's __init__ aside: it only
    # re-exports, and no core module imports it).
    edges = {m: {i for i in imp if i in graph and i != "torchrl_cdpp"} for m, imp in graph.items()}
    assert not any("torchrl_cdpp" in imp for m, imp in graph.items() if m != "torchrl_cdpp")
    assert_acyclic(edges)
    assert edges["torchrl_cdpp._checks"] == set()  # the bottom floor


def test_no_core_module_imports_a_private_name_of_another():
    # Shared helpers are public names of the module that owns them (_checks is the one private
    # module, and its names are public).
    offenders = []
    for path in sorted(CORE.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("torchrl_cdpp"):
                offenders += [
                    f"{path.name}: from {node.module} import {alias.name}"
                    for alias in node.names
                    if alias.name.startswith("_")
                ]
    assert not offenders, offenders
