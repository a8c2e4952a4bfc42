"""A suite's runs on disk: their directories, their ``status.json`` and their ``metrics.csv``.

A suite (what ``benchmarks/run_suite.py`` writes) holds one directory per run,
``<results>/<task>/<algo>/seed<k>/``, with the app's ``metrics.csv`` (long format: ``step, key,
value``) and, from the app that writes it on, ``status.json``: how the run ended, as data
(:class:`RunStatus`). This module reads both and decides which runs the tables rest on
(:func:`split_runs`): the complete ones. The rest reshapes the long format into the ``step x
(algo, seed)`` tables the statistics and plots work on (:func:`curves`), and names the
diagnostics the analysis shows (:data:`DIAGNOSTICS`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import pandas as pd

# The file a run writes in its directory when it ends (and while it runs), and its statuses.
STATUS_FILE = "status.json"
STATUSES = ("finished", "stopped", "diverged", "running")


class Diagnostic(NamedTuple):
    """A diagnostic the app logs, and how the analysis shows it (a plot and a table)."""

    key: str  # in metrics.csv
    name: str  # plot file: <name>_<task>.png
    ylabel: str
    title: str
    heading: str  # above its table in summary.md
    digits: int


# Every diagnostic the summary tabulates and plots, in the summary's order.
DIAGNOSTICS = (
    Diagnostic(
        "diag/overestimation",
        "overestimation",
        "predicted value - MC discounted return",
        "overestimation",
        "Overestimation (`diag/overestimation`: predicted value minus Monte Carlo discounted "
        "return), per run mean, then mean +- std over seeds:",
        1,
    ),
    Diagnostic(
        "diag/policy_shift",
        "policy_shift",
        "mean ||mu(s) - mu_prev(s)|| on fixed replay states",
        "policy shift between evaluations",
        "Policy shift (`diag/policy_shift`: mean L2 distance between the deterministic actions "
        "of consecutive evaluations on fixed replay states), per run mean, then mean +- std "
        "over seeds:",
        2,  # shifts are fractions of the action range
    ),
    Diagnostic(
        "train/sampling_entropy",
        "sampling_entropy",
        "H(eq. 22) / log(m + 1)",
        "normalised sampling entropy",
        "Normalised entropy of the Boltzmann sampling distribution (`train/sampling_entropy`; "
        "1 = uniform, i.e. plain Gaussian noise around the actor), per run mean, then mean +- "
        "std over seeds:",
        3,
    ),
    Diagnostic(
        "train/mellowmax_entropy",
        "mellowmax_entropy",
        "H(softmax(eta Psi)) / log(m + 1)",
        "normalised Mellowmax entropy",
        "Normalised entropy of the Mellowmax weights over the next-state set "
        "(`train/mellowmax_entropy`; 1 = Mellowmax is the mean), per run mean, then mean +- std "
        "over seeds:",
        3,
    ),
    Diagnostic(
        "train/kl_term",
        "kl_term",
        "Psi(s, a) - M_eta(s)",
        "relative-entropy term",
        "Relative-entropy term of the target (`train/kl_term`: Psi^-(s, a) - M_eta(s), before "
        "alpha), per run mean, then mean +- std over seeds:",
        3,
    ),
    Diagnostic(
        "diag/action_grad_norm",
        "action_grad_norm",
        "||dPsi/da|| at mu(s), online critic",
        "action-gradient norm on fixed replay states",
        "Action-gradient norm of the online critic at the actor's action (`diag/action_grad_norm`, "
        "fixed replay states), per run mean, then mean +- std over seeds:",
        3,
    ),
    Diagnostic(
        "diag/local_curvature",
        "local_curvature",
        "Psi(s, mu(s)) - mean_e Psi(s, mu(s) + e)",
        "local curvature of the critic around mu(s)",
        "Local curvature of the online critic (`diag/local_curvature`: Psi(s, mu(s)) minus its "
        "mean over fixed noise of std 0.1 around mu(s), clamped to the action bounds), per run "
        "mean, then mean +- std over seeds:",
        3,
    ),
)


class RunStatus(NamedTuple):
    """A run's ``status.json``: how it ended, at how many frames, after how many updates.

    ``expected_updates`` is what an uninterrupted run of the same config makes to ``frames``; a
    resume that dropped or repeated updates shows as a difference (:func:`updates_differ`).
    ``updates`` and ``expected_updates`` are None where the file does not know them (a status
    backfilled from an older run's logs).
    """

    status: str  # one of STATUSES
    frames: int
    updates: int | None
    expected_updates: int | None
    reason: str | None  # why it stopped or diverged, in the app's words


def _field(data: dict, key: str, kind: type, path: Path, nullable: bool = True):
    """``data[key]`` checked against ``kind`` (None allowed where ``nullable``)."""
    value = data.get(key)
    # bool is an int to isinstance, never a count of frames or updates.
    if (value is None and nullable) or (isinstance(value, kind) and not isinstance(value, bool)):
        return value
    raise ValueError(f"{path}: {key!r} must be {kind.__name__}, got {value!r}")


def read_status(run_dir: Path) -> RunStatus | None:
    """The run's :class:`RunStatus`, or None where it has no ``status.json`` (an older run).

    A file that is not the schema's is an error naming the file, never a silent guess:

    >>> import tempfile
    >>> run = Path(tempfile.mkdtemp())
    >>> read_status(run) is None
    True
    >>> _ = (run / STATUS_FILE).write_text(
    ...     '{"status": "stopped", "frames": 3000, "updates": 2000, "expected_updates": 2000, '
    ...     '"reason": "SIGTERM"}'
    ... )
    >>> read_status(run)
    RunStatus(status='stopped', frames=3000, updates=2000, expected_updates=2000, reason='SIGTERM')
    >>> _ = (run / STATUS_FILE).write_text('{"status": "done", "frames": 3000}')
    >>> read_status(run)
    Traceback (most recent call last):
    ...
    ValueError: .../status.json: 'status' must be one of ('finished', 'stopped', 'diverged', 'running'), got 'done'
    """
    path = Path(run_dir) / STATUS_FILE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, got {data!r}")
    if data.get("status") not in STATUSES:
        raise ValueError(f"{path}: 'status' must be one of {STATUSES}, got {data.get('status')!r}")
    return RunStatus(
        data["status"],
        _field(data, "frames", int, path, nullable=False),
        _field(data, "updates", int, path),
        _field(data, "expected_updates", int, path),
        _field(data, "reason", str, path),
    )


def updates_differ(status: RunStatus | None) -> bool:
    """Whether the run made other than the updates an uninterrupted run makes (both known)."""
    return (
        status is not None
        and None not in (status.updates, status.expected_updates)
        and status.updates != status.expected_updates
    )


def run_dirs(task_dir: Path) -> dict[tuple[str, int], Path]:
    """Every run directory ``<task_dir>/<algo>/seed<k>/``, keyed ``(algo, k)``, started or not."""
    return {
        (path.parent.name, int(path.name.removeprefix("seed"))): path
        for path in sorted(Path(task_dir).glob("*/seed*"))
        if path.is_dir()
    }


def suite_algos(results: Path) -> list[str]:
    """The algorithms with at least one run directory in the suite."""
    return sorted({algo for task in _task_dirs(results) for algo, _ in run_dirs(task)})


def _task_dirs(results: Path) -> list[Path]:
    return sorted({path.parent.parent for path in Path(results).glob("*/*/seed*")})


def load_suite(results: Path) -> pd.DataFrame:
    """All runs of a suite as one DataFrame: ``task, algo, seed, step, key, value``."""
    frames = []
    for metrics in sorted(Path(results).glob("*/*/seed*/metrics.csv")):
        seed_dir = metrics.parent
        df = pd.read_csv(metrics)
        df["seed"] = int(seed_dir.name.removeprefix("seed"))
        df["algo"] = seed_dir.parent.name
        df["task"] = seed_dir.parent.parent.name
        frames.append(df)
    if not frames:
        raise FileNotFoundError(f"no <task>/<algo>/seed<k>/metrics.csv under {results}")
    return pd.concat(frames, ignore_index=True)


class LeftOut(NamedTuple):
    """A run that is not in the tables, and why."""

    status: str  # "diverged" (a non-finite stop) or "unfinished" (not finished at the budget)
    last_eval: int | None  # its last eval/return step (None: no evaluation yet)
    detail: str  # what its status.json says beyond that ("" where it has none)


def read_statuses(task_dir: Path) -> dict[tuple[str, int], RunStatus | None]:
    """Every run directory of the task (:func:`run_dirs`) and its :func:`read_status`."""
    return {run: read_status(path) for run, path in run_dirs(task_dir).items()}


def split_runs(task_df: pd.DataFrame, statuses: dict, frames: int | None = None):
    """The task's complete runs, and every other run as a :class:`LeftOut`.

    ``statuses``: every run directory of the task with its status (:func:`read_statuses`);
    ``frames``: the final budget (default: the latest evaluation step of any run in
    ``task_df``). A run with a ``status.json`` is complete when it says "finished" and its last
    evaluation is at ``frames`` or beyond, "diverged" when it says so, and "unfinished"
    otherwise (running, stopped, or finished short of ``frames``). A run without one (written
    before the app wrote the file) is complete when its last evaluation is at ``frames`` and
    "unfinished" otherwise: its logs are not searched for a reason, so an older diverged run
    reads as unfinished until ``benchmarks/backfill_status.py`` gives it a status.

    Returns ``(rows of task_df of the complete runs, {(algo, seed): LeftOut})``.
    """
    last = task_df[task_df["key"] == "eval/return"].groupby(["algo", "seed"])["step"].max()
    last = {run: int(step) for run, step in last.items()}
    target = max(last.values(), default=0) if frames is None else frames
    left_out = {}
    for run, status in statuses.items():
        step = last.get(run)
        reached = step is not None and step >= target
        if status is None:
            if not reached:
                left_out[run] = LeftOut("unfinished", step, "")
        elif status.status == "diverged":
            left_out[run] = LeftOut("diverged", step, status.reason or "")
        elif status.status != "finished":
            detail = status.status + (f": {status.reason}" if status.reason else "")
            left_out[run] = LeftOut("unfinished", step, detail)
        elif not reached:  # its own budget was below the suite's
            left_out[run] = LeftOut("unfinished", step, f"finished at {status.frames} frames")
    keep = ~task_df.set_index(["algo", "seed"]).index.isin(list(left_out))
    return task_df[keep], left_out


def curves(df: pd.DataFrame, key: str) -> pd.DataFrame:
    """The ``step x (algo, seed)`` table of one metric (NaN where a run has no value)."""
    rows = df[df["key"] == key]
    return rows.pivot_table(index="step", columns=["algo", "seed"], values="value")


def algos(table) -> list[str]:
    """The sorted algorithms of an ``(algo, seed)``-column table or -indexed Series."""
    keys = table.index if getattr(table, "ndim", 2) == 1 else table.columns
    return sorted({algo for algo, _ in keys})


def first_values(runs: pd.DataFrame) -> pd.Series:
    """Each run's (column's) first non-missing value (NaN for an empty column)."""
    return runs.bfill().iloc[0]


def last_values(runs: pd.DataFrame) -> pd.Series:
    """Each run's (column's) last non-missing value (NaN for an empty column)."""
    return runs.ffill().iloc[-1]
