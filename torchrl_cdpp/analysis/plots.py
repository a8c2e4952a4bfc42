"""The suite's figures: curves with a seed band, steps-to-threshold bars and interval estimates.

matplotlib is imported by the functions that draw (:func:`_pyplot`), with the Agg backend, so
that ``--no-plots`` and the modules that only need the tables never load it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from torchrl_cdpp.analysis.loading import DIAGNOSTICS, algos, curves
from torchrl_cdpp.analysis.statistics import CONFIDENCE, compare, measures, steps_by_algo

DPI = 110


def _pyplot():
    """matplotlib's pyplot on the Agg backend: the analysis draws to files, never to a screen."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=DPI)
    _pyplot().close(fig)


def _n_seeds(n: int) -> str:
    return f"{n} seed" if n == 1 else f"{n} seeds"


def symlog_threshold(table, spread: float = 10.0, floor: float = 1e-6) -> float | None:
    """Where a diagnostic's plot needs a symmetric-log y-axis: the linear range around 0 then.

    ``table`` is a :func:`~torchrl_cdpp.analysis.loading.curves` table. Each algorithm's level
    is the median of its mean curve's absolute values; levels below ``floor`` times the largest
    count as zero (an arm where the quantity vanishes by construction, up to float rounding), and
    so do all-NaN arms. When the largest level exceeds ``spread`` times the smallest remaining
    one (an arm whose critic grew far steeper than the others', say), a linear axis would flatten
    every other arm onto zero. The threshold is then the smallest level, rounded down to a power
    of ten (tick labels at whole decades): linear below it, logarithmic above. ``None``: the
    levels are within ``spread`` of each other, and a linear axis shows them.

    >>> nan = float("nan")
    >>> cols = pd.MultiIndex.from_tuples([("a", 0), ("b", 0)])
    >>> symlog_threshold(pd.DataFrame([[2.0, 60.0], [3.0, 80.0]], columns=cols))
    1.0
    >>> symlog_threshold(pd.DataFrame([[2.0, 6.0], [3.0, 8.0]], columns=cols)) is None
    True

    A zero arm (z), a rounding-noise arm (r) and an all-NaN arm (n) are left out; a and b: 0.04
    and 60:

    >>> cols = pd.MultiIndex.from_tuples([(name, 0) for name in ("z", "r", "n", "a", "b")])
    >>> rows = [[0.0, 2e-6, nan, 0.03, 60.0], [0.0, -1e-6, nan, 0.05, nan]]
    >>> symlog_threshold(pd.DataFrame(rows, columns=cols))
    0.01
    """
    levels = [float(table[algo].mean(axis=1).abs().median()) for algo in algos(table)]
    levels = [level for level in levels if level > 0]  # NaN > 0 is False: all-NaN arms go
    levels = [level for level in levels if level >= floor * max(levels, default=0.0)]
    if len(levels) < 2 or max(levels) <= spread * min(levels):
        return None
    return 10.0 ** math.floor(math.log10(min(levels)))


