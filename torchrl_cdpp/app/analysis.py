"""Analysis of a benchmark suite: curves, steps-to-threshold, overestimation, tables.

    python -m torchrl_cdpp.app.analysis benchmarks/results/cheetah100k [--frames 100000]

Reads ``<results>/<task>/<algo>/seed<k>/metrics.csv`` (the app's long format) and writes, in
``<results>/analysis/``: ``curves_<task>.png`` (mean and standard-deviation band of the
evaluation return per algorithm, the paper's Fig. 3 style), ``steps_to_threshold_<task>.png``
(Fig. 4 style), ``overestimation_<task>.png`` (Fig. 11 style), ``policy_shift_<task>.png``
(Fig. 10 style), the CDPP mechanism diagnostics (``sampling_entropy_<task>.png``,
``mellowmax_entropy_<task>.png``, ``kl_term_<task>.png``), ``scores_<task>.png`` (interval
estimates) and ``summary.md``: the return at each budget, final and max, mean +- std over seeds
with the number of seeds that reached it; the return at each budget and each run's score (its
mean over the last evaluations) with a bootstrap confidence interval over seeds, Welch's t-test
and the probability of improvement against a reference algorithm; the largest drop of each curve below its
running best (stability); and the per-algorithm means of the diagnostics.

Only complete runs enter the plots and tables: those whose last evaluation is at ``--frames``
(default: the latest evaluation step of any run of the task). Runs still in progress are listed
in ``summary.md`` with the step they reached, so a partial suite cannot pass for a finished one.
"""

from __future__ import annotations

import argparse
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

__all__ = [
    "Comparison",
    "compare",
    "complete_runs",
    "default_threshold",
    "diagnostic_table",
    "largest_drop",
    "load_suite",
    "markdown_table",
    "main",
    "measures",
    "overestimation_table",
    "probability_of_improvement",
    "run_scores",
    "significance_table",
    "stability_table",
    "summary_table",
    "threshold_table",
]


class _Diagnostic(NamedTuple):
    key: str  # in metrics.csv
    name: str  # plot file: <name>_<task>.png
    ylabel: str
    title: str
    heading: str  # above its table in summary.md
    digits: int


_DIAGNOSTICS = (
    _Diagnostic(
        "diag/overestimation",
        "overestimation",
        "predicted value - MC discounted return",
        "overestimation",
        "Overestimation (`diag/overestimation`: predicted value minus Monte Carlo discounted "
        "return), per run mean, then mean +- std over seeds:",
        1,
    ),
    _Diagnostic(
        "diag/policy_shift",
        "policy_shift",
        "mean ||mu(s) - mu_prev(s)|| on fixed replay states",
        "policy shift between evaluations",
        "Policy shift (`diag/policy_shift`: mean L2 distance between the deterministic actions "
        "of consecutive evaluations on fixed replay states), per run mean, then mean +- std "
        "over seeds:",
        2,  # shifts are fractions of the action range
    ),
    _Diagnostic(
        "train/sampling_entropy",
        "sampling_entropy",
        "H(eq. 22) / log(m + 1)",
        "normalised sampling entropy",
        "Normalised entropy of the Boltzmann sampling distribution (`train/sampling_entropy`; "
        "1 = uniform, i.e. plain Gaussian noise around the actor), per run mean, then mean +- "
        "std over seeds:",
        3,
    ),
    _Diagnostic(
        "train/mellowmax_entropy",
        "mellowmax_entropy",
        "H(softmax(eta Psi)) / log(m + 1)",
        "normalised Mellowmax entropy",
        "Normalised entropy of the Mellowmax weights over the next-state set "
        "(`train/mellowmax_entropy`; 1 = Mellowmax is the mean), per run mean, then mean +- std "
        "over seeds:",
        3,
    ),
    _Diagnostic(
        "train/kl_term",
        "kl_term",
        "Psi(s, a) - M_eta(s)",
        "relative-entropy term",
        "Relative-entropy term of the target (`train/kl_term`: Psi^-(s, a) - M_eta(s), before "
        "alpha), per run mean, then mean +- std over seeds:",
        3,
    ),
)


def load_suite(results: Path):
    """All runs of a suite as one DataFrame: ``task, algo, seed, step, key, value``."""
    import pandas as pd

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


