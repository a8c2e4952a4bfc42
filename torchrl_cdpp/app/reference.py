"""The config reference of docs/APP.md, generated from the schemas and the ``conf/algo`` presets.

Every key's dotted name, type, default, allowed values (the words of the validation's messages,
:meth:`~torchrl_cdpp.app.settings.Rule.describe`) and one-line doc
(:func:`~torchrl_cdpp.app.settings.doc_of`) come from the dataclasses; the presets' values and
descriptions from their YAML files. The block sits in docs/APP.md between :data:`BEGIN` and
:data:`END`; ``tests/app/test_reference.py`` fails when the page is out of date.

    python -m torchrl_cdpp.app.reference              # print the block
    python -m torchrl_cdpp.app.reference --write      # replace the block in docs/APP.md
    python -m torchrl_cdpp.app.reference --check      # exit 1 when docs/APP.md is out of date

Example:
    >>> from torchrl_cdpp.app.config import ReplayBufferConfig
    >>> key_rows(ReplayBufferConfig, "replay_buffer")[0][:3]
    ('`replay_buffer.size`', 'int', '`1000000`')
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from torchrl_cdpp.app.algorithms import ALGORITHMS, schemas
from torchrl_cdpp.app.config import ALGO_NAME_RULE, Config, EvaluateConfig
from torchrl_cdpp.app.hydra_store import config_dir
from torchrl_cdpp.app.settings import MISSING, doc_of, rule_of, type_of
from torchrl_cdpp.temperature import AUTO

__all__ = ["BEGIN", "END", "PAGE", "generate", "key_rows", "main", "replace_block"]

PAGE = Path(__file__).resolve().parents[2] / "docs" / "APP.md"
COMMAND = "python -m torchrl_cdpp.app.reference --write"
BEGIN = f"<!-- BEGIN generated config keys: do not edit; regenerate with `{COMMAND}` -->"
END = "<!-- END generated config keys -->"

_HEADER = ("key", "type", "default", "allowed", "what it does")


def _cell(text: str) -> str:
    """Text that a Markdown table cell shows as written."""
    return text.replace("|", "\\|").replace("*", "\\*").replace("<", "&lt;")


def _yaml(value: Any) -> str:
    """A value as the command line writes it: ``null``, ``true``, ``[256, 256]``, ``5e-05``."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_yaml(v) for v in value) + "]"
    return str(value)


def _value(value: Any) -> str:
    """A default in code style (``required`` for a mandatory one)."""
    if callable(value):  # a default_factory
        value = value()
    return "required" if value == MISSING else f"`{_yaml(value)}`"


def _default(declared: dataclasses.Field) -> Any:
    if declared.default is not dataclasses.MISSING:
        return declared.default
    return declared.default_factory


def _type_name(kind: Any, nullable: bool, auto: bool) -> str:
    if auto:
        name = f"float or '{AUTO}'"
    elif typing.get_origin(kind) is list:
        name = "list[int]"
    else:
        name = getattr(kind, "__name__", "any")
    return f"{name} or null" if nullable or auto else name


def _field_row(schema: type, declared: dataclasses.Field, key: str, hints: dict) -> tuple:
    """``(key, type, default, allowed, doc)`` of one field (cells ready for the table)."""
    rule = ALGO_NAME_RULE if key == "algo.name" else rule_of(schema, declared.name)
    kind, nullable = type_of(hints[declared.name])
    return (
        f"`{key}`",
        _type_name(kind, nullable, rule.auto),
        _value(_default(declared)),
        _cell(rule.describe(kind, nullable)),
        _cell(doc_of(schema, declared.name)),
    )


def key_rows(schema: type, prefix: str = "") -> list[tuple]:
    """The rows of every key of ``schema``, nested schemas included (``algo`` aside)."""
    hints = typing.get_type_hints(schema)
    rows = []
    for declared in dataclasses.fields(schema):
        key = f"{prefix}.{declared.name}" if prefix else declared.name
        if "schemas" in declared.metadata:  # algo: a table of its own
            continue
        if dataclasses.is_dataclass(hints[declared.name]):
            rows += key_rows(hints[declared.name], key)
        else:
            rows.append(_field_row(schema, declared, key, hints))
    return rows


