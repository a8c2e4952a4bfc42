"""A collector worker that dies ends the run with a named error within a second, not a hang.

With ``collector.kind=multi_sync`` or ``multi_async`` the learner waits on its workers in two
places: for the next batch, and for each worker's acknowledgement of new weights. A worker that
is killed (``kill -9``, the out-of-memory killer) never answers, and the learner, blocked in a
queue read, would wait forever, deaf to SIGTERM (its handler runs, and the read resumes).

:class:`WorkerWatchdog` watches the workers from a thread. Once one has died, the next of those
two waits, or the one under way, ends with :class:`WorkerDied`: the thread signals the process
(SIGUSR1), and the handler raises inside the wait only (:meth:`WorkerWatchdog.waiting`), so that
no update is cut in half and the run's state stays one a checkpoint can hold.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading

from torchrl_cdpp.app.faults import EnvironmentFailed

__all__ = ["WorkerDied", "WorkerWatchdog"]


class WorkerDied(EnvironmentFailed):
    """A collector worker process ended with a failure while the run used it."""


class WorkerWatchdog:
    """Watches a collector's worker processes (none for the in-process kinds: then it is idle).

    Args:
        collector: a TorchRL collector; its worker processes are its ``procs``.
        poll_s: how often the workers are checked.
    """

    SIGNAL = signal.SIGUSR1

    def __init__(self, collector, poll_s: float = 0.5) -> None:
        self.procs = list(getattr(collector, "procs", None) or [])
        self.poll_s = poll_s
        self.dead: str | None = None
        self._waiting = False
        self._done = threading.Event()
        self._previous = None
        self._thread: threading.Thread | None = None

    def start(self) -> WorkerWatchdog:
        if not self.procs or threading.current_thread() is not threading.main_thread():
            return self
        self._previous = signal.signal(self.SIGNAL, self._on_signal)
        self._thread = threading.Thread(target=self._watch, name="worker-watchdog", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Before the collector shuts down (its workers then end on purpose)."""
        self._done.set()
        if self._thread is not None:
            self._thread.join(timeout=2 * self.poll_s)
            signal.signal(self.SIGNAL, self._previous)
            self._thread = None

    @contextlib.contextmanager
    def waiting(self):
        """A wait on the workers: where a dead worker's :class:`WorkerDied` may be raised."""
        self._raise_if_dead()
        self._waiting = True
        try:
            yield
        finally:
            self._waiting = False

    def _watch(self) -> None:
        while not self._done.wait(self.poll_s):
            for index, proc in enumerate(self.procs):
                code = proc.exitcode
                if code is not None and code != 0:  # 0: a worker that finished its frames
                    self.dead = (
                        f"collector worker {index} (pid {proc.pid}) died with exit code {code}"
                    )
                    os.kill(os.getpid(), self.SIGNAL)
                    return

    def _on_signal(self, signum, frame) -> None:
        if self._waiting:
            self._raise_if_dead()

    def _raise_if_dead(self) -> None:
        if self.dead is not None:
            raise WorkerDied(self.dead)