def bands_figure(df: pd.DataFrame, key: str, ylabel: str, title: str):
    """The figure of ``key``'s curves: per algorithm the mean over seeds and a +- std band.

    A diagnostic's y-axis is symmetric-log where :func:`symlog_threshold` says so (the return's
    never), starting at 0 for a quantity with no negative value.
    """
    table = curves(df, key)
    fig, ax = _pyplot().subplots(figsize=(6.5, 4))
    for algo in algos(table):
        runs = table[algo]
        # The same (population) standard deviation as the tables.
        mean, std = runs.mean(axis=1), runs.std(axis=1, ddof=0).fillna(0)
        line = ax.plot(mean.index, mean, label=f"{algo} ({_n_seeds(runs.shape[1])})")[0]
        ax.fill_between(mean.index, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    if key.startswith("diag/"):
        ax.axhline(0, color="black", lw=0.8)
    threshold = None if key == "eval/return" else symlog_threshold(table)
    if threshold is not None:
        ax.set_yscale("symlog", linthresh=threshold)
        ylabel += " (symlog)"
        if table.min().min() >= 0:  # NaN (no value) is not >= 0
            ax.set_ylim(bottom=0)  # a norm: no empty negative half
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


#: One line style per suite in :func:`suites_figure` (the colours tell the arms apart).
SUITE_STYLES = ("-", "--", "-.", ":")


def suites_figure(suites: Sequence[tuple[str, pd.DataFrame]], title: str):
    """Several suites' evaluation returns on one axis: per arm the mean over seeds and a +- std
    band, labelled ``<suite>: <arm> (<n> seeds)``, each suite in its own line style.

    ``suites`` pairs each suite's name with its complete runs of one task (``algo, seed, step,
    key, value`` rows, as :func:`~torchrl_cdpp.analysis.loading.split_runs` keeps them).
    """
    if len(suites) > len(SUITE_STYLES):
        raise ValueError(f"at most {len(SUITE_STYLES)} suites on one axis, got {len(suites)}")
    fig, ax = _pyplot().subplots(figsize=(7.5, 4.5))
    colour = 0
    for (name, df), style in zip(suites, SUITE_STYLES, strict=False):
        table = curves(df, "eval/return")
        for algo in algos(table):
            runs = table[algo]
            mean, std = runs.mean(axis=1), runs.std(axis=1, ddof=0).fillna(0)
            label = f"{name}: {algo} ({_n_seeds(runs.shape[1])})"
            ax.plot(mean.index, mean, style, color=f"C{colour % 10}", label=label)
            ax.fill_between(mean.index, mean - std, mean + std, color=f"C{colour % 10}", alpha=0.12)
            colour += 1
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return fig


def plot_bands(df: pd.DataFrame, key: str, ylabel: str, title: str, path: Path) -> None:
    """:func:`bands_figure`, saved to ``path``."""
    _save(bands_figure(df, key, ylabel, title), path)


def plot_suites(suites: Sequence[tuple[str, pd.DataFrame]], title: str, path: Path) -> None:
    """:func:`suites_figure`, saved to ``path``."""
    _save(suites_figure(suites, title), path)


def plot_threshold(df: pd.DataFrame, thresholds: Sequence[float], title: str, path: Path) -> None:
    """Fig. 4 style: per threshold, bars of the mean steps to it over the seeds that reached it."""
    fig, axes = _pyplot().subplots(
        1, len(thresholds), figsize=(6.5 * len(thresholds), 4), squeeze=False
    )
    for ax, threshold in zip(axes[0], thresholds, strict=True):
        steps = steps_by_algo(df, threshold)
        labels = [f"{algo}\n{runs.notna().sum()}/{len(runs)} reached" for algo, runs in steps]
        # Over the seeds that reached it, as in the threshold table; a bar of 0 where none did.
        means, stds = steps.mean().fillna(0), steps.std(ddof=0).fillna(0)
        ax.bar(labels, means, yerr=stds, capsize=4)
        ax.set_ylabel(f"steps to eval return >= {threshold:g}")
        ax.set_title(f"{title} {threshold:g}")
    fig.tight_layout()
    _save(fig, path)


def _interval_panel(ax, label: str, per_run: pd.Series, names: list[str], seed: int) -> None:
    """One measure's panel: per algorithm its runs (dots), mean (tick), bootstrap CI (band) and
    t-interval (line)."""
    for row, algo in enumerate(names):
        if algo not in per_run.index.get_level_values(0):
            continue
        c = compare(per_run[algo].to_numpy(), seed=seed)
        if not len(c.values):
            continue
        color = f"C{row}"  # the curves' colours: both plots take the algorithms sorted
        if c.t_interval:
            ax.plot(c.t_interval, [row, row], color=color, lw=1.2)
        if c.bootstrap_ci:
            ax.plot(c.bootstrap_ci, [row, row], color=color, lw=6, alpha=0.35)
        ax.plot([c.values.mean()], [row], "|", color=color, ms=14, mew=2)
        ax.plot(c.values, [row] * len(c.values), "o", color=color, ms=3.5, alpha=0.8)
    ax.set_title(label, fontsize=9)
    ax.grid(axis="x", alpha=0.3)


def plot_intervals(
    df: pd.DataFrame, budgets, last: int, title: str, path: Path, seed: int = 0, area=None
) -> None:
    """Interval estimates (rliable's style): per measure, each algorithm's runs, mean and CI."""
    panels = measures(df, budgets, last, area)
    returns = curves(df, "eval/return")
    names = algos(returns)
    seeds = returns.T.groupby(level=0).size()  # runs per algorithm
    fig, axes = _pyplot().subplots(
        1,
        len(panels),
        figsize=(3.2 * len(panels), 1.2 + 0.45 * len(names)),
        sharey=True,
        squeeze=False,
    )
    for ax, (label, per_run) in zip(axes[0], panels, strict=True):
        _interval_panel(ax, label, per_run, names, seed)
    axes[0][0].set_yticks(range(len(names)), [f"{a} (n={seeds[a]})" for a in names])
    axes[0][0].invert_yaxis()
    fig.suptitle(
        f"{title}: mean (tick), seeds (dots), {CONFIDENCE:.0%} bootstrap CI (band; the seeds' "
        "range for n <= 3) and t-interval (line)",
        fontsize=9,
    )
    fig.tight_layout()
    _save(fig, path)


def draw_task(
    task: str,
    task_df: pd.DataFrame,
    out: Path,
    thresholds: Sequence[float],
    budgets: Sequence[int],
    last: int,
    area: tuple[int, int] | None = None,
) -> None:
    """Every figure of one task in ``out``: ``curves_<task>.png``, ``steps_to_threshold_``,
    ``scores_`` and one per diagnostic the runs logged (:data:`DIAGNOSTICS`)."""
    plot_bands(
        task_df,
        "eval/return",
        "evaluation return",
        f"{task}: evaluation return",
        out / f"curves_{task}.png",
    )
    plot_threshold(
        task_df, thresholds, f"{task}: steps to return", out / f"steps_to_threshold_{task}.png"
    )
    plot_intervals(
        task_df, budgets, last, f"{task}: returns and scores", out / f"scores_{task}.png", area=area
    )
    for diag in DIAGNOSTICS:
        if (task_df["key"] == diag.key).any():
            title = f"{task}: {diag.title}"
            plot_bands(task_df, diag.key, diag.ylabel, title, out / f"{diag.name}_{task}.png")
