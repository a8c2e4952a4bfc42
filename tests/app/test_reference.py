"""docs/APP.md's config reference: generated from the schemas, and complete."""

from __future__ import annotations

import dataclasses
import re
import typing

import pytest

from torchrl_cdpp.app import reference
from torchrl_cdpp.app.algorithms import schemas
from torchrl_cdpp.app.config import Config, EvaluateConfig


def _keys(schema: type, prefix: str = "") -> list[str]:
    """Every dotted key of ``schema``, read from the dataclasses themselves (not the generator)."""
    hints = typing.get_type_hints(schema)
    keys = []
    for declared in dataclasses.fields(schema):
        key = f"{prefix}.{declared.name}" if prefix else declared.name
        if "schemas" in declared.metadata:  # algo: each algorithm's schema
            keys += sorted({k for s in schemas().values() for k in _keys(s, key)})
        elif dataclasses.is_dataclass(hints[declared.name]):
            keys += _keys(hints[declared.name], key)
        else:
            keys.append(key)
    return keys


def _block(page: str) -> str:
    start, end = page.index(reference.BEGIN), page.index(reference.END)
    return page[start : end + len(reference.END)]


def _missing_keys(page: str) -> list[str]:
    """The schema keys without a row of their own in the page's generated block."""
    rows = set(re.findall(r"^\| `([a-z0-9_.]+)` \|", _block(page), flags=re.MULTILINE))
    return [k for k in [*_keys(Config), *_keys(EvaluateConfig)] if k not in rows]


def test_the_page_holds_the_generated_reference() -> None:
    page = reference.PAGE.read_text()
    assert _block(page) == reference.generate(), (
        f"docs/APP.md's config reference is out of date: run {reference.COMMAND}"
    )
    assert reference.main(["--check"]) == 0


def test_every_schema_field_has_a_row_on_the_page() -> None:
    page = reference.PAGE.read_text()
    assert "algo.policy_delay" in _keys(Config) and "checkpoint.buffer_dir" in _keys(Config)
    assert not _missing_keys(page), f"keys missing from docs/APP.md: {_missing_keys(page)}"
    # The check sees a row that is gone.
    without = page.replace("| `optim.utd_ratio` |", "| optim.utd_ratio |")
    assert _missing_keys(without) == ["optim.utd_ratio"]


def test_each_algorithm_s_defaults_and_the_presets_are_on_the_page() -> None:
    block = reference.generate()
    # cdpp_b's column is its YAML file on CDPPConfig: the Boltzmann operator.
    row = next(line for line in block.splitlines() if line.startswith("| `algo.operator` |"))
    assert row.split(" | ")[2:5] == ["`mellowmax`", "`boltzmann`", "-"]
    for preset in ("cdpp_paper", "cdpp_auto", "cdpp_b_paper", "ddpg_cdpp_hparams", "td3", "sac"):
        assert f"| `{preset}` | `" in block, preset
    assert "| `cdpp_paper` | `cdpp` | `operator=mellowmax`, `eta=0.05`, `beta=1.0` |" in block
    assert "**The null temperatures.**" in block


def test_a_stale_page_is_refused_with_the_command_and_rewritten(tmp_path, capsys) -> None:
    page = tmp_path / "APP.md"
    page.write_text(f"# before\n\n{reference.BEGIN}\nold table\n{reference.END}\n\nafter\n")
    assert reference.main(["--check", "--page", str(page)]) == 1
    assert reference.COMMAND in capsys.readouterr().err
    assert reference.main(["--write", "--page", str(page)]) == 0
    text = page.read_text()
    assert text.startswith("# before\n\n") and text.endswith("\n\nafter\n")
    assert reference.main(["--check", "--page", str(page)]) == 0
    page.write_text("no markers\n")
    assert reference.main(["--write", "--page", str(page)]) == 2
    assert page.read_text() == "no markers\n"  # nothing written
    with pytest.raises(ValueError, match="BEGIN generated config keys"):
        reference.replace_block("no markers", "x")
