"""The bottom of the app's configuration: what every schema and every check is made of.

:func:`setting` declares a schema field with its :class:`Rule` (the values it allows beyond its
type) and its one-line doc; :func:`doc_of`, :func:`rule_of` and :func:`type_of` read them back;
:class:`ConfigError` is the error of a value out of its range, with the one-line ``key=value is
invalid: what is allowed`` message of :func:`fail`; :func:`one_line` is how any error becomes
the one line the app prints. The algorithms' schemas
(:mod:`torchrl_cdpp.app.algorithms`), the device checks (:mod:`torchrl_cdpp.app.devices`) and
the run's config (:mod:`torchrl_cdpp.app.config`) all build on it, so it imports none of them:
of this package, only the core's temperature names.

Example:
    >>> import dataclasses
    >>> @dataclasses.dataclass
    ... class Demo:
    ...     rate: float = setting(0.1, gt=0, le=1, doc="a rate; at most 1")
    >>> rule_of(Demo, "rate").describe(float, nullable=False), doc_of(Demo, "rate")
    ('must be in (0, 1]', 'a rate; at most 1')
"""

from __future__ import annotations

import dataclasses
import math
import operator
import re
import types
import typing
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, NoReturn

from torchrl_cdpp.temperature import AUTO

__all__ = [
    "MISSING",
    "ConfigError",
    "Rule",
    "doc_of",
    "fail",
    "is_int",
    "is_list",
    "is_number",
    "one_line",
    "rule_of",
    "setting",
    "type_of",
]

# OmegaConf's marker for a mandatory value; spelled out to keep this module free of imports.
MISSING: Any = "???"


class ConfigError(ValueError):
    """A config value out of its allowed range; the message names key, value and rule."""


def fail(key: str, value: Any, allowed: str) -> NoReturn:
    """Raises the :class:`ConfigError` ``key=value is invalid: allowed``."""
    raise ConfigError(f"{key}={value!r} is invalid: {allowed}")


def one_line(err: BaseException, *, named: bool = False) -> str:
    """An error's message on one line: its first line that says something, white space folded.

    A library's message may span several lines, the first saying what went wrong and the rest
    details for developers; the app's own errors are one line each. The error's type names it
    when it says nothing; with ``named``, the type's name comes first.

    Example:
        >>> one_line(ValueError("  bad   value" + chr(10) + "  detail for developers"))
        'bad value'
        >>> one_line(KeyError(), named=True), one_line(OSError("disk full"), named=True)
        ('KeyError', 'OSError: disk full')
    """
    lines = (" ".join(line.split()) for line in str(err).splitlines())
    text = next((line for line in lines if line), "")
    if named and text:
        return f"{type(err).__name__}: {text}"
    return text or type(err).__name__


def is_int(value: Any) -> bool:
    """An int that is not a bool."""
    return isinstance(value, int) and not isinstance(value, bool)