def complete_runs(df, frames: int | None = None):
    """Split a task's runs into complete ones and the last step of each incomplete one.

    A run is complete when its last ``eval/return`` is at ``frames`` or beyond (default: the
    latest evaluation step of any run in ``df``). Returns ``(df of complete runs, {(algo,
    seed): last step})``.
    """
    evals = df[df["key"] == "eval/return"]
    last = evals.groupby(["algo", "seed"])["step"].max()
    target = int(last.max()) if frames is None else frames
    incomplete = {run: int(step) for run, step in last.items() if step < target}
    keep = ~df.set_index(["algo", "seed"]).index.isin(list(incomplete))
    return df[keep], incomplete


def diagnostic_table(df, key: str, after: int, digits: int = 1) -> str:
    """Markdown: mean of a ``diag/*`` metric per run, then mean +- std over seeds per algorithm.

    Three columns: over all evaluations, over evaluations after step ``after``, and at the last.
    """
    table = _curves(df, key)
    header = ["algo", "seeds", "all evaluations", f"after {_steps_label(after)}", "last evaluation"]
    rows = []
    for algo in _algos(table):
        runs = table[algo]
        per_run = [runs.mean(), runs.loc[runs.index > after].mean(), _last(runs)]
        rows.append([algo, str(runs.shape[1])] + [_fmt(v, digits) for v in per_run])
    return markdown_table(header, rows)


def overestimation_table(df, after: int) -> str:
    """:func:`diagnostic_table` of ``diag/overestimation`` (the paper's Fig. 11 quantity)."""
    return diagnostic_table(df, "diag/overestimation", after)


def largest_drop(df):
    """Per run, the largest fall of the evaluation return below its own best so far.

    ``max_t (max_{t' <= t} R_t' - R_t)``: 0 for a curve that never goes down, large for one
    that collapses after learning. A simple, assumption-free reading of the paper's "more
    stable" claim (Sec. V), computed on the same evaluations as the curves.
    """
    return _largest_drop(_curves(df, "eval/return"))


def _largest_drop(table):
    return (table.cummax() - table).max()


def stability_table(df) -> str:
    """Markdown: :func:`largest_drop`, absolute and as a share of each run's return range
    (max - min, so that returns of any sign and scale compare), and the number of
    evaluations that were lower than the one before, per algorithm."""
    table = _curves(df, "eval/return")
    drops = _largest_drop(table)
    relative = 100 * drops / (table.max() - table.min())
    falls = (table.diff() < 0).sum()
    header = [
        "algo",
        "seeds",
        "largest drop below the running best",
        "same, % of the run's range",
        "evaluations that fell",
    ]
    rows = [
        [
            algo,
            str(table[algo].shape[1]),
            _fmt(drops[algo]),
            _fmt(relative[algo]),
            _fmt(falls[algo]),
        ]
        for algo in _algos(table)
    ]
    return markdown_table(header, rows)


def _first(runs):
    """Each run's (column's) first non-missing value (NaN for an empty column)."""
    return runs.bfill().iloc[0]


def _last(runs):
    """Each run's (column's) last non-missing value (NaN for an empty column)."""
    return runs.ffill().iloc[-1]


def _algos(table) -> list[str]:
    """The sorted algorithms of an ``(algo, seed)``-column table or -indexed Series."""
    keys = table.index if getattr(table, "ndim", 2) == 1 else table.columns
    return sorted({algo for algo, _ in keys})


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A GitHub markdown table of string cells."""
    lines = [header, ["---"] * len(header), *rows]
    return "\n".join("| " + " | ".join(cells) + " |" for cells in lines)


def _fmt(values, digits: int = 1) -> str:
    values = values.dropna()
    if not len(values):
        return "-"
    mean, std = values.mean(), values.std(ddof=0)
    return f"{mean:.{digits}f} +- {std:.{digits}f} (n={len(values)})"


def _curves(df, key: str):
    rows = df[df["key"] == key]
    return rows.pivot_table(index="step", columns=["algo", "seed"], values="value")


def _n_seeds(n: int) -> str:
    return f"{n} seed" if n == 1 else f"{n} seeds"


def _plot_bands(df, key: str, ylabel: str, title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = _curves(df, key)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for algo in _algos(table):
        runs = table[algo]
        # The same (population) standard deviation as the tables.
        mean, std = runs.mean(axis=1), runs.std(axis=1, ddof=0).fillna(0)
        line = ax.plot(mean.index, mean, label=f"{algo} ({_n_seeds(runs.shape[1])})")[0]
        ax.fill_between(mean.index, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    if key.startswith("diag/"):
        ax.axhline(0, color="black", lw=0.8)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def steps_to_threshold(df, threshold: float):
    """First evaluation step at which each run's return reaches ``threshold`` (NaN if never)."""
    import numpy as np

    table = _curves(df, "eval/return")
    out = {}
    for column in table.columns:
        series = table[column].dropna()
        hit = series[series >= threshold]
        out[column] = hit.index[0] if len(hit) else np.nan
    return out


