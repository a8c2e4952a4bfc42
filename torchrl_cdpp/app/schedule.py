"""The update schedule: which collected batches are learned from, and how many updates each owes.

One rule, :func:`updates_for_batch`, decides it for the training loop
(:meth:`torchrl_cdpp.app.trainer.Trainer.learn`) and for every count made without running the loop: the
validation's "does this run learn at all" and the count an uninterrupted run makes, which each
run's ``status.json`` records beside its own (:func:`updates_in_run`), a resume's "does the rest
of the run learn" (:func:`count_updates`), and where learning restarts after a resume that
refills the replay buffer (:func:`refill_until`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["Schedule", "count_updates", "refill_until", "updates_for_batch", "updates_in_run"]

#: Beyond this many learned-from batches the float sum's rounding is far below one update, and
#: the count is taken in closed form instead of batch by batch.
_EXACT_BATCHES = 1_000_000


def updates_for_batch(
    pending: float,
    *,
    frames: int,
    learning_starts: int,
    buffered: int,
    batch_size: int,
    owed: float,
) -> tuple[int, float]:
    """The updates a batch just stored makes now, and the fraction of one carried to the next.

    A batch is learned from once the frame counter (``frames``, this batch included) is past
    ``learning_starts`` and the buffer holds a batch; it then owes ``owed`` updates
    (``optim.utd_ratio`` times its frames), added to the ``pending`` ones carried over.

    Example:
        >>> updates_for_batch(0.5, frames=200, learning_starts=100, buffered=200, batch_size=64,
        ...                   owed=2.75)
        (3, 0.25)
        >>> updates_for_batch(0.5, frames=100, learning_starts=100, buffered=100, batch_size=64,
        ...                   owed=2.75)
        (0, 0.5)
    """
    if not (frames > learning_starts and buffered >= batch_size):
        return 0, pending
    pending += owed
    return int(pending), pending % 1


@dataclass(frozen=True)
class Schedule:
    """What the schedule depends on: batch frames, batch size, updates per frame, capacity."""

    frames_per_batch: int
    batch_size: int
    utd_ratio: float
    capacity: int

    @classmethod
    def of(cls, cfg: Any) -> Schedule:
        """The schedule of a run's config (``collector``, ``optim``, ``replay_buffer``)."""
        return cls(
            int(cfg.collector.frames_per_batch),
            int(cfg.optim.batch_size),
            float(cfg.optim.utd_ratio),
            int(cfg.replay_buffer.size),
        )


def count_updates(
    schedule: Schedule,
    *,
    start: int,
    end: int,
    learning_starts: int,
    buffered: int = 0,
    pending: float = 0.0,
    at_least: int | None = None,
) -> int:
    """The updates the batches collected from frame ``start`` until ``end`` make.

    Batches of ``frames_per_batch`` are collected while the counter is below ``end`` (the
    collector rounds up to whole batches); the buffer, holding ``buffered`` transitions at
    ``start``, grows by each batch up to its capacity. ``pending`` updates are carried in (a
    resume's). Counting stops at ``at_least`` when given.

    Example (a fresh run of 1000 frames, batches of 100, learning after 300 frames):
        >>> count_updates(Schedule(100, 64, 1.0, 5000), start=0, end=1000, learning_starts=300)
        700
    """
    per_batch, batch_size = schedule.frames_per_batch, schedule.batch_size
    if batch_size > schedule.capacity or end <= start:
        return 0
    batches = -(-(end - start) // per_batch)
    # Frames and buffer only grow, so the learned-from batches are the last ones, from the
    # first past both conditions of updates_for_batch.
    first = max(
        (learning_starts - start) // per_batch + 1, -(-(batch_size - buffered) // per_batch)
    )
    first = max(first, 1)
    count = batches - first + 1
    if count <= 0:
        return 0
    owed = schedule.utd_ratio * per_batch
    if count > _EXACT_BATCHES:
        made = int(pending + owed * count)
        return made if at_least is None else min(made, at_least)
    # The float sum the loop accumulates: 10 batches owing 0.1 each make 0.9999999999999999.
    made = 0
    for k in range(first, batches + 1):
        n, pending = updates_for_batch(
            pending,
            frames=start + k * per_batch,
            learning_starts=learning_starts,
            buffered=min(buffered + k * per_batch, schedule.capacity),
            batch_size=batch_size,
            owed=owed,
        )
        made += n
        if at_least is not None and made >= at_least:
            break
    return made


def updates_in_run(cfg: Any, *, end: int | None = None, at_least: int | None = 1) -> int:
    """The gradient updates a fresh run of ``cfg`` makes until frame ``end`` (default: its
    ``collector.total_frames``), counted up to ``at_least`` (``None``: all of them)."""
    return count_updates(
        Schedule.of(cfg),
        start=0,
        end=int(cfg.collector.total_frames if end is None else end),
        learning_starts=int(cfg.collector.init_random_frames),
        at_least=at_least,
    )


def refill_until(schedule: Schedule, *, frames: int, total: int, init_random_frames: int) -> int:
    """Where learning restarts on a resume whose replay buffer must be refilled.

    The current policy refills ``min(init_random_frames, frames)`` transitions first, as many as
    the run had before learning began, but never so many that the run's last batch would come
    before learning restarts: the refill then shrinks to leave that batch to learn from.

    Example (a 6000-frame run stopped at 5050, warm-up 10000 frames, batches of 100):
        >>> refill_until(Schedule(100, 64, 1.0, 10**6), frames=5050, total=6000,
        ...              init_random_frames=10000)
        5950
    """
    per_batch = schedule.frames_per_batch
    batches_left = -(-(total - frames) // per_batch)
    refill = min(init_random_frames, frames, max(batches_left - 1, 0) * per_batch)
    return frames + refill
