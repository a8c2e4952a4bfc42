r"""Analysis of a benchmark suite: curves, steps-to-threshold, overestimation, tables.

    python -m torchrl_cdpp.app.analysis benchmarks/results/cheetah100k [--frames 100000]

Reads ``<results>/<task>/<algo>/seed<k>/metrics.csv`` (the app's long format) and writes, in
``<results>/analysis/``: ``curves_<task>.png`` (mean and standard-deviation band of the evaluation
return per algorithm, the paper's Fig. 3 style), ``steps_to_threshold_<task>.png`` (Fig. 4 style),
``overestimation_<task>.png`` (Fig. 11 style), ``policy_shift_<task>.png`` (Fig. 10 style), the
CDPP mechanism diagnostics (``sampling_entropy_<task>.png``, ``mellowmax_entropy_<task>.png``,
``kl_term_<task>.png``), ``scores_<task>.png`` (interval estimates) and ``summary.md``: the return
at each budget, final and max, mean +- std over seeds with the number of seeds that reached it; the
return at each budget and each run's score (its mean over the last evaluations) with a bootstrap
confidence interval over seeds, the difference of means from a reference algorithm with Welch's 95%
interval, Welch's t-test and the probability of improvement; the largest drop of each curve below
its running best (stability); and the per-algorithm means of the diagnostics. A diagnostic's plot
switches to a symmetric-log y-axis where one algorithm's level is more than ten times another's
(:func:`symlog_threshold`), so that an arm whose critic grew far steeper does not flatten the rest
onto zero.

Only complete runs enter the plots and tables: those whose last evaluation is at ``--frames``
(default: the latest evaluation step of any run of the task). Every other run directory is
listed in ``summary.md`` with the step it reached, as "unfinished" (in progress or stopped) or
"diverged" (its stdout.log has the app's non-finite stop, exit 3, or it has a
``checkpoints/nonfinite.pt``), with a table of each algorithm's finished, unfinished and
diverged seeds, so a partial suite cannot pass for a finished one. ``--no-plots`` writes
``summary.md`` alone (the same tables, no figure drawn: seconds faster).

A suite with a primary endpoint, such as the HalfCheetah-v5 ablation, adds:

- ``--reference A B ...``: several references; each gets a significance table.
- ``--area START END``: the area measure, each run's mean evaluation return from START to END
  inclusive, per algorithm with a t-interval and a bootstrap interval (out of how many runs),
  and Welch's test against each reference.
- ``--family ARM:REF ...``: the comparisons of the area measure that Holm's correction covers;
  every other test is reported uncorrected and labelled exploratory.
- ``--effect "NAME=A:B" ...`` and/or ``--effects-file FILE`` (YAML or JSON, ``name: [A, B]``):
  the decomposition table, the area of arm A minus that of arm B with Welch's interval and p.
- the landscape table, whenever the runs logged the probe (``diag/action_grad_norm``,
  ``diag/local_curvature``): those, ``train/kl_term``, ``train/psi_spread`` and
  ``diag/overestimation`` per run after ``--landscape-after`` (default: half the largest
  budget) or at ``--landscape-at`` steps, then mean +- std over seeds.

    python -m torchrl_cdpp.app.analysis benchmarks/results/ablation60k --frames 60000 \
        --budgets 30000 45000 60000 --threshold 1000 2000 --area 20000 60000 \
        --reference cdpp control --family control:cdpp cdpp_alpha0:cdpp cdpp_noise0:cdpp \
        cdpp_beta0:cdpp cdpp_online:cdpp cdpp_klpolicy:cdpp cdpp_klpolicy09:cdpp \
        --effect "target-actor exploration=cdpp_online:cdpp" \
        "critic-guided choice=cdpp_beta0:cdpp" "alpha term=cdpp_alpha0:cdpp" \
        "smoothing=cdpp_noise0:cdpp_alpha0" "kl_center policy=cdpp_klpolicy:cdpp" \
        "kl_center policy, alpha 0.9=cdpp_klpolicy09:cdpp"
"""

from __future__ import annotations

import argparse
import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

