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

``frames`` is the last step in ``metrics.csv`` (0 without one). ``updates`` is counted from
``metrics.csv`` too: the app logs the ``train/loss_*`` keys for each collected batch it learned
from, so the updates are those batches times the updates each batch owes
(``optim.utd_ratio * collector.frames_per_batch``); ``expected_updates`` is what an
uninterrupted run of the same config makes to ``frames`` (the app's own count,
``torchrl_cdpp.app.schedule.updates_in_run``). A resume that refilled its replay buffer before
learning again shows as fewer updates. Both are null where the count is not exact: a fractional
number of updates per batch, or a config that lacks the schedule's keys.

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


def total_frames(run_dir: Path) -> int | None:
    """The run's budget, ``collector.total_frames`` of its saved config (None: no config)."""
    cfg = saved_config(run_dir)
    return None if cfg is None else int(cfg["collector"]["total_frames"])


class _Metrics:
    """What ``metrics.csv`` says: its last step, its last evaluation, the batches learned from."""

    def __init__(self, run_dir: Path):
        self.last, self.last_eval, learned = 0, None, set()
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
                        learned.add(step)  # one step per batch, however many loss keys
        self.learned_batches = len(learned)


def counted_updates(cfg: dict, metrics: _Metrics) -> tuple[int | None, int | None]:
    """``(updates, expected_updates)`` from the logged batches and the config's schedule.

    Both None where the count would not be exact: a fractional number of updates per batch
    (then batches differ in their updates), or a config without the schedule's keys.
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
    if per_batch != int(per_batch):
        return None, None
    expected = count_updates(schedule, start=0, end=metrics.last, learning_starts=learning_starts)
    return metrics.learned_batches * int(per_batch), expected


def _nonfinite_stop(run_dir: Path) -> str | None:
    """The non-finite stop's message in ``stdout.log``, or the marker checkpoint; else None."""
    log = run_dir / "stdout.log"
    if log.is_file():
        found = NONFINITE_MESSAGE.search(log.read_text(errors="replace"))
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
    updates, expected = counted_updates(cfg, metrics)
    reason = None
    if metrics.last_eval is not None and metrics.last_eval >= budget:
        status = "finished"
    elif (reason := _nonfinite_stop(run_dir)) is not None:
        status = "diverged"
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
            new = backfilled_status(run_dir)
            if new["updates"] is None:
                continue  # nothing more to say than the file says
            status = {**old, "updates": new["updates"], "expected_updates": new["expected_updates"]}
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
