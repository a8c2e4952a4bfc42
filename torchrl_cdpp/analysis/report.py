"""The suite's ``summary.md``: markdown tables of the measures and tests, and the sentences
that say what each table rests on.

Every number is formatted here and nowhere else, so that a regenerated summary is the
committed one byte for byte (``tests/app/test_results_page.py``). :func:`task_section` is one
task's part of the summary; the tables are usable alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import pandas as pd

from torchrl_cdpp.analysis.loading import (
    DIAGNOSTICS,
    LeftOut,
    RunStatus,
    algos,
    curves,
    last_values,
    updates_differ,
)
from torchrl_cdpp.analysis.statistics import (
    CONFIDENCE_ALPHA,
    AreaTest,
    Comparison,
    area_scores,
    area_tests,
    compare,
    compare_arms,
    default_threshold,
    exact_p_floor,
    family_power,
    holm_of,
    largest_drop,
    measures,
    steps_by_algo,
    steps_label,
)

# The action landscape the actor follows (every algorithm logs the diag/ probe; train/ keys
# where the algorithm has them), with the digits of each column.
LANDSCAPE = {
    "diag/action_grad_norm": 3,
    "diag/local_curvature": 3,
    "train/kl_term": 3,
    "train/psi_spread": 3,
    "diag/overestimation": 1,
}
# The landscape probe's metrics: the landscape table is written when the runs logged either.
PROBE = ("diag/action_grad_norm", "diag/local_curvature")


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A GitHub markdown table of string cells.

    >>> print(markdown_table(["algo", "seeds"], [["cdpp", "3"]]))
    | algo | seeds |
    | --- | --- |
    | cdpp | 3 |
    """
    lines = [header, ["---"] * len(header), *rows]
    return "\n".join("| " + " | ".join(cells) + " |" for cells in lines)


def fmt(values: pd.Series, digits: int = 1) -> str:
    """Mean +- population std over the non-missing values, and their number ("-": none).

    >>> fmt(pd.Series([1.0, 3.0, float("nan")]))
    '2.0 +- 1.0 (n=2)'
    """
    values = values.dropna()
    if not len(values):
        return "-"
    mean, std = values.mean(), values.std(ddof=0)
    return f"{mean:.{digits}f} +- {std:.{digits}f} (n={len(values)})"


def _p(value: float) -> str:
    return "<0.001" if value < 0.001 else f"{value:.3f}"


def _interval(ci: tuple[float, float] | None, digits: int = 1) -> str:
    return f"[{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]" if ci else "-"


def _difference(comparison: Comparison, ref_values) -> str:
    """mean(comparison's runs) - mean(ref_values), or "-" where either side has no run."""
    difference = comparison.difference(ref_values)
    return "-" if difference is None else f"{difference:.1f}"


def summary_table(df: pd.DataFrame, budgets: Sequence[int]) -> str:
    """Return at each budget and final / max, mean +- std over seeds, per algorithm."""
    table = curves(df, "eval/return")
    header = ["algo", "seeds"] + [f"return @ {steps_label(b)}" for b in budgets] + ["final", "max"]
    rows = []
    for algo in algos(table):
        runs = table[algo]
        cells = [algo, str(runs.shape[1])]
        for budget in budgets:
            at = runs.loc[runs.index <= budget]
            cells.append(fmt(at.iloc[-1]) if len(at) and at.index[-1] == budget else "-")
        cells += [fmt(last_values(runs)), fmt(runs.max())]
        rows.append(cells)
    return markdown_table(header, rows)


def threshold_table(df: pd.DataFrame, thresholds: float | Sequence[float]) -> str:
    """Per threshold, how many seeds reached it and their steps to it (mean +- std).

    One pair of columns per threshold: several thresholds show early and late sample
    efficiency side by side (the paper's Fig. 4 uses one, the lower bound of its final returns).
    """
    if not isinstance(thresholds, Sequence):
        thresholds = [thresholds]
    header = ["algo"]
    columns = []
    for threshold in thresholds:
        header += [f"seeds that reached {threshold:g}", f"steps to return >= {threshold:g}"]
        columns.append(dict(iter(steps_by_algo(df, threshold))))
    rows = []
    for algo in columns[0]:
        row = [algo]
        for steps in columns:
            runs = steps[algo]
            row += [f"{runs.notna().sum()} of {len(runs)}", fmt(runs, digits=0)]
        rows.append(row)
    return markdown_table(header, rows)


