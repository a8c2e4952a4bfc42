"""Backfill ``status.json`` into run directories written before the app wrote it.

    python benchmarks/backfill_status.py benchmarks/results/ablation60k [...] [--dry-run]

The analysis reads a run's outcome from its ``status.json`` (``torchrl_cdpp.analysis.loading``)
and searches no log. For a run that ended before the app wrote one, this reads what the run
left and writes the file once:

- "finished" when its ``metrics.csv`` has an ``eval/return`` at its config's
  ``collector.total_frames`` (the run's ``config.yaml``, else ``.hydra/config.yaml``);
- "diverged" when its ``stdout.log`` has the app's non-finite stop message (``<key> is not finite
  at frame <n> ...``, from ``trainer.Trainer.check_finite``) or it has a ``checkpoints/nonfinite.pt``;
  the message (as the app's own status.json gives it) or that file is the reason;
- "stopped" otherwise.

``frames`` is the last step in ``metrics.csv`` (0 without one). ``updates`` is counted from the
logs too. The app logs the ``train/loss_*`` keys for each collected batch it made updates for,
and with a whole number of updates per batch (``optim.utd_ratio * collector.frames_per_batch``)
each such batch made that many, except around a graceful stop (``stdout.log``: "stopping at
frame <n> with a checkpoint"): a stop before the batch's first update carries all of the
batch's updates, and one between its updates carries the rest, to the first batch learned from
after the resume, which makes them on top of its own under the same loss rows. So the count is
the logged batches times the updates per batch, plus one batch for each stop at a frame that
learns (past the warm-up, or past a refill's end) without loss rows and is followed by a learned
batch. ``expected_updates`` is what an uninterrupted run of the same config makes to ``frames``
(``torchrl_cdpp.app.schedule.count_updates``, the app's own count). A resume that refilled its
replay buffer before learning again shows as fewer updates. Both are null where the count is not
exact: a fractional number of updates per batch, a config that lacks the schedule's keys, a
diverged run (its last batch's updates are not logged), or a run that ended at a stop with loss
rows (its carried updates, some or none, were never made).

A run directory that has a ``status.json`` already is left as it is, so the app's own file
always wins, except that a file whose ``updates`` and ``expected_updates`` are both null (an
earlier backfill's) gets the counts where they can now be made; its other fields stay. Run it on
a suite that has ended: a run still writing would be marked "stopped".
"""

from __future__ import annotations

import argparse
import csv
import json
import re
from pathlib import Path

import yaml

from torchrl_cdpp.analysis.loading import STATUS_FILE
from torchrl_cdpp.app.rundir import write_status
from torchrl_cdpp.app.schedule import Schedule, count_updates

# trainer.Trainer.check_finite's message, to the end of its line: the reason the app's own status.json
# gives (tests/app/test_backfill_status.py checks that the message is still the app's).
NONFINITE_MESSAGE = re.compile(r"\S+ is not finite at frame \d+.*")
NONFINITE_CHECKPOINT = Path("checkpoints") / "nonfinite.pt"
# The app's graceful stop (trainer.Trainer.train) and a resume's refill note (resume.py): where
# updates were carried over, and where learning paused.
STOP_MESSAGE = re.compile(r"stopping at frame (\d+) with a checkpoint")
REFILL_MESSAGE = re.compile(
    r"refilling the replay buffer with the current policy until frame (\d+)"
)


def run_dirs(root: Path) -> list[Path]:
    """Every run directory under ``root``: one with a ``metrics.csv`` or Hydra's record."""
    found = {path.parent for path in root.rglob("metrics.csv")}
    found |= {path.parent.parent for path in root.rglob(".hydra/config.yaml")}
    return sorted(found)


def saved_config(run_dir: Path) -> dict | None:
    """The run's saved config (its ``config.yaml``, else ``.hydra/config.yaml``; None: none)."""
    for path in (run_dir / "config.yaml", run_dir / ".hydra" / "config.yaml"):
        if path.is_file():
            return yaml.safe_load(path.read_text())
    return None


class _Metrics:
    """What ``metrics.csv`` says: its last step, its last evaluation, the batches learned from."""

    def __init__(self, run_dir: Path):
        self.last, self.last_eval, self.learned = 0, None, set()
        path = run_dir / "metrics.csv"
        if path.is_file():
            with open(path, newline="") as f:
                for row in csv.DictReader(f):
                    step = int(float(row["step"]))
                    self.last = max(self.last, step)
                    if row["key"] == "eval/return":
                        self.last_eval = (
                            step if self.last_eval is None else max(self.last_eval, step)
                        )
                    elif row["key"].startswith("train/loss"):
                        self.learned.add(step)  # one step per batch, however many loss keys


def _carried_batches(log: str, learned: set[int], learning_starts: int) -> int | None:
    """The batches whose updates a graceful stop carried to a later batch's loss rows.

    ``log`` is ``stdout.log``; a refill note moves where learning starts until the next resume's.
    None where the run ended at a stop whose batch has loss rows (what it carried is unknown).
    """
    carried, starts = 0, learning_starts
    events = sorted(
        [(m.start(), "stop", int(m.group(1))) for m in STOP_MESSAGE.finditer(log)]
        + [(m.start(), "refill", int(m.group(1))) for m in REFILL_MESSAGE.finditer(log)]
    )
    for _, kind, frame in events:
        if kind == "refill":
            starts = frame
            continue
        later = any(step > frame for step in learned)
        if frame in learned:
            if not later:
                return None  # carried the rest of its batch, or nothing: never made either way
        elif frame > starts and later:
            carried += 1
        starts = learning_starts  # until the resume's own refill note, if it has one
    return carried