def threshold_table(df, thresholds: float | Sequence[float]) -> str:
    """Markdown: per threshold, how many seeds reached it and their steps to it (mean +- std).

    One pair of columns per threshold: several thresholds show early and late sample
    efficiency side by side (the paper's Fig. 4 uses one, the lower bound of its final returns).
    """
    if not isinstance(thresholds, Sequence):
        thresholds = [thresholds]
    header = ["algo"]
    columns = []
    for threshold in thresholds:
        header += [f"seeds that reached {threshold:g}", f"steps to return >= {threshold:g}"]
        columns.append(dict(iter(_steps_by_algo(df, threshold))))
    rows = []
    for algo in columns[0]:
        row = [algo]
        for steps in columns:
            runs = steps[algo]
            row += [f"{runs.notna().sum()} of {len(runs)}", _fmt(runs, digits=0)]
        rows.append(row)
    return markdown_table(header, rows)


def _steps_by_algo(df, threshold: float):
    """:func:`steps_to_threshold` as a Series grouped by algorithm (NaN: never reached)."""
    import pandas as pd

    return pd.Series(steps_to_threshold(df, threshold), dtype=float).groupby(level=0)


def default_threshold(df) -> float:
    """Halfway from the mean first evaluation to the best algorithm's mean final return.

    Measured from where the runs start rather than from 0, so that it also means something for
    tasks whose returns are negative (Pendulum) or start far from 0.
    """
    table = _curves(df, "eval/return")
    start = _first(table).mean()
    best_final = _last(table).groupby(level=0).mean().max()
    return float(round(start + (best_final - start) / 2, 1))