def _table(header: tuple, rows: list[tuple]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def _preset(name: str) -> dict:
    """The values of ``conf/algo/<name>.yaml`` (its Hydra ``defaults`` list aside)."""
    values = OmegaConf.to_container(OmegaConf.load(config_dir() / "algo" / f"{name}.yaml"))
    values.pop("defaults", None)
    return values


def _algo_table() -> list[str]:
    """One row per ``algo`` key, a column per algorithm: what ``algo=<name>`` gives ("-": no key)."""
    by_name = schemas()
    keys: dict[str, tuple] = {}  # key -> (schema declaring it, field), in order of appearance
    for schema in by_name.values():
        for declared in dataclasses.fields(schema):
            keys.setdefault(declared.name, (schema, declared))
    # The schema's defaults with the algorithm's own YAML file on top (cdpp_b: its operator).
    values = {
        name: {**{f.name: _default(f) for f in dataclasses.fields(schema)}, **_preset(name)}
        for name, schema in by_name.items()
    }
    rows = []
    for name, (schema, declared) in keys.items():
        key, kind, _, allowed, doc = _field_row(
            schema, declared, f"algo.{name}", typing.get_type_hints(schema)
        )
        defaults = [_value(v[name]) if name in v else "-" for v in values.values()]
        rows.append((key, kind, *defaults, allowed, doc))
    header = ("key", "type", *(f"`{name}`" for name in by_name), "allowed", "what it does")
    return _table(header, rows)


def _preset_rows() -> list[tuple]:
    """Each ``conf/algo/<preset>.yaml``: its algorithm, the values it sets, its own comment."""
    rows = []
    for path in sorted((config_dir() / "algo").glob("*.yaml")):
        preset = _preset(path.stem)
        sets = ", ".join(f"`{k}={_yaml(v)}`" for k, v in preset.items() if k != "name")
        comment = []
        for line in path.read_text().splitlines():
            if not line.startswith("#"):
                break
            comment.append(line.lstrip("#").strip())
        rows.append(
            (f"`{path.stem}`", f"`{preset['name']}`", sets or "-", _cell(" ".join(comment)))
        )
    return rows


def _group_options(group: str) -> str:
    """The options of a config group, ``conf/<group>/*.yaml``, in code style."""
    return ", ".join(f"`{path.stem}`" for path in sorted((config_dir() / group).glob("*.yaml")))


def generate() -> str:
    """The block of docs/APP.md between :data:`BEGIN` and :data:`END` (both included)."""
    defaults = OmegaConf.to_container(OmegaConf.load(config_dir() / "config.yaml").defaults)
    chosen = {k: v for entry in defaults if isinstance(entry, dict) for k, v in entry.items()}
    lines = [BEGIN, ""]
    lines += [
        f"- `env=` (default `{chosen['env']}`): {_group_options('env')}; each sets `env.name`.",
        f"- `algo=` (default `{chosen['algo']}`): {_group_options('algo')} "
        "([the presets](#the-algo-presets)).",
        f"- `logger=` (default `{chosen['logger']}`): {_group_options('logger')}; each sets "
        "`logger.backend`.",
    ]
    lines += ["", "### Keys of every run", ""]
    lines += _table(_HEADER, key_rows(Config))
    lines += ["", "### `algo.*`, by algorithm", ""]
    lines += [
        "Each algorithm's column is what `algo=<name>` gives: its schema's defaults with its "
        f"own `conf/algo/<name>.yaml` on top (the registry's {', '.join(map(repr, ALGORITHMS))}); "
        "the other presets below change some of them.",
        "",
    ]
    lines += _algo_table()
    notes = dict.fromkeys(algorithm.reference_note() for algorithm in ALGORITHMS.values())
    for note in filter(None, notes):
        lines += ["", note]
    lines += ["", "### The `algo=` presets", ""]
    lines += _table(("`algo=`", "`algo.name`", "sets", "what it is"), _preset_rows())
    lines += ["", "### Keys of `examples/evaluate.py`", ""]
    lines += _table(_HEADER, key_rows(EvaluateConfig))
    return "\n".join([*lines, "", END])


def replace_block(page: str, block: str) -> str:
    """``page`` with its generated block replaced by ``block``.

    Raises:
        ValueError: the page lacks one of the markers, or has them out of order.
    """
    start, end = page.find(BEGIN), page.find(END)
    if start < 0 or end < start:
        raise ValueError(f"the page has no '{BEGIN}' ... '{END}' block to replace")
    return page[:start] + block + page[end + len(END) :]


def main(argv: list[str] | None = None) -> int:
    """Prints the block, or ``--write``s it into the page, or ``--check``s the page (exit 1)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    action = parser.add_mutually_exclusive_group()
    action.add_argument("--write", action="store_true", help="replace the block in the page")
    action.add_argument("--check", action="store_true", help="exit 1 when the page is stale")
    parser.add_argument("--page", type=Path, default=PAGE, help="default: docs/APP.md")
    args = parser.parse_args(argv)
    block = generate()
    if not (args.write or args.check):
        print(block)
        return 0
    try:
        page = args.page.read_text()
        updated = replace_block(page, block)
    except (OSError, ValueError) as err:
        print(f"error: {args.page}: {err}", file=sys.stderr)
        return 2
    if args.check:
        if updated != page:
            print(f"error: {args.page} is out of date: run {COMMAND}", file=sys.stderr)
            return 1
        return 0
    args.page.write_text(updated)
    return 0


if __name__ == "__main__":
    sys.exit(main())
