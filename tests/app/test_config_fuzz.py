"""A generated fuzz of the config: every schema field x {inf, huge, wrong type, negative}.

Each case goes through the command line's validation path without building anything: the
override's text parsed as Hydra parses it, :func:`check_override_values`, assignment to the
structured config (OmegaConf's type check) and :func:`validate_config`. Every case must be
refused with a message naming the key, unless :data:`ALLOWED` says why the value is legitimate.
"""

from __future__ import annotations

import dataclasses
import typing

import pytest
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from torchrl_cdpp.app.algorithms import schemas
from torchrl_cdpp.app.cli import one_line_hydra_error
from torchrl_cdpp.app.config import Config
from torchrl_cdpp.app.settings import ConfigError, doc_of, rule_of, type_of
from torchrl_cdpp.app.validation import check_override_values, validate_config

#: The bad values, as typed on the command line, by the kind of field.
CASES = {
    "number": {"inf": "inf", "huge": "1e30", "wrong_type": "abc", "negative": "-1"},
    "int": {"inf": "inf", "huge": str(10**30), "wrong_type": "abc", "negative": "-1"},
    "bool": {"inf": "inf", "huge": "2", "wrong_type": "abc", "negative": "-1"},
    "list": {"inf": "[inf]", "huge": "[1000000000]", "wrong_type": "[abc]", "negative": "[-1]"},
    "str": {"inf": "inf", "huge": "1e30", "wrong_type": "[1,2]", "negative": "-1"},
}

# Free-form strings (names and paths): "inf", "1e30" and "-1" are legitimate names or paths.
_FREE_TEXT = ("inf", "huge", "negative")
#: (key, case) pairs whose value is legitimately allowed, and why.
ALLOWED = {
    **{(key, case): "a free-form name" for key in ("logger.project",) for case in _FREE_TEXT},
    **{
        (key, case): "a free-form name or null"
        for key in ("logger.exp_name", "logger.group")
        for case in _FREE_TEXT
    },
    **{
        (key, case): "a path; prepare_run checks that it exists"
        for key in ("resume", "checkpoint.buffer_dir")
        for case in _FREE_TEXT
    },
    **{
        ("collector.ray_address", case): "a Ray address, checked by Ray when kind=ray"
        for case in _FREE_TEXT
    },
}


def _kind(annotation) -> str:
    kind, _ = type_of(annotation)
    if kind is bool:
        return "bool"
    if kind is int:
        return "int"
    if typing.get_origin(kind) is list:
        return "list"
    if kind is str:
        return "str"
    return "number"  # float, and the temperatures typed Any


def _fields(schema: type, path: str = ""):
    """(dotted key, schema, field name, kind) of every leaf field; algo is walked separately."""
    hints = typing.get_type_hints(schema)
    for declared in dataclasses.fields(schema):
        key = f"{path}.{declared.name}" if path else declared.name
        if declared.name == "algo" and schema is Config:
            continue
        if dataclasses.is_dataclass(hints[declared.name]):
            yield from _fields(hints[declared.name], key)
        else:
            yield key, schema, declared.name, _kind(hints[declared.name])


def _all_fields():
    """Every field of Config, and of each registered algorithm's schema (by algo.name)."""
    for key, schema, name, kind in _fields(Config):
        yield "cdpp", key, schema, name, kind
    for algo, algo_schema in schemas().items():
        for key, schema, name, kind in _fields(algo_schema, "algo"):
            if key != "algo.name":
                yield algo, key, schema, name, kind


FIELDS = list(_all_fields())
#: The fast tier keeps one bad value of every key, a negative one (the project's own range rules,
#: where the wrong type would mostly test OmegaConf's type check); the full suite has all four
#: (about 350 cases, each building the structured config: some 20 s of the fast tier's worker time).
FAST_CASE = "negative"
FUZZ = [
    pytest.param(
        algo,
        key,
        kind,
        case,
        id=f"{algo}:{key}={case}",
        marks=() if case == FAST_CASE else pytest.mark.slow,
    )
    for algo, key, _, _, kind in FIELDS
    for case in CASES[kind]
]


def _config(algo: str):
    return OmegaConf.structured(Config(algo=schemas()[algo](name=algo)))


def _apply(cfg, key: str, text: str) -> None:
    """The override ``key=text`` as the command line applies it."""
    value = OverridesParser.create().parse_override(f"{key}={text}").value()
    check_override_values(cfg, [f"{key}={text}"])
    OmegaConf.update(cfg, key, value)


@pytest.mark.parametrize(("algo", "key", "kind", "case"), FUZZ)
def test_every_bad_value_is_refused_naming_the_key(algo, key, kind, case) -> None:
    cfg = _config(algo)
    text = CASES[kind][case]
    if (key, case) in ALLOWED:
        _apply(cfg, key, text)
        validate_config(cfg)  # legitimately allowed: ALLOWED says why
        return
    with pytest.raises((ValueError, OmegaConfBaseException)) as info:
        _apply(cfg, key, text)
        validate_config(cfg)
    if isinstance(info.value, ConfigError):
        assert str(info.value).startswith(f"{key}="), str(info.value)
    else:  # OmegaConf's type check, as the command line shows it: one line naming the key
        line = one_line_hydra_error(info.value)
        assert line.startswith((f"{key}: ", f"{key}[")) and "\n" not in line, line


def test_the_fuzz_covers_every_field_of_every_schema() -> None:
    keys = {(algo, key) for algo, key, *_ in FIELDS}
    assert ("cdpp", "optim.utd_ratio") in keys and ("td3", "algo.policy_noise") in keys
    assert ("sac", "algo.alpha_init") in keys and ("cdpp_b", "algo.eta") in keys
    assert len(FUZZ) == 4 * len(FIELDS)
    # ALLOWED names only real cases.
    assert set(ALLOWED) <= {(key, case) for _, key, *_ in FIELDS for case in CASES["str"]}


@pytest.mark.parametrize(("algo", "key", "schema", "name", "kind"), FIELDS)
def test_every_field_has_a_doc_and_every_number_an_upper_bound(algo, key, schema, name, kind):
    doc = doc_of(schema, name)
    assert doc and "\n" not in doc, key
    if kind in ("number", "int", "list"):
        rule = rule_of(schema, name)
        assert rule.le is not None or rule.lt is not None, f"{key} has no upper bound"