def stability_table(df: pd.DataFrame) -> str:
    """:func:`~torchrl_cdpp.analysis.statistics.largest_drop`, absolute and as a share of each
    run's return range (max - min, so that returns of any sign and scale compare), and the
    number of evaluations that were lower than the one before, per algorithm."""
    table = curves(df, "eval/return")
    drops = largest_drop(df)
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
        [algo, str(table[algo].shape[1]), fmt(drops[algo]), fmt(relative[algo]), fmt(falls[algo])]
        for algo in algos(table)
    ]
    return markdown_table(header, rows)


def diagnostic_table(df: pd.DataFrame, key: str, after: int, digits: int = 1) -> str:
    """Mean of a diagnostic per run, then mean +- std over seeds per algorithm.

    Three columns: over all the steps the run logged it at, over those after step ``after``, and
    at the last. The app logs ``train/`` keys with each batch it learns from and the others at
    its evaluations, and the headers say which.
    """
    table = curves(df, key)
    rows_are = (
        ("update batch", "update batches")
        if key.startswith("train/")
        else ("evaluation", "evaluations")
    )
    header = [
        "algo",
        "seeds",
        f"all {rows_are[1]}",
        f"after {steps_label(after)}",
        f"last {rows_are[0]}",
    ]
    rows = []
    for algo in algos(table):
        runs = table[algo]
        per_run = [runs.mean(), runs.loc[runs.index > after].mean(), last_values(runs)]
        rows.append([algo, str(runs.shape[1])] + [fmt(v, digits) for v in per_run])
    return markdown_table(header, rows)


def overestimation_table(df: pd.DataFrame, after: int) -> str:
    """:func:`diagnostic_table` of ``diag/overestimation`` (the paper's Fig. 11 quantity)."""
    return diagnostic_table(df, "diag/overestimation", after)


def _significance_row(label: str, algo: str, reference: str, per_run, c: Comparison, ref_values):
    difference = "-"
    if algo != reference:
        difference = _difference(c, ref_values)
        if c.difference_ci:
            difference += f" {_interval(c.difference_ci)}"
    improvement = "-"
    if c.improvement is not None:
        improvement = f"{c.improvement:.2f}"
        if c.improvement_ci:
            improvement += f" {_interval(c.improvement_ci, 2)}"
    return [
        label,
        algo,
        str(len(c.values)),
        fmt(per_run[algo]),
        _interval(c.bootstrap_ci),
        _interval(c.t_interval),
        difference,
        f"{c.welch[0]:.2f} ({_p(c.welch[1])})" if c.welch else "-",
        improvement,
        _p(c.mann_whitney_p) if c.mann_whitney_p is not None else "-",
    ]


