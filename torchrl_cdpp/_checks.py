"""The validators of the core's hyperparameters, in one place.

Every public constructor of the core (:class:`~torchrl_cdpp.CDPPLoss`, the estimators, the
exploration policy, :class:`~torchrl_cdpp.temperature.AutoTemperature`) checks its arguments with
these functions before it builds anything, so a bad value fails at once with a ``ValueError``
that names the parameter, the value and what is allowed. Each returns the value it accepted,
normalised (a float for a number, ``"auto"`` for an adaptive temperature).

The soft-maximum operator's name is checked by :func:`torchrl_cdpp.operators.check_operator`,
beside the table of operators it reads. This module imports nothing from the package.

Example:
    >>> check_count(30)
    30
    >>> check_non_negative(-0.1, "noise_std")
    Traceback (most recent call last):
    ...
    ValueError: noise_std must be a finite number >= 0, got -0.1.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable
from typing import Any

import torch

__all__ = [
    "AUTO",
    "MC_DTYPES",
    "check_choice",
    "check_count",
    "check_flag",
    "check_mc_dtype",
    "check_non_negative",
    "check_positive",
    "check_target_entropy",
    "check_temperature",
    "check_unit_interval",
]

#: The value of ``eta`` / ``beta`` that asks for an adaptive temperature
#: (:class:`~torchrl_cdpp.temperature.AutoTemperature`).
AUTO = "auto"

#: The dtypes ``mc_dtype`` accepts, besides ``None`` (the critic parameters' own dtype).
MC_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def _number(value: Any) -> Any:
    """A one-element tensor as a Python number; anything else unchanged."""
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        return value.item()
    return value


def _is_finite_number(value: Any) -> bool:
    # numbers.Real: Python and NumPy numbers; bool is excluded (True is not a hyperparameter).
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def check_count(value: Any, name: str = "num_samples") -> int:
    """Validates a count such as the Monte Carlo sample count ``m``: an integer >= 1."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}.")
    return value


def check_flag(value: Any, name: str) -> bool:
    """Validates a switch such as ``separate_losses``: ``True`` or ``False``, nothing else.

    ``1`` or ``"yes"`` are refused: a switch given a number is more likely a misplaced argument.

    Example:
        >>> check_flag(1, "separate_losses")
        Traceback (most recent call last):
        ...
        ValueError: separate_losses must be True or False, got 1.
    """
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be True or False, got {value!r}.")
    return value


def check_positive(value: Any, name: str) -> float:
    """Validates a finite number > 0 (a fixed ``eta``, a step size)."""
    if isinstance(value, torch.Tensor) and value.numel() != 1:
        raise ValueError(f"{name} must be a scalar, got a tensor of shape {tuple(value.shape)}.")
    value = _number(value)
    if not (_is_finite_number(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}.")
    return float(value)


def check_non_negative(value: Any, name: str) -> float:
    """Validates a finite number >= 0 (``noise_std``, ``alpha``)."""
    value = _number(value)
    if not (_is_finite_number(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}.")
    return float(value)


def check_unit_interval(value: Any, name: str) -> float:
    """Validates a number in ``(0, 1]`` (a discount factor, an averaging weight)."""
    value = _number(value)
    if not (_is_finite_number(value) and 0 < value <= 1):
        raise ValueError(f"{name} must be in (0, 1], got {value!r}.")
    return float(value)


def check_temperature(value: Any, name: str, *, allow_zero: bool = False) -> float | str:
    """Validates a temperature: a finite number (> 0, or >= 0 with ``allow_zero``) or ``"auto"``.

    Example:
        >>> check_temperature("auto", "eta")
        'auto'
        >>> check_temperature("fast", "eta")
        Traceback (most recent call last):
        ...
        ValueError: eta must be a finite number > 0 or 'auto', got 'fast'.
    """
    if isinstance(value, str) and value == AUTO:
        return AUTO
    value = _number(value)
    if not (_is_finite_number(value) and (value >= 0 if allow_zero else value > 0)):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be a finite number {bound} or {AUTO!r}, got {value!r}.")
    return float(value)


def check_target_entropy(value: Any, name: str) -> float:
    """Validates a target normalised entropy: a number strictly between 0 and 1."""
    if not (_is_finite_number(value) and 0 < value < 1):
        raise ValueError(f"{name} must be a number in the open interval (0, 1), got {value!r}.")
    return float(value)


def check_mc_dtype(mc_dtype: Any, name: str = "mc_dtype") -> torch.dtype | None:
    """Validates ``mc_dtype``: ``None`` or one of :data:`MC_DTYPES`.

    Example:
        >>> check_mc_dtype(torch.bfloat16)
        torch.bfloat16
        >>> check_mc_dtype("bfloat16")
        Traceback (most recent call last):
        ...
        ValueError: mc_dtype must be None (the critic's own dtype), torch.float32, torch.bfloat16 or torch.float16, got 'bfloat16'.
    """
    if mc_dtype is None or (isinstance(mc_dtype, torch.dtype) and mc_dtype in MC_DTYPES):
        return mc_dtype
    raise ValueError(
        f"{name} must be None (the critic's own dtype), torch.float32, torch.bfloat16 or "
        f"torch.float16, got {mc_dtype!r}."
    )


def check_choice(value: Any, name: str, choices: Iterable[Any]) -> Any:
    """Validates that ``value`` is one of ``choices``.

    Example:
        >>> check_choice("huber", "loss_function", ("l1", "l2", "smooth_l1"))
        Traceback (most recent call last):
        ...
        ValueError: loss_function must be one of ('l1', 'l2', 'smooth_l1'), got 'huber'.
    """
    choices = tuple(choices)
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}.")
    return value