def _plot_threshold(df, thresholds: Sequence[float], title: str, path: Path) -> None:
    """Fig. 4 style: per threshold, bars of the mean steps to it over the seeds that reached it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(thresholds), figsize=(6.5 * len(thresholds), 4), squeeze=False)
    for ax, threshold in zip(axes[0], thresholds, strict=True):
        steps = _steps_by_algo(df, threshold)
        labels = [f"{algo}\n{runs.notna().sum()}/{len(runs)} reached" for algo, runs in steps]
        # Over the seeds that reached it, as in threshold_table; a bar of 0 where none did.
        means, stds = steps.mean().fillna(0), steps.std(ddof=0).fillna(0)
        ax.bar(labels, means, yerr=stds, capsize=4)
        ax.set_ylabel(f"steps to eval return >= {threshold:g}")
        ax.set_title(f"{title} {threshold:g}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_scores(df, last: int = 4):
    """Each run's score: its mean ``eval/return`` over its last ``last`` evaluations.

    Returns a Series indexed by ``(algo, seed)``. With few seeds, a mean over the last few
    evaluations is steadier than the final one.
    """
    table = _curves(df, "eval/return")
    return table.apply(lambda run: run.dropna().iloc[-last:].mean())


def _steps_label(step: int) -> str:
    """``50000`` -> ``"50k"``, ``2500`` -> ``"2.5k"``: how tables name a number of steps."""
    return f"{step / 1000:g}k"


def measures(df, budgets: Sequence[int] = (), last: int = 4) -> list[tuple[str, object]]:
    """The per-run quantities the suite compares, as ``(label, Series indexed by (algo, seed))``.

    The evaluation return at each of ``budgets`` that the runs reached (the paper's "early and
    middle periods of training" are such budgets), then :func:`run_scores`. A run without an
    evaluation at a budget is NaN there.
    """
    table = _curves(df, "eval/return")
    out = [(f"return @ {_steps_label(b)}", table.loc[b]) for b in budgets if b in table.index]
    return out + [(f"score (mean of last {last} evals)", run_scores(df, last))]


# The confidence level of every interval in the analysis, and the bootstrap's resamples.
CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 10_000


def _bootstrap_ci(samples: tuple, statistic, seed: int) -> tuple[float, float] | None:
    """SciPy's percentile bootstrap of ``statistic``, each sample resampled on its own.

    None when a sample has a single value: there is nothing to resample. With ``n <= 3`` values
    the interval is the sample's range (a resample of three equal draws is more likely than
    2.5%), which covers the mean about 75% of the time at ``n = 3``: hence the t-interval
    beside it in the tables.
    """
    import numpy as np
    from scipy import stats

    if min(len(x) for x in samples) < 2:
        return None
    ci = stats.bootstrap(
        samples,
        statistic,
        n_resamples=BOOTSTRAP_RESAMPLES,
        confidence_level=CONFIDENCE,
        method="percentile",
        vectorized=True,
        rng=np.random.default_rng(seed),
    ).confidence_interval
    return float(ci.low), float(ci.high)


def probability_of_improvement(x, y, axis: int = -1):
    """``P(X > Y) + P(X = Y) / 2`` for a run ``X`` of one algorithm and ``Y`` of another.

    The Mann-Whitney statistic over all pairs of runs, divided by their number: the
    probability of improvement of Agarwal et al. (2021, "Deep RL at the edge of the
    statistical precipice"). 1 when every run of ``x`` beats every run of ``y``, 0.5 when
    neither tends to be ahead. Vectorised over leading dimensions (``axis`` is the runs').

    >>> float(probability_of_improvement([200.0, 400.0], [375.0, 382.5]))
    0.5
    """
    import numpy as np

    x = np.moveaxis(np.asarray(x, dtype=float), axis, -1)[..., :, None]
    y = np.moveaxis(np.asarray(y, dtype=float), axis, -1)[..., None, :]
    return ((x > y) + 0.5 * (x == y)).mean(axis=(-2, -1))


class Comparison(NamedTuple):
    """One algorithm's values of one measure, and how they compare with the reference's.

    Each field is None where it is undefined (too few runs, no spread, no reference).
    """

    values: object  # numpy array over seeds, missing runs dropped
    bootstrap_ci: tuple[float, float] | None  # of the mean (:func:`_bootstrap_ci`)
    t_interval: tuple[float, float] | None  # of the mean, Student's t (exact if normal)
    welch: tuple[float, float] | None  # Welch's (t, p) against the reference
    improvement: float | None  # P(algo > reference) + P(tie) / 2
    improvement_ci: tuple[float, float] | None  # its bootstrap interval
    mann_whitney_p: float | None  # exact two-sided p of the same pairwise comparison


def compare(values, ref=None, seed: int = 0) -> Comparison:
    """:class:`Comparison` of ``values`` (one algorithm's runs) with ``ref`` (the reference's).

    NaNs (runs without the measure) are dropped. Welch's t-test (SciPy) needs two runs on each
    side and some spread; the probability of improvement's interval resamples each side's runs
    independently, and the exact Mann-Whitney p says what that interval cannot with few seeds
    (3 runs against 3 that never overlap: an interval of [1, 1], yet p = 0.1).

    >>> c = compare([4.0, 5.0, 6.0], ref=[1.0, 2.0, 3.0])
    >>> c.improvement, c.improvement_ci, round(c.mann_whitney_p, 2)
    (1.0, (1.0, 1.0), 0.1)
    """
    import numpy as np
    from scipy import stats

    values = np.asarray(values, dtype=float)
    values = values[~np.isnan(values)]
    spread = len(values) > 1 and np.ptp(values) > 0
    ci = _bootstrap_ci((values,), np.mean, seed) if spread else None
    t_interval = None
    if spread:
        low, high = stats.t.interval(
            CONFIDENCE, len(values) - 1, loc=values.mean(), scale=stats.sem(values)
        )
        t_interval = float(low), float(high)
    welch = improvement = improvement_ci = mann_whitney_p = None
    if ref is not None:
        ref = np.asarray(ref, dtype=float)
        ref = ref[~np.isnan(ref)]
        if min(len(values), len(ref)) >= 2 and max(np.ptp(values), np.ptp(ref)) > 0:
            with warnings.catch_warnings():
                # One side's runs may all be equal (e.g. a return clipped at a task's bound):
                # Welch's test is still defined, SciPy only warns about that side's moments.
                warnings.filterwarnings("ignore", "Precision loss", RuntimeWarning)
                test = stats.ttest_ind(values, ref, equal_var=False)
            welch = float(test.statistic), float(test.pvalue)
        if len(values) and len(ref):
            improvement = float(probability_of_improvement(values, ref))
            improvement_ci = _bootstrap_ci((values, ref), probability_of_improvement, seed)
            mann_whitney_p = float(stats.mannwhitneyu(values, ref, method="exact").pvalue)
    return Comparison(values, ci, t_interval, welch, improvement, improvement_ci, mann_whitney_p)


def _p(value: float) -> str:
    return "<0.001" if value < 0.001 else f"{value:.3f}"


def _interval(ci: tuple[float, float] | None, digits: int = 1) -> str:
    return f"[{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]" if ci else "-"


def significance_table(
    df, reference: str = "cdpp", last: int = 4, seed: int = 0, budgets: Sequence[int] = ()
) -> str:
    """Markdown: each of :func:`measures` per algorithm, with intervals and tests vs reference.

    The columns: mean +- std over seeds; two 95% intervals of the mean over seeds, SciPy's
    percentile bootstrap (10,000 resamples; with 3 seeds it is the seeds' range, see
    :func:`_bootstrap_ci`) and Student's t; Welch's t-test against ``reference``; and the
    probability of improvement over ``reference`` (:func:`probability_of_improvement`) with
    its bootstrap interval and the exact Mann-Whitney p. The tests are not corrected for
    multiple comparisons (one per algorithm and measure).
    """
    header = [
        "measure",
        "algo",
        "seeds",
        "mean +- std",
        "95% bootstrap CI",
        "95% t-interval",
        f"Welch's t vs {reference} (p)",
        f"P(algo > {reference}) [95% CI]",
        "Mann-Whitney p",
    ]
    rows = []
    for label, per_run in measures(df, budgets, last):
        algos = _algos(per_run)
        ref = per_run[reference].to_numpy() if reference in algos else None
        for algo in algos:
            c = compare(per_run[algo].to_numpy(), None if algo == reference else ref, seed)
            improvement = "-"
            if c.improvement is not None:
                improvement = f"{c.improvement:.2f}"
                if c.improvement_ci:
                    improvement += f" {_interval(c.improvement_ci, 2)}"
            rows.append(
                [
                    label,
                    algo,
                    str(len(c.values)),
                    _fmt(per_run[algo]),
                    _interval(c.bootstrap_ci),
                    _interval(c.t_interval),
                    f"{c.welch[0]:.2f} ({_p(c.welch[1])})" if c.welch else "-",
                    improvement,
                    _p(c.mann_whitney_p) if c.mann_whitney_p is not None else "-",
                ]
            )
    return markdown_table(header, rows)


def _plot_intervals(df, budgets, last: int, title: str, path: Path, seed: int = 0) -> None:
    """Interval estimates (rliable's style): per measure, each algorithm's runs, mean and CI."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = measures(df, budgets, last)
    returns = _curves(df, "eval/return")
    algos = _algos(returns)
    seeds = returns.T.groupby(level=0).size()  # runs per algorithm
    fig, axes = plt.subplots(
        1,
        len(panels),
        figsize=(3.2 * len(panels), 1.2 + 0.45 * len(algos)),
        sharey=True,
        squeeze=False,
    )
    for ax, (label, per_run) in zip(axes[0], panels, strict=True):
        for row, algo in enumerate(algos):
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
    axes[0][0].set_yticks(range(len(algos)), [f"{a} (n={seeds[a]})" for a in algos])
    axes[0][0].invert_yaxis()
    fig.suptitle(
        f"{title}: mean (tick), seeds (dots), {CONFIDENCE:.0%} bootstrap CI (band; the seeds' "
        "range for n <= 3) and t-interval (line)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summary_table(df, budgets: list[int]) -> str:
    """Markdown: return at each budget and final / max, mean +- std over seeds, per algorithm."""
    table = _curves(df, "eval/return")
    header = ["algo", "seeds"] + [f"return @ {_steps_label(b)}" for b in budgets] + ["final", "max"]
    rows = []
    for algo in _algos(table):
        runs = table[algo]
        cells = [algo, str(runs.shape[1])]
        for budget in budgets:
            at = runs.loc[runs.index <= budget]
            cells.append(_fmt(at.iloc[-1]) if len(at) and at.index[-1] == budget else "-")
        cells += [_fmt(_last(runs)), _fmt(runs.max())]
        rows.append(cells)
    return markdown_table(header, rows)


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("results", type=Path)
    parser.add_argument(
        "--threshold",
        type=float,
        nargs="+",
        default=None,
        help="one or more returns (default: halfway from the mean first evaluation to the best "
        "mean final return)",
    )
    parser.add_argument("--budgets", type=int, nargs="+", default=[25_000, 50_000, 100_000])
    parser.add_argument(
        "--frames",
        type=int,
        default=None,
        help="a run is complete when it was evaluated at this step (default: the latest step)",
    )
    parser.add_argument("--reference", default="cdpp", help="the algorithm the t-tests compare to")
    parser.add_argument("--last", type=int, default=4, help="evaluations in a run's score")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> Path:
    """Writes ``<results>/analysis/``: the plots and ``summary.md`` (see the module docstring)."""
    args = _parse_args(argv)
    df = load_suite(args.results)
    algos = sorted(df["algo"].unique())
    if args.reference not in algos:
        raise ValueError(
            f"--reference {args.reference!r}: no runs of it under {args.results}; "
            f"the algorithms there are {', '.join(algos)}"
        )
    out = args.results / "analysis"
    out.mkdir(parents=True, exist_ok=True)
    sections = [f"# Suite `{args.results.name}`", ""]
    for task, task_df in df.groupby("task"):
        task_df, incomplete = complete_runs(task_df, args.frames)
        if task_df.empty:
            sections += [f"## {task}", "", "No complete run yet.", ""]
            continue
        sections += _task_section(task, task_df, incomplete, args, out)
    (out / "summary.md").write_text("\n".join(sections))
    print(f"wrote {out}")
    return out


def _task_section(task: str, task_df, incomplete: dict, args, out: Path) -> list[str]:
    """One task's plots (written to ``out``) and its section of ``summary.md``."""
    _plot_bands(
        task_df,
        "eval/return",
        "evaluation return",
        f"{task}: evaluation return",
        out / f"curves_{task}.png",
    )
    thresholds = [default_threshold(task_df)] if args.threshold is None else args.threshold
    _plot_threshold(
        task_df, thresholds, f"{task}: steps to return", out / f"steps_to_threshold_{task}.png"
    )
    _plot_intervals(
        task_df, args.budgets, args.last, f"{task}: returns and scores", out / f"scores_{task}.png"
    )
    complete = sorted(set(zip(task_df["algo"], task_df["seed"], strict=True)))
    sections = [
        f"## {task}",
        "",
        "Complete runs: " + ", ".join(f"{a} seed{k}" for a, k in complete) + ".",
        "",
        summary_table(task_df, args.budgets),
        "",
        f"The return at each budget and each run's score (its mean over its last {args.last} "
        "evaluations), with two 95% intervals of the mean over seeds (SciPy's percentile "
        "bootstrap, which with 3 seeds is the seeds' range and covers the mean only about 75% "
        "of the time, and Student's t), Welch's t-test and the probability of improvement "
        f"against `{args.reference}` with the exact Mann-Whitney p (3 runs against 3 cannot "
        "go below p = 0.1); no correction for multiple comparisons "
        f"(plot: `scores_{task}.png`):",
        "",
        significance_table(task_df, args.reference, args.last, budgets=args.budgets),
        "",
        *(
            []
            if args.reference in set(task_df["algo"])
            else [f"(`{args.reference}` has no complete run on {task}: nothing to compare.)", ""]
        ),
        f"Steps to the threshold{'s' if len(thresholds) > 1 else ''} "
        f"{', '.join(f'{t:g}' for t in thresholds)} (the first evaluation at or above it; "
        "mean +- std over the seeds that reached it):",
        "",
        threshold_table(task_df, thresholds),
        "",
    ]
    if incomplete:
        sections += [
            "Not included (in progress): "
            + ", ".join(f"{a} seed{k} at {step}" for (a, k), step in sorted(incomplete.items()))
            + ".",
            "",
        ]
    sections += [
        "Stability of the learning curves (per run, then mean +- std over seeds):",
        "",
        stability_table(task_df),
        "",
    ]
    return sections + _diagnostic_sections(task, task_df, max(args.budgets) // 2, out)


def _diagnostic_sections(task: str, task_df, after: int, out: Path) -> list[str]:
    """The plot and table of each diagnostic the task's runs logged."""
    sections = []
    for diag in _DIAGNOSTICS:
        if not (task_df["key"] == diag.key).any():
            continue
        _plot_bands(
            task_df,
            diag.key,
            diag.ylabel,
            f"{task}: {diag.title}",
            out / f"{diag.name}_{task}.png",
        )
        sections += [
            diag.heading,
            "",
            diagnostic_table(task_df, diag.key, after, diag.digits),
            "",
        ]
    return sections


if __name__ == "__main__":
    main()