def is_number(value: Any) -> bool:
    """An int or a float that is not a bool."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def is_list(value: Any) -> bool:
    """An iterable that is not a string (a list, a tuple, an OmegaConf ListConfig)."""
    return isinstance(value, Iterable) and not isinstance(value, str)


@dataclass(frozen=True)
class Rule:
    """The values a config key allows, beyond the type its annotation gives.

    The field's annotation says the type: ``int`` (not bool), ``float`` (an int or a float),
    ``bool``, ``str`` (non-empty unless ``choices``), ``list[int]`` (non-empty), and
    ``X | None`` for a key that may be null. A key typed ``Any`` says it with ``auto``.

    Attributes:
        ge, gt, le, lt: bounds of a number (of every element of a list).
        choices: the allowed values (a callable returning them, for names defined later).
        auto: a temperature: a number within the bounds, ``"auto"`` or null.
        pattern: a regular expression the whole string must match.
        message: what is allowed, when the generated wording would say less (e.g. a pattern).

    Example:
        >>> Rule(gt=0, le=1).describe(float, nullable=False)
        'must be in (0, 1]'
        >>> Rule(ge=1).admits(0, int, nullable=False)
        False
    """

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple | Callable[[], tuple] | None = None
    auto: bool = False
    pattern: str | None = None
    message: str | None = None

    def _choices(self) -> tuple:
        return self.choices() if callable(self.choices) else self.choices

    def _within(self, value: Any) -> bool:
        # inf and NaN fail here for every schema, whatever its bounds (NaN fails every compare).
        if isinstance(value, float) and not math.isfinite(value):
            return False
        checks = ((self.ge, operator.ge), (self.gt, operator.gt), (self.le, operator.le))
        checks += ((self.lt, operator.lt),)
        return all(bound is None or compare(value, bound) for bound, compare in checks)

    def _bounds(self) -> str:
        """The bounds in words: ``> 0``, ``in (0, 1]``, ``in the open interval (0, 1)``."""
        low = next(((op, b) for op, b in ((">=", self.ge), (">", self.gt)) if b is not None), None)
        high = next(((op, b) for op, b in (("<=", self.le), ("<", self.lt)) if b is not None), None)
        if low and high:
            if low[0] == ">" and high[0] == "<":
                return f"in the open interval ({_shown(low[1])}, {_shown(high[1])})"
            left, right = "[("[low[0] == ">"], "])"[high[0] == "<"]
            return f"in {left}{_shown(low[1])}, {_shown(high[1])}{right}"
        op, bound = low or high
        return f"a finite number {op} {_shown(bound)}" if high is None else f"{op} {_shown(bound)}"

    def admits(self, value: Any, kind: Any, nullable: bool) -> bool:
        """Whether ``value`` is allowed for a field of type ``kind`` (``nullable``: may be null)."""
        if value is None:
            return nullable or self.auto  # a null temperature: the algorithm resolves it
        if self.choices is not None:
            return value in self._choices()
        if self.auto:
            return value == AUTO or (is_number(value) and self._within(value))
        if kind is bool:
            return isinstance(value, bool)
        if kind is int:
            return is_int(value) and self._within(value)
        if typing.get_origin(kind) is list:
            values = list(value) if is_list(value) else []
            return bool(values) and all(is_int(v) and self._within(v) for v in values)
        if kind is str:
            return (
                isinstance(value, str)
                and bool(value.strip())
                and (self.pattern is None or re.fullmatch(self.pattern, value) is not None)
            )
        return is_number(value) and self._within(value)

    def describe(self, kind: Any, nullable: bool) -> str:
        """What is allowed, in the words of the error messages."""
        if self.message is not None:
            return self.message
        if self.choices is not None:
            return "must be one of " + ", ".join(repr(c) for c in self._choices())
        if self.auto:
            return f"must be a number {self._bounds()}, '{AUTO}' or null"
        if kind is bool:
            return "must be true or false"
        if kind is int:
            return f"must be an integer {self._bounds()}"
        if typing.get_origin(kind) is list:
            return f"must be a non-empty list of integers {self._bounds()}"
        if kind is str:
            return (
                "must be null or a non-empty string" if nullable else "must be a non-empty string"
            )
        return f"must be {self._bounds()}"


def _shown(bound: float) -> str:
    """A bound as the messages write it: ``1e9`` for a large power of ten, ``100`` for 100.0."""
    if bound >= 10**4 and math.log10(bound).is_integer():
        return f"1e{int(math.log10(bound))}"
    if isinstance(bound, float) and bound.is_integer() and bound >= 1:
        return str(int(bound))
    return repr(bound)


def setting(
    default: Any = dataclasses.MISSING,
    *,
    doc: str,
    factory: Callable | None = None,
    **rule,
) -> Any:
    """A dataclass field with its :class:`Rule` and its one-line ``doc`` for users.

    ``setting(0.99, gt=0, le=1, doc="discount factor")``. The doc says what the key does and,
    for a bounded key, why the bound is where it is; it is the field's ``metadata["doc"]``
    (:func:`doc_of`), from which the documentation's key table is generated. A subclass that
    only changes a default writes ``name: type = value``: the rule and doc of the nearest base
    class that declares them apply.

    Example:
        >>> import dataclasses
        >>> @dataclasses.dataclass
        ... class Demo:
        ...     rate: float = setting(0.1, gt=0, le=1, doc="a rate; at most 1")
        >>> doc_of(Demo, "rate")
        'a rate; at most 1'
    """
    if not doc or "\n" in doc:
        raise ValueError(f"setting(doc=...) must be one non-empty line, got {doc!r}")
    metadata = {"rule": Rule(**rule), "doc": doc}
    if factory is not None:
        return field(default_factory=factory, metadata=metadata)
    return field(default=default, metadata=metadata)


def type_of(annotation: Any) -> tuple[Any, bool]:
    """``(type, nullable)`` of a field annotation (``int | None`` -> ``(int, True)``)."""
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return (args[0] if len(args) == 1 else Any), True
    return annotation, False


def _inherited(schema: type, name: str, entry: str) -> Any:
    """Metadata ``entry`` of field ``name``: its own, else that of the nearest base declaring it.

    A subclass that only changes a default (``name: type = value``) keeps its base's rule and doc.
    """
    for cls in schema.__mro__:
        declared = getattr(cls, "__dataclass_fields__", {}).get(name)
        if declared is not None and entry in declared.metadata:
            return declared.metadata[entry]
    return None


def doc_of(schema: type, name: str) -> str | None:
    """The one-line doc of field ``name``: its own, else that of the nearest base declaring one."""
    return _inherited(schema, name, "doc")


def rule_of(schema: type, name: str) -> Rule | None:
    """The rule of field ``name``: its own, else that of the nearest base class declaring one."""
    return _inherited(schema, name, "rule")
