"""Stopping safely: pre-emption signals and non-finite values.

A run that receives SIGTERM (a scheduler pre-empting it) or SIGINT (Ctrl-C) finishes the
update under way (the flag is polled between the updates of a batch), writes a checkpoint that
carries the batch's remaining updates, flushes its logs and exits with status 0, so that
``resume=<run dir>`` continues it. A second SIGINT interrupts at once.
"""

from __future__ import annotations

import math
import signal
from typing import Any

import torch

__all__ = ["EnvironmentFailed", "GracefulStop", "NonFiniteError", "first_non_finite"]


class EnvironmentFailed(RuntimeError):
    """The environment (or a collector worker stepping it) failed while the run collected."""


class NonFiniteError(FloatingPointError):
    """A loss or a parameter became NaN or infinite; the message names it and the step."""


class GracefulStop:
    """Context manager turning SIGTERM/SIGINT into a flag that the training loop polls.

    Example:
        >>> with GracefulStop() as stop:
        ...     bool(stop)  # True once SIGTERM or SIGINT arrived
        False
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self) -> None:
        self.requested: str | None = None
        self._previous = {}

    def _handle(self, signum, frame) -> None:
        self.requested = signal.Signals(signum).name
        # A second Ctrl-C means "now": restore Python's default KeyboardInterrupt.
        signal.signal(signal.SIGINT, signal.default_int_handler)

    def __enter__(self) -> GracefulStop:
        for sig in self.SIGNALS:
            try:
                self._previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: leave signals alone
                pass
        self.requested = None
        return self

    def __bool__(self) -> bool:
        return self.requested is not None

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def first_non_finite(value: Any, name: str = "") -> str | None:
    """The name of the first NaN or infinity in ``value``, or ``None`` when there is none.

    ``value``: a tensor, a number, or dicts, lists and tuples of them, whose entries are named
    ``name.key`` (``key`` alone at the top). Integer tensors and other values are finite.

    Example:
        >>> first_non_finite({"loss": torch.tensor(1.0), "net": {"w": torch.tensor([0, float("nan")])}})
        'net.w'
        >>> first_non_finite([1.0, 2], "rows") is None
        True
    """
    if isinstance(value, torch.Tensor):
        finite = not value.is_floating_point() or bool(torch.isfinite(value).all())
        return None if finite else name
    if isinstance(value, float):
        return None if math.isfinite(value) else name
    if isinstance(value, dict):
        items = value.items()
    elif isinstance(value, list | tuple):
        items = enumerate(value)
    else:
        return None
    for key, item in items:
        bad = first_non_finite(item, f"{name}.{key}" if name else str(key))
        if bad is not None:
            return bad
    return None