def significance_table(
    df: pd.DataFrame,
    reference: str = "cdpp",
    last: int = 4,
    seed: int = 0,
    budgets: Sequence[int] = (),
    area: tuple[int, int] | None = None,
) -> str:
    """Each of :func:`~torchrl_cdpp.analysis.statistics.measures` per algorithm, with intervals
    and tests against ``reference``.

    The columns: mean +- std over seeds; two 95% intervals of the mean over seeds, SciPy's
    percentile bootstrap (10,000 resamples; with 3 seeds it is the seeds' range) and Student's
    t; the difference of means from ``reference`` with Welch's 95% interval, and Welch's t-test;
    and the probability of improvement over ``reference`` with its bootstrap interval and the
    exact Mann-Whitney p. The tests are not corrected for multiple comparisons (one per algorithm
    and measure): :func:`area_tests_table` applies Holm's correction to a declared family.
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
        names = algos(per_run)
        ref = per_run[reference].to_numpy() if reference in names else None
        ref_values = per_run[reference].dropna() if ref is not None else ()
        for algo in names:
            c = compare(per_run[algo].to_numpy(), None if algo == reference else ref, seed)
            rows.append(_significance_row(label, algo, reference, per_run, c, ref_values))
    return markdown_table(header, rows)


def area_table(per_run: pd.Series, runs: dict, seed: int = 0) -> str:
    """Per algorithm, the area measure's mean, 95% t-interval and bootstrap interval.

    ``per_run``: :func:`~torchrl_cdpp.analysis.statistics.area_scores`; ``runs``: each
    algorithm's runs, finished or not, so that the seeds column says on how many of them the
    statistics rest.
    """
    header = ["algo", "seeds", "mean +- std", "95% t-interval", "95% bootstrap CI"]
    rows = []
    present = set(algos(per_run))
    for algo in sorted(runs):
        values = per_run[algo] if algo in present else per_run.iloc[:0]
        c = compare(values.to_numpy(), seed=seed)
        rows.append(
            [
                algo,
                f"{len(c.values)} of {runs[algo]}",
                fmt(values),
                _interval(c.t_interval),
                _interval(c.bootstrap_ci),
            ]
        )
    return markdown_table(header, rows)


_TEST_HEADER = [
    "seeds",
    "difference of means",
    "95% Welch CI",
    "Welch's t",
    "p",
    "Holm p",
    "status",
]


def _test_cells(comparison: Comparison, ref_values, in_family: bool, holm_p, n_family: int):
    """The cells a comparison shares in the tests and the decomposition tables."""
    c = comparison
    return [
        f"{len(c.values)}, {len(ref_values)}",
        _difference(c, ref_values),
        _interval(c.difference_ci),
        f"{c.welch[0]:.2f}" if c.welch else "-",
        _p(c.welch[1]) if c.welch else "-",
        _p(holm_p) if holm_p is not None else "-",
        f"Holm family ({n_family} tests)" if in_family else "exploratory",
    ]


def area_tests_table(tests: Sequence[AreaTest]) -> str:
    """Each :func:`~torchrl_cdpp.analysis.statistics.area_tests` comparison, its difference of
    means with Welch's 95% interval, t and p, and Holm's adjusted p for the family (the rest:
    exploratory)."""
    n_family = sum(t.in_family for t in tests)
    rows = [
        [f"{t.arm} - {t.reference}"]
        + _test_cells(t.comparison, t.ref_values, t.in_family, t.holm_p, n_family)
        for t in tests
    ]
    return markdown_table(["comparison", *_TEST_HEADER], rows)


def decomposition_table(
    per_run: pd.Series,
    effects: Sequence[tuple[str, str, str]],
    tests: Sequence[AreaTest] = (),
    seed: int = 0,
) -> str:
    """Per effect ``(name, arm A, arm B)``, mean(A) - mean(B) of ``per_run`` (the area measure)
    with Welch's 95% interval and p; Holm's p where the pair is in the family of ``tests``,
    otherwise labelled exploratory."""
    n_family = sum(t.in_family for t in tests)
    rows = []
    for name, arm, other in effects:
        comparison, ref_values = compare_arms(per_run, arm, other, seed)
        in_family, holm_p = holm_of(tests, arm, other)
        rows.append(
            [name, f"{arm} - {other}"]
            + _test_cells(comparison, ref_values, in_family, holm_p, n_family)
        )
    return markdown_table(["effect", "arms", *_TEST_HEADER], rows)


def landscape_table(
    df: pd.DataFrame, after: int | None = None, at: Sequence[int] | None = None
) -> str:
    """Per algorithm, each :data:`LANDSCAPE` metric the runs logged, per run mean over the steps
    after ``after`` (or at the steps ``at``), then mean +- std over seeds."""
    returns = curves(df, "eval/return")
    keys = [key for key in LANDSCAPE if (df["key"] == key).any()]
    tables = {key: curves(df, key) for key in keys}
    header = ["algo", "seeds", *(f"`{key}`" for key in keys)]
    rows = []
    for algo in algos(returns):
        cells = [algo, str(returns[algo].shape[1])]
        for key in keys:
            table = tables[key]
            if algo not in set(algos(table)):
                cells.append("-")
                continue
            runs = table[algo]
            window = runs.loc[runs.index.isin(at)] if at else runs.loc[runs.index > after]
            cells.append(fmt(window.mean(), LANDSCAPE[key]))
        rows.append(cells)
    return markdown_table(header, rows)


def _seed_list(items: list[str]) -> str:
    return f"{len(items)} ({', '.join(items)})" if items else "0"


def runs_table(complete: set, left_out: dict[tuple[str, int], LeftOut]) -> str:
    """Per algorithm, its runs, and which seeds finished, are unfinished or diverged."""
    names = sorted({a for a, _ in complete} | {a for a, _ in left_out})
    header = ["algo", "runs", "finished", "unfinished", "diverged"]
    rows = []
    for algo in names:
        finished = sorted(k for a, k in complete if a == algo)
        cells = [algo, "", _seed_list([f"seed{k}" for k in finished])]
        for status in ("unfinished", "diverged"):
            runs = sorted(
                (k, r) for (a, k), r in left_out.items() if a == algo and r.status == status
            )
            cells.append(_seed_list([_at(k, r) for k, r in runs]))
        cells[1] = str(len(finished) + sum(1 for a, _ in left_out if a == algo))
        rows.append(cells)
    return markdown_table(header, rows)


def _at(seed: int, run: LeftOut) -> str:
    return f"seed{seed} at " + ("no eval" if run.last_eval is None else f"{run.last_eval}")


def left_out_lines(left_out: dict[tuple[str, int], LeftOut]) -> list[str]:
    """The summary's sentences listing the runs that are not in the tables."""
    lines = []
    for status, why in (
        ("unfinished", "not finished at the final budget: in progress or stopped"),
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


def updates_lines(statuses: dict[tuple[str, int], RunStatus | None], left_out: dict) -> list[str]:
    """The table of every run whose ``status.json`` counts other updates than an uninterrupted
    run of its config makes to the same frames (a resume that lost or repeated some); nothing
    where no run does, or none says."""
    rows = [
        [
            f"{algo} seed{k}",
            left_out[algo, k].status if (algo, k) in left_out else "complete",
            s.status,
            str(s.frames),
            str(s.updates),
            str(s.expected_updates),
            f"{s.updates - s.expected_updates:+d}",
        ]
        for (algo, k), s in sorted(statuses.items())
        if updates_differ(s)
    ]
    if not rows:
        return []
    header = ["run", "in the tables as", "status.json", "frames", "updates", "expected", "diff"]
    return [
        "Runs whose update count differs from an uninterrupted run's (`status.json`: `updates` "
        "against `expected_updates`, what an uninterrupted run of the same config makes to "
        "the same frames):",
        "",
        markdown_table(header, rows),
        "",
    ]


def _runs_per_algo(complete: set, left_out: dict) -> dict:
    """Each algorithm's number of runs, finished or not (what the tables' "k of n" count)."""
    runs = list(complete) + list(left_out)
    return {algo: sum(1 for a, _ in runs if a == algo) for algo in {a for a, _ in runs}}


@dataclass
class Options:
    """What the command line asks of the summary (``python -m torchrl_cdpp.analysis --help``)."""

    budgets: Sequence[int] = (25_000, 50_000, 100_000)
    thresholds: Sequence[float] | None = None  # None: default_threshold
    references: Sequence[str] = ("cdpp",)
    last: int = 4
    area: tuple[int, int] | None = None
    family: Sequence[tuple[str, str]] = ()
    effects: Sequence[tuple[str, str, str]] = ()
    landscape_after: int | None = None
    landscape_at: Sequence[int] | None = None
    plots: bool = True  # the summary points to the scores plot

    def thresholds_for(self, task_df: pd.DataFrame) -> list[float]:
        return [default_threshold(task_df)] if self.thresholds is None else list(self.thresholds)


def no_complete_run(task: str, left_out: dict, statuses: dict) -> list[str]:
    """A task's part of the summary when none of its runs is complete."""
    return [
        f"## {task}",
        "",
        "No complete run yet.",
        "",
        *left_out_lines(left_out),
        *updates_lines(statuses, left_out),
    ]


def task_section(
    task: str, task_df: pd.DataFrame, left_out: dict, statuses: dict, options: Options
) -> list[str]:
    """One task's part of ``summary.md``: its complete runs, every table, and the left-out runs.

    ``task_df``: the complete runs' rows; ``left_out``: the other runs
    (:func:`~torchrl_cdpp.analysis.loading.split_runs`); ``statuses``: every run's
    ``status.json`` (None where it has none), for the table of update counts.
    """
    thresholds = options.thresholds_for(task_df)
    complete = sorted(set(zip(task_df["algo"], task_df["seed"], strict=True)))
    sections = [
        f"## {task}",
        "",
        "Complete runs: " + ", ".join(f"{a} seed{k}" for a, k in complete) + ".",
        "",
    ]
    if left_out or options.area is not None:
        sections += [
            "Runs per algorithm (the tables rest on the finished ones only; the seeds columns "
            "say how many):",
            "",
            runs_table(set(complete), left_out),
            "",
        ]
    sections += [summary_table(task_df, options.budgets), ""]
    if options.area is not None:
        sections += _area_sections(task_df, set(complete), left_out, options)
    for reference in options.references:
        sections += _significance_section(task, task_df, reference, options)
    sections += [
        f"Steps to the threshold{'s' if len(thresholds) > 1 else ''} "
        f"{', '.join(f'{t:g}' for t in thresholds)} (the first evaluation at or above it; "
        "mean +- std over the seeds that reached it):",
        "",
        threshold_table(task_df, thresholds),
        "",
    ]
    sections += left_out_lines(left_out)
    sections += updates_lines(statuses, left_out)
    sections += [
        "Stability of the learning curves (per run, then mean +- std over seeds):",
        "",
        stability_table(task_df),
        "",
    ]
    after = max(options.budgets) // 2
    if any((task_df["key"] == key).any() for key in PROBE):
        sections += _landscape_section(task_df, options, after)
    return sections + _diagnostic_sections(task_df, after)


def _significance_section(task: str, task_df, reference: str, options: Options) -> list[str]:
    """The summary's significance table against one reference, with its explanation."""
    # The seeds per algorithm most runs have: what bounds the intervals and p below.
    counts = task_df.groupby("algo")["seed"].nunique()
    n = int(counts.mode().max()) if len(counts) else 0
    coverage = (
        "is the seeds' range and covers the mean only about 75% of the time"
        if n == 3
        else "covers the mean less often than its nominal 95%"
    )
    table = significance_table(
        task_df, reference, options.last, budgets=options.budgets, area=options.area
    )
    return [
        f"The return at each budget and each run's score (its mean over its last {options.last} "
        "evaluations), with two 95% intervals of the mean over seeds (SciPy's percentile "
        f"bootstrap, which with {n} seeds {coverage}, and Student's t), the difference of means "
        f"from `{reference}` with Welch's 95% interval, Welch's t-test, and the probability of "
        f"improvement over `{reference}` with the exact Mann-Whitney p ({n} "
        f"runs against {n} cannot go below p = {exact_p_floor(n):.2g}); no correction for "
        "multiple comparisons"
        f"{f' (plot: `scores_{task}.png`)' if options.plots else ''}:",
        "",
        table,
        "",
        *(
            []
            if reference in set(task_df["algo"])
            else [f"(`{reference}` has no complete run on {task}: nothing to compare.)", ""]
        ),
    ]


def _area_sections(task_df, complete: set, left_out: dict, options: Options) -> list[str]:
    """The primary endpoint: the area measure per algorithm, its tests (Holm over the family)
    and the decomposition table."""
    start, end = options.area
    per_run = area_scores(task_df, start, end)
    tests = area_tests(per_run, options.references, options.family)
    family = [t for t in tests if t.in_family]
    holm_note = ""
    if family:
        names = ", ".join(f"{t.arm} - {t.reference}" for t in family)
        holm_note = f"; Holm's correction over the declared family ({len(family)} tests: {names})"
    sections = [
        f"Primary endpoint, the area measure: each run's mean evaluation return from "
        f"{steps_label(start)} to {steps_label(end)} inclusive. Per algorithm, the seeds "
        "with it out of all its runs, mean +- std over them, a 95% Student's t-interval and a "
        "95% percentile bootstrap interval of the mean:",
        "",
        area_table(per_run, _runs_per_algo(complete, left_out)),
        "",
        f"Welch's tests of the area measure{holm_note}. Every other test is uncorrected and "
        "exploratory:",
        "",
        area_tests_table(tests),
        "",
    ]
    if family:
        sections += _power_lines(per_run, family)
    if options.effects:
        sections += [
            "Decomposition: the difference in the area measure between the two arms of each "
            "effect, with Welch's 95% interval and p (Holm's p where the pair is in the family):",
            "",
            decomposition_table(per_run, options.effects, tests),
            "",
        ]
    return sections


def _power_lines(per_run: pd.Series, family: Sequence[AreaTest]) -> list[str]:
    """What the family can resolve (:func:`~torchrl_cdpp.analysis.statistics.family_power`),
    and the family's differences below it."""
    power = family_power(per_run, family)
    if power is None:
        return []
    n, sd, strict, loose = power
    below = [
        f"{t.arm} - {t.reference} ({difference:.1f})"
        for t in family
        if (difference := t.comparison.difference(t.ref_values)) is not None
        and abs(difference) < strict
    ]
    return [
        f"With {n} seeds per arm and a pooled seed SD of the area of {sd:.1f}, a two-sided test "
        f"at Holm's first step ({CONFIDENCE_ALPHA:g} / {len(family)}) has 80% power for a "
        f"difference of about {strict:.0f} ({loose:.0f} at {CONFIDENCE_ALPHA:g} uncorrected; "
        "noncentral t, statsmodels' TTestIndPower). Family differences below "
        f"{strict:.0f}: " + (", ".join(below) if below else "none") + ".",
        "",
    ]


def _landscape_section(task_df, options: Options, after: int) -> list[str]:
    """The landscape diagnostics table, over the late evaluations or at given steps."""
    if options.landscape_at:
        where = "at steps " + ", ".join(str(step) for step in options.landscape_at)
        table = landscape_table(task_df, at=options.landscape_at)
    else:
        after = after if options.landscape_after is None else options.landscape_after
        where = f"after {steps_label(after)}"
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


def _diagnostic_sections(task_df, after: int) -> list[str]:
    """The table of each diagnostic the task's runs logged."""
    sections = []
    for diag in DIAGNOSTICS:
        if (task_df["key"] == diag.key).any():
            sections += [diag.heading, "", diagnostic_table(task_df, diag.key, after, diag.digits)]
            sections.append("")
    return sections