__all__ = [
    "Comparison",
    "LeftOut",
    "AreaTest",
    "area_scores",
    "area_table",
    "area_tests",
    "area_tests_table",
    "compare",
    "complete_runs",
    "decomposition_table",
    "default_threshold",
    "detectable_difference",
    "diagnostic_table",
    "holm",
    "landscape_table",
    "largest_drop",
    "left_out_runs",
    "load_suite",
    "markdown_table",
    "main",
    "measures",
    "overestimation_table",
    "probability_of_improvement",
    "run_scores",
    "runs_table",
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
    _Diagnostic(
        "diag/action_grad_norm",
        "action_grad_norm",
        "||dPsi/da|| at mu(s), online critic",
        "action-gradient norm on fixed replay states",
        "Action-gradient norm of the online critic at the actor's action (`diag/action_grad_norm`, "
        "fixed replay states), per run mean, then mean +- std over seeds:",
        3,
    ),
    _Diagnostic(
        "diag/local_curvature",
        "local_curvature",
        "Psi(s, mu(s)) - mean_e Psi(s, mu(s) + e)",
        "local curvature of the critic around mu(s)",
        "Local curvature of the online critic (`diag/local_curvature`: Psi(s, mu(s)) minus its "
        "mean over fixed noise of std 0.1 around mu(s), clamped to the action bounds), per run mean, then mean +- std over "
        "seeds:",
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


def symlog_threshold(table, spread: float = 10.0, floor: float = 1e-6) -> float | None:
    """Where a diagnostic's plot needs a symmetric-log y-axis: the linear range around 0 then.

    ``table`` is a ``_curves`` table. Each algorithm's level is the median of its mean curve's
    absolute values; levels below ``floor`` times the largest count as zero (an arm where the
    quantity vanishes by construction, up to float rounding), and so do all-NaN arms. When the
    largest level exceeds ``spread`` times the smallest remaining one (an arm whose critic grew
    far steeper than the others', say), a linear axis would flatten every other arm onto zero.
    The threshold is then the smallest level, rounded down to a power of ten (tick labels at whole
    decades): linear below it, logarithmic above. ``None``: the levels are within ``spread`` of
    each other, and a linear axis shows them.

    >>> import pandas as pd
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
    levels = [float(table[algo].mean(axis=1).abs().median()) for algo in _algos(table)]
    levels = [level for level in levels if level > 0]  # NaN > 0 is False: all-NaN arms go
    levels = [level for level in levels if level >= floor * max(levels, default=0.0)]
    if len(levels) < 2 or max(levels) <= spread * min(levels):
        return None
    return 10.0 ** math.floor(math.log10(min(levels)))


def bands_figure(df, key: str, ylabel: str, title: str):
    """The figure of ``key``'s curves: per algorithm the mean over seeds and a +- std band.

    A diagnostic's y-axis is symmetric-log where :func:`symlog_threshold` says so (the return's
    never), starting at 0 for a quantity with no negative value.
    """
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


def _plot_bands(df, key: str, ylabel: str, title: str, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig = bands_figure(df, key, ylabel, title)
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


def measures(
    df, budgets: Sequence[int] = (), last: int = 4, area: tuple[int, int] | None = None
) -> list[tuple[str, object]]:
    """The per-run quantities the suite compares, as ``(label, Series indexed by (algo, seed))``.

    The evaluation return at each of ``budgets`` that the runs reached (the paper's "early and
    middle periods of training" are such budgets), then :func:`area_scores` over ``area`` when
    given, then :func:`run_scores`. A run without an evaluation at a budget is NaN there.
    """
    table = _curves(df, "eval/return")
    out = [(f"return @ {_steps_label(b)}", table.loc[b]) for b in budgets if b in table.index]
    if area is not None:
        out.append((area_label(area), area_scores(df, *area)))
    return out + [(f"score (mean of last {last} evals)", run_scores(df, last))]


def area_label(area: tuple[int, int]) -> str:
    """How the tables name the area measure over ``area = (start, end)``."""
    return f"area (mean of evals {_steps_label(area[0])}-{_steps_label(area[1])})"


def area_scores(df, start: int, end: int):
    """Each run's area measure: the mean of its ``eval/return`` from ``start`` to ``end``.

    Both ends inclusive. Returns a Series indexed by ``(algo, seed)``; NaN for a run whose last
    evaluation is before ``end`` (it did not cover the window) or with no evaluation in it.
    """
    table = _curves(df, "eval/return")
    window = table.loc[(table.index >= start) & (table.index <= end)]
    # A run with no evaluation at all has a NaN last step, which is not >= end.
    covered = table.apply(lambda run: run.dropna().index.max() >= end)
    return window.mean().where(covered)


# The confidence level of every interval in the analysis, and the bootstrap's resamples.
CONFIDENCE = 0.95
CONFIDENCE_ALPHA = round(1 - CONFIDENCE, 12)  # the tests' level: 0.05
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
    # Welch's interval of mean(values) - mean(ref) (Welch-Satterthwaite degrees of freedom).
    difference_ci: tuple[float, float] | None = None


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
    welch = improvement = improvement_ci = mann_whitney_p = difference_ci = None
    if ref is not None:
        ref = np.asarray(ref, dtype=float)
        ref = ref[~np.isnan(ref)]
        if min(len(values), len(ref)) >= 2 and max(np.ptp(values), np.ptp(ref)) > 0:
            with warnings.catch_warnings():
                # One side's runs may all be equal (e.g. a return clipped at a task's bound):
                # Welch's test is still defined, SciPy only warns about that side's moments.
                warnings.filterwarnings("ignore", "Precision loss", RuntimeWarning)
                test = stats.ttest_ind(values, ref, equal_var=False)
                low, high = test.confidence_interval(CONFIDENCE)
            welch = float(test.statistic), float(test.pvalue)
            difference_ci = float(low), float(high)
        if len(values) and len(ref):
            improvement = float(probability_of_improvement(values, ref))
            improvement_ci = _bootstrap_ci((values, ref), probability_of_improvement, seed)
            mann_whitney_p = float(stats.mannwhitneyu(values, ref, method="exact").pvalue)
    return Comparison(
        values, ci, t_interval, welch, improvement, improvement_ci, mann_whitney_p, difference_ci
    )


def _p(value: float) -> str:
    return "<0.001" if value < 0.001 else f"{value:.3f}"


def _difference_of_means(comparison: Comparison, ref_values) -> str:
    """mean(comparison's runs) - mean(ref_values), or "-" where either side has no run."""
    if not len(comparison.values) or not len(ref_values):
        return "-"
    return f"{comparison.values.mean() - ref_values.mean():.1f}"


def _interval(ci: tuple[float, float] | None, digits: int = 1) -> str:
    return f"[{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]" if ci else "-"


def significance_table(
    df,
    reference: str = "cdpp",
    last: int = 4,
    seed: int = 0,
    budgets: Sequence[int] = (),
    area: tuple[int, int] | None = None,
) -> str:
    """Markdown: each of :func:`measures` per algorithm, with intervals and tests vs reference.

    The columns: mean +- std over seeds; two 95% intervals of the mean over seeds, SciPy's
    percentile bootstrap (10,000 resamples; with 3 seeds it is the seeds' range, see
    :func:`_bootstrap_ci`) and Student's t; the difference of means from ``reference`` with
    Welch's 95% interval, and Welch's t-test; and the probability of improvement over
    ``reference`` (:func:`probability_of_improvement`) with its bootstrap interval and the exact
    Mann-Whitney p. The tests are not corrected for
    multiple comparisons (one per algorithm and measure): :func:`area_tests_table` applies
    Holm's correction to a declared family.
    """
    header = [
        "measure",
        "algo",
        "seeds",
        "mean +- std",
        "95% bootstrap CI",
        "95% t-interval",
        f"algo - {reference} [95% Welch CI]",
        f"Welch's t vs {reference} (p)",
        f"P(algo > {reference}) [95% CI]",
        "Mann-Whitney p",
    ]
    rows = []
    for label, per_run in measures(df, budgets, last, area):
        algos = _algos(per_run)
        ref = per_run[reference].to_numpy() if reference in algos else None
        ref_values = per_run[reference].dropna() if ref is not None else ()
        for algo in algos:
            c = compare(per_run[algo].to_numpy(), None if algo == reference else ref, seed)
            difference = "-"
            if algo != reference:
                difference = _difference_of_means(c, ref_values)
                if c.difference_ci:
                    difference += f" {_interval(c.difference_ci)}"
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
                    difference,
                    f"{c.welch[0]:.2f} ({_p(c.welch[1])})" if c.welch else "-",
                    improvement,
                    _p(c.mann_whitney_p) if c.mann_whitney_p is not None else "-",
                ]
            )
    return markdown_table(header, rows)


def _plot_intervals(
    df, budgets, last: int, title: str, path: Path, seed: int = 0, area=None
) -> None:
    """Interval estimates (rliable's style): per measure, each algorithm's runs, mean and CI."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = measures(df, budgets, last, area)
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


def holm(pvalues: Sequence[float | None]) -> list[float | None]:
    """Holm's step-down adjusted p-values of one family of tests, in the input's order.

    The i-th smallest of the m p-values becomes ``max_{j <= i} min(1, (m - j + 1) p_(j))``. A
    test that could not run (None) keeps its place in the family as p = 1, so that the family
    keeps the size it was declared with, and its adjusted p stays None.

    >>> holm([0.01, 0.04, 0.03])
    [0.03, 0.06, 0.06]
    """
    import numpy as np

    p = np.array([1.0 if v is None else v for v in pvalues], dtype=float)
    m = len(p)
    order = np.argsort(p, kind="stable")
    steps = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    adjusted = np.empty(m)
    adjusted[order] = steps
    return [
        None if v is None else round(float(a), 12) for v, a in zip(pvalues, adjusted, strict=True)
    ]


def detectable_difference(sd: float, n: int, alpha: float, power: float = 0.8) -> float:
    """The difference of means that a two-sided test at ``alpha`` finds with ``power``.

    For two arms of ``n`` seeds each with seed standard deviation ``sd``, by the usual
    t-approximation ``(t_{1 - alpha/2} + t_{power}) * sd * sqrt(2 / n)`` on ``2n - 2`` degrees
    of freedom. A guide to what a family of tests can resolve, not a test.
    """
    from scipy import stats

    df = 2 * n - 2
    return float((stats.t.ppf(1 - alpha / 2, df) + stats.t.ppf(power, df)) * sd * (2 / n) ** 0.5)


# The app's message when a loss or weight goes non-finite (steps._check_finite); launch.main
# then exits with status 3, and run_suite sends the message into the run's stdout.log.
DIVERGED_MESSAGE = "is not finite at frame"
NONFINITE_CHECKPOINT = Path("checkpoints") / "nonfinite.pt"


class LeftOut(NamedTuple):
    """A run that is not in the tables, and why."""

    status: str  # "diverged" (a non-finite stop) or "unfinished" (ended before the budget)
    last_eval: int | None  # its last eval/return step (None: no evaluation yet)
    detail: str  # the non-finite message or marker of a diverged run, else ""


def left_out_runs(task_dir: Path, complete: set, last_evals: dict) -> dict:
    """Every run directory ``<task_dir>/<algo>/seed<k>/`` not in ``complete``, as a LeftOut.

    ``complete`` holds the ``(algo, seed)`` pairs in the tables, ``last_evals`` the last
    evaluation step of the others (:func:`complete_runs`). A run is "diverged" when its
    stdout.log has the non-finite stop's message or it has a ``checkpoints/nonfinite.pt``;
    every other one is "unfinished" (in progress, stopped, or not started: no metrics.csv).
    """
    import re

    out = {}
    for seed_dir in sorted(Path(task_dir).glob("*/seed*")):
        if not seed_dir.is_dir():
            continue
        run = (seed_dir.parent.name, int(seed_dir.name.removeprefix("seed")))
        if run in complete:
            continue
        detail = ""
        log = seed_dir / "stdout.log"
        if log.is_file():
            found = re.search(rf"(\S+) {DIVERGED_MESSAGE} (\d+)", log.read_text(errors="replace"))
            if found:
                detail = f"{found.group(1)} not finite at frame {found.group(2)}"
        if not detail and (seed_dir / NONFINITE_CHECKPOINT).is_file():
            detail = str(NONFINITE_CHECKPOINT)
        status = "diverged" if detail else "unfinished"
        out[run] = LeftOut(status, last_evals.get(run), detail)
    return out


def _left_out_lines(left_out: dict) -> list[str]:
    """The summary's sentences listing the runs that are not in the tables."""
    lines = []
    for status, why in (
        ("unfinished", "their last evaluation is before the final budget: in progress or stopped"),
        ("diverged", "a non-finite stop, exit 3"),
    ):
        runs = [
            f"{algo} seed{k} at "
            + ("no evaluation" if r.last_eval is None else f"{r.last_eval}")
            + (f" ({r.detail})" if r.detail else "")
            for (algo, k), r in sorted(left_out.items())
            if r.status == status
        ]
        if runs:
            lines += [f"Not included, {status} ({why}): " + ", ".join(runs) + ".", ""]
    return lines


def runs_table(complete: set, left_out: dict) -> str:
    """Markdown: per algorithm, its runs, and which seeds finished, are unfinished or diverged."""
    algos = sorted({a for a, _ in complete} | {a for a, _ in left_out})
    header = ["algo", "runs", "finished", "unfinished", "diverged"]
    rows = []
    for algo in algos:
        finished = sorted(k for a, k in complete if a == algo)
        cells = [algo, "", _seed_list([f"seed{k}" for k in finished])]
        for status in ("unfinished", "diverged"):
            runs = sorted(
                (k, r) for (a, k), r in left_out.items() if a == algo and r.status == status
            )
            cells.append(
                _seed_list(
                    [
                        f"seed{k} at " + ("no eval" if r.last_eval is None else f"{r.last_eval}")
                        for k, r in runs
                    ]
                )
            )
        cells[1] = str(len(finished) + sum(1 for a, _ in left_out if a == algo))
        rows.append(cells)
    return markdown_table(header, rows)


def _seed_list(items: list[str]) -> str:
    return f"{len(items)} ({', '.join(items)})" if items else "0"


def _runs_per_algo(complete: set, left_out: dict) -> dict:
    """Each algorithm's number of runs, finished or not (what the tables' "k of n" count)."""
    runs = list(complete) + list(left_out)
    return {algo: sum(1 for a, _ in runs if a == algo) for algo in {a for a, _ in runs}}


def area_table(per_run, runs: dict, seed: int = 0) -> str:
    """Markdown: per algorithm, the area measure's mean, 95% t-interval and bootstrap interval.

    ``per_run``: :func:`area_scores`; ``runs``: each algorithm's runs, finished or not, so that
    the seeds column says on how many of them the statistics rest.
    """
    header = ["algo", "seeds", "mean +- std", "95% t-interval", "95% bootstrap CI"]
    rows = []
    present = set(_algos(per_run))
    for algo in sorted(runs):
        values = per_run[algo] if algo in present else per_run.iloc[:0]
        c = compare(values.to_numpy(), seed=seed)
        rows.append(
            [
                algo,
                f"{len(c.values)} of {runs[algo]}",
                _fmt(values),
                _interval(c.t_interval),
                _interval(c.bootstrap_ci),
            ]
        )
    return markdown_table(header, rows)


class AreaTest(NamedTuple):
    """One comparison of the area measure: ``arm`` against ``reference``."""

    arm: str
    reference: str
    comparison: Comparison  # compare(arm's values, reference's values)
    ref_values: object  # numpy array, the reference's runs with the measure
    holm_p: float | None  # None outside the family, or where the test could not run
    in_family: bool


def _compare_arms(per_run, arm: str, reference: str, seed: int) -> tuple[Comparison, object]:
    """:func:`compare` of two algorithms' runs in ``per_run``; and the reference's values."""
    import numpy as np

    def values(algo):
        present = algo in per_run.index.get_level_values(0)
        runs = per_run[algo].to_numpy(dtype=float) if present else np.array([])
        return runs[~np.isnan(runs)]

    ref = values(reference)
    return compare(values(arm), ref, seed), ref


def area_tests(
    per_run, references: Sequence[str], family: Sequence[tuple[str, str]] = (), seed: int = 0
) -> list[AreaTest]:
    """Welch's test of each ``family`` pair ``(arm, reference)``, then of every other
    algorithm against each of ``references``; Holm's correction over the family only.

    A pair whose reverse is already tested is not tested again (the same test, sign flipped).
    """
    # A pair named twice, either way round, is one test of the family.
    unique = []
    for pair in family:
        if not any(set(pair) == set(kept) for kept in unique):
            unique.append(tuple(pair))
    family = unique
    pairs = family + [(a, ref) for ref in references for a in _algos(per_run) if a != ref]
    seen, tests = set(), []
    for arm, ref in pairs:
        if (arm, ref) in seen or (ref, arm) in seen:
            continue
        seen.add((arm, ref))
        comparison, ref_values = _compare_arms(per_run, arm, ref, seed)
        tests.append(AreaTest(arm, ref, comparison, ref_values, None, False))
    n = len(family)
    adjusted = holm([t.comparison.welch[1] if t.comparison.welch else None for t in tests[:n]])
    tests[:n] = [
        t._replace(holm_p=p, in_family=True) for t, p in zip(tests[:n], adjusted, strict=True)
    ]
    return tests


def _holm_of(tests: Sequence[AreaTest], arm: str, reference: str) -> tuple[bool, float | None]:
    """Whether ``arm`` vs ``reference`` (either way round) is in the family, and its Holm p."""
    for t in tests:
        if t.in_family and {t.arm, t.reference} == {arm, reference}:
            return True, t.holm_p
    return False, None


def _test_cells(comparison: Comparison, ref_values, in_family: bool, holm_p, n_family: int):
    """The cells a comparison shares in the tests and the decomposition tables."""
    c = comparison
    return [
        f"{len(c.values)}, {len(ref_values)}",
        _difference_of_means(c, ref_values),
        _interval(c.difference_ci),
        f"{c.welch[0]:.2f}" if c.welch else "-",
        _p(c.welch[1]) if c.welch else "-",
        _p(holm_p) if holm_p is not None else "-",
        f"Holm family ({n_family} tests)" if in_family else "exploratory",
    ]


_TEST_HEADER = [
    "seeds",
    "difference of means",
    "95% Welch CI",
    "Welch's t",
    "p",
    "Holm p",
    "status",
]


def area_tests_table(tests: Sequence[AreaTest]) -> str:
    """Markdown: each :func:`area_tests` comparison, its difference of means with Welch's 95%
    interval, t and p, and Holm's adjusted p for the family (the rest: exploratory)."""
    n_family = sum(t.in_family for t in tests)
    rows = [
        [f"{t.arm} - {t.reference}"]
        + _test_cells(t.comparison, t.ref_values, t.in_family, t.holm_p, n_family)
        for t in tests
    ]
    return markdown_table(["comparison", *_TEST_HEADER], rows)


def decomposition_table(
    per_run, effects: Sequence[tuple[str, str, str]], tests: Sequence[AreaTest] = (), seed: int = 0
) -> str:
    """Markdown: per effect ``(name, arm A, arm B)``, mean(A) - mean(B) of ``per_run`` (the area
    measure) with Welch's 95% interval and p; Holm's p where the pair is in the family of
    ``tests`` (:func:`area_tests`), otherwise labelled exploratory."""
    n_family = sum(t.in_family for t in tests)
    rows = []
    for name, arm, other in effects:
        comparison, ref_values = _compare_arms(per_run, arm, other, seed)
        in_family, holm_p = _holm_of(tests, arm, other)
        rows.append(
            [name, f"{arm} - {other}"]
            + _test_cells(comparison, ref_values, in_family, holm_p, n_family)
        )
    return markdown_table(["effect", "arms", *_TEST_HEADER], rows)


# The action landscape the actor follows (every algorithm logs the diag/ probe; train/ keys
# where the algorithm has them), with the digits of each column.
LANDSCAPE = {
    "diag/action_grad_norm": 3,
    "diag/local_curvature": 3,
    "train/kl_term": 3,
    "train/psi_spread": 3,
    "diag/overestimation": 1,
}


def landscape_table(df, after: int | None = None, at: Sequence[int] | None = None) -> str:
    """Markdown: per algorithm, each :data:`LANDSCAPE` metric the runs logged, per run mean over
    the steps after ``after`` (or at the steps ``at``), then mean +- std over seeds."""
    returns = _curves(df, "eval/return")
    keys = [key for key in LANDSCAPE if (df["key"] == key).any()]
    tables = {key: _curves(df, key) for key in keys}
    header = ["algo", "seeds", *(f"`{key}`" for key in keys)]
    rows = []
    for algo in _algos(returns):
        cells = [algo, str(returns[algo].shape[1])]
        for key in keys:
            table = tables[key]
            if algo not in set(_algos(table)):
                cells.append("-")
                continue
            runs = table[algo]
            window = runs.loc[runs.index.isin(at)] if at else runs.loc[runs.index > after]
            cells.append(_fmt(window.mean(), LANDSCAPE[key]))
        rows.append(cells)
    return markdown_table(header, rows)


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
    parser.add_argument(
        "--reference",
        nargs="+",
        default=["cdpp"],
        help="the algorithms the t-tests compare every other one to",
    )
    parser.add_argument("--last", type=int, default=4, help="evaluations in a run's score")
    parser.add_argument(
        "--area",
        type=int,
        nargs=2,
        metavar=("START", "END"),
        default=None,
        help="the area measure: each run's mean evaluation return from START to END inclusive",
    )
    parser.add_argument(
        "--family",
        nargs="+",
        default=[],
        metavar="ARM:REF",
        help="the comparisons of the area measure that Holm's correction covers (the rest are "
        "exploratory)",
    )
    parser.add_argument(
        "--effect",
        nargs="+",
        action="extend",
        default=[],
        metavar="NAME=A:B",
        help="a row of the decomposition table: the area of arm A minus that of arm B",
    )
    parser.add_argument(
        "--effects-file",
        type=Path,
        default=None,
        help="decomposition rows from a YAML or JSON mapping, effect name: [arm A, arm B]",
    )
    parser.add_argument(
        "--no-plots",
        dest="plots",
        action="store_false",
        help="write summary.md only (the tables; no figure is drawn)",
    )
    window = parser.add_mutually_exclusive_group()
    window.add_argument(
        "--landscape-after",
        type=int,
        default=None,
        help="the landscape table averages each run's values after this step (default: half the "
        "largest budget, as the diagnostic tables)",
    )
    window.add_argument(
        "--landscape-at",
        type=int,
        nargs="+",
        default=None,
        help="the landscape table averages each run's values at these steps instead",
    )
    return parser.parse_args(argv)


def _arm_pair(text: str, option: str) -> tuple[str, str]:
    """``"A:B"`` -> ``("A", "B")``; a clear error naming ``option`` otherwise."""
    arm, sep, other = text.partition(":")
    if not sep or not arm or not other or ":" in other:
        raise ValueError(f"{option} {text!r}: expected two arms as A:B")
    return arm, other


def _effects(args) -> list[tuple[str, str, str]]:
    """The decomposition rows ``(name, arm A, arm B)`` of ``--effect`` and ``--effects-file``."""
    effects = []
    for text in args.effect:
        name, sep, pair = text.rpartition("=")
        if not sep or not name:
            raise ValueError(f"--effect {text!r}: expected NAME=A:B")
        effects.append((name, *_arm_pair(pair, f"--effect {name!r}:")))
    if args.effects_file is not None:
        import yaml

        path = args.effects_file
        if not path.is_file():
            raise FileNotFoundError(f"--effects-file {path}: no such file")
        try:
            spec = yaml.safe_load(path.read_text())
        except yaml.YAMLError as err:
            raise ValueError(f"--effects-file {path}: not YAML or JSON ({err})") from None
        if not isinstance(spec, dict):
            raise ValueError(f"--effects-file {path}: expected a mapping of effect name: [A, B]")
        for name, arms in spec.items():
            if not (
                isinstance(arms, list) and len(arms) == 2 and all(isinstance(a, str) for a in arms)
            ):
                raise ValueError(
                    f"--effects-file {path}: effect {name!r} must be a list of two arm names, "
                    f"got {arms!r}"
                )
            effects.append((str(name), *arms))
    return effects


def _check_args(args, algos: list[str]) -> tuple[list, list]:
    """Every option's arms exist in the suite and the area is a window; the family's pairs and
    the decomposition's rows. Raises before anything is written."""
    known = ", ".join(algos)
    for ref in args.reference:
        if ref not in algos:
            raise ValueError(
                f"--reference {ref!r}: no runs of it under {args.results}; "
                f"the algorithms there are {known}"
            )
    if args.area is not None and args.area[0] > args.area[1]:
        raise ValueError(f"--area {args.area[0]} {args.area[1]}: START must not be after END")
    family = [_arm_pair(text, "--family") for text in args.family]
    effects = _effects(args)
    if (family or effects) and args.area is None:
        raise ValueError("--family and --effect compare the area measure: give --area START END")
    named = [("--family", f"{a}:{b}", (a, b)) for a, b in family]
    named += [("effect", repr(name), (a, b)) for name, a, b in effects]
    for option, entry, arms in named:
        for arm in arms:
            if arm not in algos:
                raise ValueError(
                    f"{option} {entry}: no runs of {arm!r} under {args.results}; "
                    f"the algorithms there are {known}"
                )
    return family, effects


def _suite_algos(results: Path, df) -> list[str]:
    """The algorithms with a run directory or a metrics.csv in the suite."""
    dirs = {path.parent.name for path in Path(results).glob("*/*/seed*") if path.is_dir()}
    return sorted(dirs | set(df["algo"]))


def main(argv: list[str] | None = None) -> Path:
    """Writes ``<results>/analysis/``: the plots (none with ``--no-plots``; figures an earlier
    run drew there are left as they are) and ``summary.md`` (see the module docstring)."""
    args = _parse_args(argv)
    df = load_suite(args.results)
    args.family_pairs, args.effects = _check_args(args, _suite_algos(args.results, df))
    out = args.results / "analysis"
    out.mkdir(parents=True, exist_ok=True)
    sections = [f"# Suite `{args.results.name}`", ""]
    for task, task_df in df.groupby("task"):
        task_df, incomplete = complete_runs(task_df, args.frames)
        complete = set(zip(task_df["algo"], task_df["seed"], strict=True))
        left_out = left_out_runs(args.results / task, complete, incomplete)
        if task_df.empty:
            sections += [f"## {task}", "", "No complete run yet.", "", *_left_out_lines(left_out)]
            continue
        sections += _task_section(task, task_df, left_out, args, out)
    (out / "summary.md").write_text("\n".join(sections))
    print(f"wrote {out}")
    return out


def _task_section(task: str, task_df, left_out: dict, args, out: Path) -> list[str]:
    """One task's plots (written to ``out``, unless ``--no-plots``) and its ``summary.md`` part."""
    thresholds = [default_threshold(task_df)] if args.threshold is None else args.threshold
    plot_dir = out if args.plots else None  # None: --no-plots, no figure drawn
    if plot_dir is not None:
        _plot_bands(
            task_df,
            "eval/return",
            "evaluation return",
            f"{task}: evaluation return",
            plot_dir / f"curves_{task}.png",
        )
        _plot_threshold(
            task_df,
            thresholds,
            f"{task}: steps to return",
            plot_dir / f"steps_to_threshold_{task}.png",
        )
        _plot_intervals(
            task_df,
            args.budgets,
            args.last,
            f"{task}: returns and scores",
            plot_dir / f"scores_{task}.png",
            area=args.area,
        )
    complete = sorted(set(zip(task_df["algo"], task_df["seed"], strict=True)))
    sections = [
        f"## {task}",
        "",
        "Complete runs: " + ", ".join(f"{a} seed{k}" for a, k in complete) + ".",
        "",
    ]
    if left_out or args.area is not None:
        sections += [
            "Runs per algorithm (the tables rest on the finished ones only; the seeds columns "
            "say how many):",
            "",
            runs_table(set(complete), left_out),
            "",
        ]
    sections += [summary_table(task_df, args.budgets), ""]
    if args.area is not None:
        sections += _area_sections(task_df, set(complete), left_out, args)
    for reference in args.reference:
        sections += _significance_section(task, task_df, reference, args)
    sections += [
        f"Steps to the threshold{'s' if len(thresholds) > 1 else ''} "
        f"{', '.join(f'{t:g}' for t in thresholds)} (the first evaluation at or above it; "
        "mean +- std over the seeds that reached it):",
        "",
        threshold_table(task_df, thresholds),
        "",
    ]
    sections += _left_out_lines(left_out)
    sections += [
        "Stability of the learning curves (per run, then mean +- std over seeds):",
        "",
        stability_table(task_df),
        "",
    ]
    after = max(args.budgets) // 2
    if any((task_df["key"] == key).any() for key in _PROBE):
        sections += _landscape_section(task_df, args, after)
    return sections + _diagnostic_sections(task, task_df, after, plot_dir)


# The landscape probe's metrics (every algorithm logs them at each evaluation).
_PROBE = ("diag/action_grad_norm", "diag/local_curvature")


def _significance_section(task: str, task_df, reference: str, args) -> list[str]:
    """The summary's significance table against one reference, with its explanation."""
    # The seeds per algorithm most runs have: what bounds the intervals and p below.
    counts = task_df.groupby("algo")["seed"].nunique()
    n = int(counts.mode().max()) if len(counts) else 0
    coverage = (
        "is the seeds' range and covers the mean only about 75% of the time"
        if n == 3
        else "covers the mean less often than its nominal 95%"
    )
    floor = 2 / math.comb(2 * n, n) if n else 1.0  # the exact test's smallest two-sided p
    return [
        f"The return at each budget and each run's score (its mean over its last {args.last} "
        "evaluations), with two 95% intervals of the mean over seeds (SciPy's percentile "
        f"bootstrap, which with {n} seeds {coverage}, and Student's t), the difference of means "
        f"from `{reference}` with Welch's 95% interval, Welch's t-test, and the probability of "
        f"improvement over `{reference}` with the exact Mann-Whitney p ({n} "
        f"runs against {n} cannot go below p = {floor:.2g}); no correction for multiple "
        f"comparisons{f' (plot: `scores_{task}.png`)' if args.plots else ''}:",
        "",
        significance_table(task_df, reference, args.last, budgets=args.budgets, area=args.area),
        "",
        *(
            []
            if reference in set(task_df["algo"])
            else [f"(`{reference}` has no complete run on {task}: nothing to compare.)", ""]
        ),
    ]


def _area_sections(task_df, complete: set, left_out: dict, args) -> list[str]:
    """The primary endpoint: the area measure per algorithm, its tests (Holm over the family)
    and the decomposition table."""
    start, end = args.area
    per_run = area_scores(task_df, start, end)
    tests = area_tests(per_run, args.reference, args.family_pairs)
    family = [t for t in tests if t.in_family]
    sections = [
        f"Primary endpoint, the area measure: each run's mean evaluation return from "
        f"{_steps_label(start)} to {_steps_label(end)} inclusive. Per algorithm, the seeds "
        "with it out of all its runs, mean +- std over them, a 95% Student's t-interval and a "
        "95% percentile bootstrap interval of the mean:",
        "",
        area_table(per_run, _runs_per_algo(complete, left_out)),
        "",
        "Welch's tests of the area measure"
        + (
            f"; Holm's correction over the declared family ({len(family)} tests: "
            + ", ".join(f"{t.arm} - {t.reference}" for t in family)
            + ")"
            if family
            else ""
        )
        + ". Every other test is uncorrected and exploratory:",
        "",
        area_tests_table(tests),
        "",
    ]
    if family:
        sections += _detectable_lines(per_run, family)
    if args.effects:
        sections += [
            "Decomposition: the difference in the area measure between the two arms of each "
            "effect, with Welch's 95% interval and p (Holm's p where the pair is in the family):",
            "",
            decomposition_table(per_run, args.effects, tests),
            "",
        ]
    return sections


def _detectable_lines(per_run, family: Sequence[AreaTest]) -> list[str]:
    """What the family can resolve: the difference a test at Holm's first step finds with 80%
    power, for the family's typical seeds and pooled seed SD; and the differences below it."""
    import numpy as np

    arms = sorted({name for t in family for name in (t.arm, t.reference)})
    samples = [per_run[a].dropna().to_numpy() for a in arms if a in set(_algos(per_run))]
    samples = [x for x in samples if len(x) >= 2]
    if not samples:
        return []
    sd = float(np.sqrt(np.mean([x.var(ddof=1) for x in samples])))
    n = int(np.median([len(x) for x in samples]))
    strict = detectable_difference(sd, n, CONFIDENCE_ALPHA / len(family))
    loose = detectable_difference(sd, n, CONFIDENCE_ALPHA)
    below = [
        f"{t.arm} - {t.reference} ({t.comparison.values.mean() - t.ref_values.mean():.1f})"
        for t in family
        if len(t.comparison.values)
        and len(t.ref_values)
        and abs(t.comparison.values.mean() - t.ref_values.mean()) < strict
    ]
    return [
        f"With {n} seeds per arm and a pooled seed SD of the area of {sd:.1f}, a two-sided test "
        f"at Holm's first step ({CONFIDENCE_ALPHA:g} / {len(family)}) has 80% power for a "
        f"difference of about {strict:.0f} ({loose:.0f} at {CONFIDENCE_ALPHA:g} uncorrected; "
        "t-approximation). Family differences below "
        f"{strict:.0f}: " + (", ".join(below) if below else "none") + ".",
        "",
    ]


def _landscape_section(task_df, args, after: int) -> list[str]:
    """The landscape diagnostics table, over the late evaluations or at given steps."""
    if args.landscape_at:
        where = "at steps " + ", ".join(str(step) for step in args.landscape_at)
        table = landscape_table(task_df, at=args.landscape_at)
    else:
        after = after if args.landscape_after is None else args.landscape_after
        where = f"after {_steps_label(after)}"
        table = landscape_table(task_df, after=after)
    return [
        "The action landscape the actor follows: the probe on fixed replay states "
        "(`diag/action_grad_norm`, `diag/local_curvature`), the relative-entropy term and the "
        "spread of Psi where the algorithm has them, and the overestimation; per run the mean "
        f"of its values {where}, then mean +- std over seeds:",
        "",
        table,
        "",
    ]


def _diagnostic_sections(task: str, task_df, after: int, out: Path | None) -> list[str]:
    """The table of each diagnostic the task's runs logged, and its plot in ``out`` (if any)."""
    sections = []
    for diag in _DIAGNOSTICS:
        if not (task_df["key"] == diag.key).any():
            continue
        if out is not None:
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