def counted_updates(
    cfg: dict, metrics: _Metrics, log: str, frames: int | None = None
) -> tuple[int | None, int | None]:
    """``(updates, expected_updates)`` to ``frames`` (default: the last logged step) from the
    logged batches, the stops in ``log`` and the config's schedule (see the module docstring).

    Both None where the count would not be exact: a fractional number of updates per batch
    (then batches differ in their updates), a config without the schedule's keys, or a run that
    ended at a stop with loss rows.
    """
    try:
        schedule = Schedule(
            int(cfg["collector"]["frames_per_batch"]),
            int(cfg["optim"]["batch_size"]),
            float(cfg["optim"]["utd_ratio"]),
            int(cfg["replay_buffer"]["size"]),
        )
        learning_starts = int(cfg["collector"]["init_random_frames"])
    except (KeyError, TypeError, ValueError):
        return None, None
    per_batch = schedule.utd_ratio * schedule.frames_per_batch
    carried = _carried_batches(log, metrics.learned, learning_starts)
    if per_batch != int(per_batch) or carried is None:
        return None, None
    end = metrics.last if frames is None else frames
    expected = count_updates(schedule, start=0, end=end, learning_starts=learning_starts)
    return (len(metrics.learned) + carried) * int(per_batch), expected


def _log(run_dir: Path) -> str:
    """The run's ``stdout.log`` ("" without one)."""
    path = run_dir / "stdout.log"
    return path.read_text(errors="replace") if path.is_file() else ""


def _nonfinite_stop(run_dir: Path) -> str | None:
    """The non-finite stop's message in ``stdout.log``, or the marker checkpoint; else None."""
    found = NONFINITE_MESSAGE.search(_log(run_dir))
    if found:
        return found.group(0)
    if (run_dir / NONFINITE_CHECKPOINT).is_file():
        return str(NONFINITE_CHECKPOINT)
    return None


def backfilled_status(run_dir: Path) -> dict:
    """The ``status.json`` fields this run's files support (see the module docstring)."""
    metrics = _Metrics(run_dir)
    cfg = saved_config(run_dir)
    if cfg is None:
        raise FileNotFoundError(f"{run_dir}: no config.yaml to read collector.total_frames from")
    budget = int(cfg["collector"]["total_frames"])
    updates, expected = counted_updates(cfg, metrics, _log(run_dir))
    reason = None
    if metrics.last_eval is not None and metrics.last_eval >= budget:
        status = "finished"
    elif (reason := _nonfinite_stop(run_dir)) is not None:
        status = "diverged"
        updates = expected = None  # the diverged batch's updates were made, never logged
    else:
        status = "stopped"
    return {
        "status": status,
        "frames": metrics.last,
        "updates": updates,
        "expected_updates": expected,
        "reason": reason,
    }


def _counts_unknown(path: Path) -> dict | None:
    """The file's fields where it counts no updates (an earlier backfill's), else None."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None  # not ours to mend: the analysis names the file
    if not isinstance(data, dict):
        return None
    unknown = data.get("updates") is None and data.get("expected_updates") is None
    return data if unknown else None


def backfill(root: Path, dry_run: bool = False) -> dict[Path, dict]:
    """Writes ``status.json`` into each run directory under ``root`` that lacks one, and the
    update counts into one that has none; returns what it wrote (or would write), by directory."""
    written = {}
    for run_dir in run_dirs(root):
        path = run_dir / STATUS_FILE
        if path.exists():
            old = _counts_unknown(path)
            if old is None:
                continue
            cfg = saved_config(run_dir)
            if (
                cfg is None
                or old.get("status") == "diverged"
                or not isinstance(old.get("frames"), int)
            ):
                continue  # nothing to count from, or nothing exact to say
            updates, expected = counted_updates(
                cfg, _Metrics(run_dir), _log(run_dir), old["frames"]
            )
            if updates is None:
                continue  # nothing more to say than the file says
            status = {**old, "updates": updates, "expected_updates": expected}
        else:
            status = backfilled_status(run_dir)
        written[run_dir] = status
        if not dry_run:
            write_status(run_dir, **status)  # the app's own writer: the same file a run writes
    return written


def main(argv: list[str] | None = None) -> dict[Path, dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("roots", type=Path, nargs="+", help="suite folders (or any folder above)")
    parser.add_argument("--dry-run", action="store_true", help="print, write nothing")
    args = parser.parse_args(argv)
    written = {}
    for root in args.roots:
        written |= backfill(root, args.dry_run)
    counts = {}
    for run_dir, status in written.items():
        counts[status["status"]] = counts.get(status["status"], 0) + 1
        if status["status"] != "finished":
            print(f"{run_dir}: {status['status']} at {status['frames']} ({status['reason']})")
        if status["updates"] != status["expected_updates"]:
            print(
                f"{run_dir}: {status['updates']} updates, "
                f"{status['expected_updates']} in an uninterrupted run"
            )
    verb = "would write" if args.dry_run else "wrote"
    print(f"{verb} {len(written)} status.json files: {counts}")
    return written


if __name__ == "__main__":
    main()
