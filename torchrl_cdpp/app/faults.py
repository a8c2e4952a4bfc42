"""Stopping safely: pre-emption signals and non-finite values.

A run that receives SIGTERM (a scheduler pre-empting it) or SIGINT (Ctrl-C) finishes the
update under way (the flag is polled between the updates of a batch), writes a checkpoint that
carries the batch's remaining updates, flushes its logs and exits with status 0, so that
``resume=<run dir>`` continues it. A second SIGINT interrupts at once.
"""

from __future__ import annotations

import signal
from collections.abc import Iterable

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


def first_non_finite(named: Iterable[tuple[str, torch.Tensor]]) -> str | None:
    """Name of the first tensor with a NaN or infinite entry, or ``None``."""
    for name, value in named:
        if not bool(torch.isfinite(value).all()):
            return name
    return None
