"""The per-run measures a suite compares, and the intervals and tests between algorithms.

Measures (each a Series indexed by ``(algo, seed)``): the return at a budget, the score (mean of
the last evaluations, :func:`run_scores`), the area (mean over a window, :func:`area_scores`),
steps to a threshold and the largest drop below the running best. Tests: SciPy for Welch's
t-test and interval (``ttest_ind``), Student's t-interval, the percentile bootstrap
(``bootstrap``) and the exact Mann-Whitney p; statsmodels for Holm's correction
(``multipletests``) and the power of a two-sample t-test (``TTestIndPower``).

The probability of improvement is our own, not rliable's: rliable's ``probability_of_improvement``
loops over tasks with one Mann-Whitney call each (about 1 ms), and SciPy's bootstrap calls the
statistic on 10,000 resamples per interval, so this one is vectorised over resamples
(``tests/app/test_analysis.py`` checks that the two agree). The interquartile mean is not
computed: with 3 to 5 seeds per arm it trims at most one run at each end, and no committed table
reports it.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import pandas as pd
from scipy import stats
from statsmodels.stats.multitest import multipletests
from statsmodels.stats.power import TTestIndPower

from torchrl_cdpp.analysis.loading import algos, curves, first_values, last_values

# The confidence level of every interval in the analysis, and the bootstrap's resamples.
CONFIDENCE = 0.95
CONFIDENCE_ALPHA = round(1 - CONFIDENCE, 12)  # the tests' level: 0.05
BOOTSTRAP_RESAMPLES = 10_000


def steps_label(step: int) -> str:
    """How tables name a number of steps.

    >>> steps_label(50_000), steps_label(2_500)
    ('50k', '2.5k')
    """
    return f"{step / 1000:g}k"


def run_scores(df: pd.DataFrame, last: int = 4) -> pd.Series:
    """Each run's score: its mean ``eval/return`` over its last ``last`` evaluations.

    With few seeds, a mean over the last few evaluations is steadier than the final one.
    """
    return curves(df, "eval/return").apply(lambda run: run.dropna().iloc[-last:].mean())


def area_label(area: tuple[int, int]) -> str:
    """How the tables name the area measure over ``area = (start, end)``."""
    return f"area (mean of evals {steps_label(area[0])}-{steps_label(area[1])})"


def area_scores(df: pd.DataFrame, start: int, end: int) -> pd.Series:
    """Each run's area measure: the mean of its ``eval/return`` from ``start`` to ``end``.

    Both ends inclusive. NaN for a run whose last evaluation is before ``end`` (it did not cover
    the window) or with no evaluation in it.
    """
    table = curves(df, "eval/return")
    window = table.loc[(table.index >= start) & (table.index <= end)]
    # A run with no evaluation at all has a NaN last step, which is not >= end.
    covered = table.apply(lambda run: run.dropna().index.max() >= end)
    return window.mean().where(covered)


def measures(
    df: pd.DataFrame,
    budgets: Sequence[int] = (),
    last: int = 4,
    area: tuple[int, int] | None = None,
) -> list[tuple[str, pd.Series]]:
    """The per-run quantities the suite compares, as ``(label, Series indexed by (algo, seed))``.

    The evaluation return at each of ``budgets`` that the runs reached (the paper's "early and
    middle periods of training" are such budgets), then :func:`area_scores` over ``area`` when
    given, then :func:`run_scores`. A run without an evaluation at a budget is NaN there.
    """
    table = curves(df, "eval/return")
    out = [(f"return @ {steps_label(b)}", table.loc[b]) for b in budgets if b in table.index]
    if area is not None:
        out.append((area_label(area), area_scores(df, *area)))
    return out + [(f"score (mean of last {last} evals)", run_scores(df, last))]


def steps_to_threshold(df: pd.DataFrame, threshold: float) -> dict:
    """First evaluation step at which each run's return reaches ``threshold`` (NaN if never)."""
    table = curves(df, "eval/return")
    out = {}
    for column in table.columns:
        series = table[column].dropna()
        hit = series[series >= threshold]
        out[column] = hit.index[0] if len(hit) else np.nan
    return out


def steps_by_algo(df: pd.DataFrame, threshold: float):
    """:func:`steps_to_threshold` as a Series grouped by algorithm (NaN: never reached)."""
    return pd.Series(steps_to_threshold(df, threshold), dtype=float).groupby(level=0)


def default_threshold(df: pd.DataFrame) -> float:
    """Halfway from the mean first evaluation to the best algorithm's mean final return.

    Measured from where the runs start rather than from 0, so that it also means something for
    tasks whose returns are negative (Pendulum) or start far from 0.
    """
    table = curves(df, "eval/return")
    start = first_values(table).mean()
    best_final = last_values(table).groupby(level=0).mean().max()
    return float(round(start + (best_final - start) / 2, 1))


def largest_drop(df: pd.DataFrame) -> pd.Series:
    """Per run, the largest fall of the evaluation return below its own best so far.

    ``max_t (max_{t' <= t} R_t' - R_t)``: 0 for a curve that never goes down, large for one
    that collapses after learning. A simple, assumption-free reading of the paper's "more
    stable" claim (Sec. V), computed on the same evaluations as the curves.
    """
    table = curves(df, "eval/return")
    return (table.cummax() - table).max()


def bootstrap_ci(samples: tuple, statistic, seed: int) -> tuple[float, float] | None:
    """SciPy's percentile bootstrap of ``statistic``, each sample resampled on its own.

    None when a sample has a single value: there is nothing to resample. With ``n <= 3`` values
    the interval is the sample's range (a resample of three equal draws is more likely than
    2.5%), which covers the mean about 75% of the time at ``n = 3``: hence the t-interval
    beside it in the tables.
    """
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
    neither tends to be ahead. Vectorised over leading dimensions (``axis`` is the runs'), as
    SciPy's bootstrap hands it a batch of resamples.

    >>> float(probability_of_improvement([200.0, 400.0], [375.0, 382.5]))
    0.5
    """
    x = np.moveaxis(np.asarray(x, dtype=float), axis, -1)[..., :, None]
    y = np.moveaxis(np.asarray(y, dtype=float), axis, -1)[..., None, :]
    return ((x > y) + 0.5 * (x == y)).mean(axis=(-2, -1))


class Comparison(NamedTuple):
    """One algorithm's values of one measure, and how they compare with the reference's.

    Each field is None where it is undefined (too few runs, no spread, no reference).
    """

    values: np.ndarray  # over seeds, missing runs dropped
    bootstrap_ci: tuple[float, float] | None  # of the mean (:func:`bootstrap_ci`)
    t_interval: tuple[float, float] | None  # of the mean, Student's t (exact if normal)
    welch: tuple[float, float] | None  # Welch's (t, p) against the reference
    improvement: float | None  # P(algo > reference) + P(tie) / 2
    improvement_ci: tuple[float, float] | None  # its bootstrap interval
    mann_whitney_p: float | None  # exact two-sided p of the same pairwise comparison
    # Welch's interval of mean(values) - mean(ref) (Welch-Satterthwaite degrees of freedom).
    difference_ci: tuple[float, float] | None = None

    def difference(self, ref_values) -> float | None:
        """mean(values) - mean(ref_values), or None where either side has no run."""
        if not len(self.values) or not len(ref_values):
            return None
        return float(self.values.mean() - np.mean(ref_values))


def _dropna(values) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    return values[~np.isnan(values)]


def _t_interval(values: np.ndarray) -> tuple[float, float]:
    low, high = stats.t.interval(
        CONFIDENCE, len(values) - 1, loc=values.mean(), scale=stats.sem(values)
    )
    return float(low), float(high)


def _welch(values: np.ndarray, ref: np.ndarray):
    """Welch's ``(t, p)`` and interval of the difference of means, or ``(None, None)``."""
    if min(len(values), len(ref)) < 2 or max(np.ptp(values), np.ptp(ref)) == 0:
        return None, None
    with warnings.catch_warnings():
        # One side's runs may all be equal (e.g. a return clipped at a task's bound): Welch's
        # test is still defined, SciPy only warns about that side's moments.
        warnings.filterwarnings("ignore", "Precision loss", RuntimeWarning)
        test = stats.ttest_ind(values, ref, equal_var=False)
        low, high = test.confidence_interval(CONFIDENCE)
    return (float(test.statistic), float(test.pvalue)), (float(low), float(high))


def compare(values, ref=None, seed: int = 0) -> Comparison:
    """:class:`Comparison` of ``values`` (one algorithm's runs) with ``ref`` (the reference's).

    NaNs (runs without the measure) are dropped. Welch's t-test needs two runs on each side and
    some spread; the probability of improvement's interval resamples each side's runs
    independently, and the exact Mann-Whitney p says what that interval cannot with few seeds
    (3 runs against 3 that never overlap: an interval of [1, 1], yet p = 0.1).

    >>> c = compare([4.0, 5.0, 6.0], ref=[1.0, 2.0, 3.0])
    >>> c.improvement, c.improvement_ci, round(c.mann_whitney_p, 2)
    (1.0, (1.0, 1.0), 0.1)
    """
    values = _dropna(values)
    spread = len(values) > 1 and np.ptp(values) > 0
    ci = bootstrap_ci((values,), np.mean, seed) if spread else None
    t_interval = _t_interval(values) if spread else None
    if ref is None:
        return Comparison(values, ci, t_interval, None, None, None, None)
    ref = _dropna(ref)
    welch, difference_ci = _welch(values, ref)
    improvement = improvement_ci = mann_whitney_p = None
    if len(values) and len(ref):
        improvement = float(probability_of_improvement(values, ref))
        improvement_ci = bootstrap_ci((values, ref), probability_of_improvement, seed)
        mann_whitney_p = float(stats.mannwhitneyu(values, ref, method="exact").pvalue)
    return Comparison(
        values, ci, t_interval, welch, improvement, improvement_ci, mann_whitney_p, difference_ci
    )


def holm(pvalues: Sequence[float | None]) -> list[float | None]:
    """Holm's step-down adjusted p-values of one family of tests, in the input's order.

    statsmodels' ``multipletests(method="holm")``. A test that could not run (None) keeps its
    place in the family as p = 1, so that the family keeps the size it was declared with, and
    its adjusted p stays None.

    >>> [round(p, 12) for p in holm([0.01, 0.04, 0.03])]
    [0.03, 0.06, 0.06]
    >>> holm([0.02, None])
    [0.04, None]
    """
    if not pvalues:
        return []
    filled = [1.0 if p is None else p for p in pvalues]
    adjusted = multipletests(filled, method="holm")[1]
    return [None if p is None else float(a) for p, a in zip(pvalues, adjusted, strict=True)]


def detectable_difference(sd: float, n: int, alpha: float, power: float = 0.8) -> float:
    """The difference of means that a two-sided two-sample t-test at ``alpha`` finds with
    ``power``, for two arms of ``n`` seeds each with seed standard deviation ``sd``.

    statsmodels' ``TTestIndPower`` solved for the effect size (noncentral t, ``2n - 2`` degrees
    of freedom), times ``sd``. A guide to what a family of tests can resolve, not a test.

    >>> round(detectable_difference(1.0, 20, 0.05), 3)  # Cohen's d for 80% power, 20 per arm
    0.909
    """
    effect = TTestIndPower().solve_power(
        effect_size=None, nobs1=n, alpha=alpha, power=power, ratio=1.0, alternative="two-sided"
    )
    return float(effect) * sd


class AreaTest(NamedTuple):
    """One comparison of the area measure: ``arm`` against ``reference``."""

    arm: str
    reference: str
    comparison: Comparison  # compare(arm's values, reference's values)
    ref_values: np.ndarray  # the reference's runs with the measure
    holm_p: float | None  # None outside the family, or where the test could not run
    in_family: bool


def compare_arms(per_run: pd.Series, arm: str, reference: str, seed: int = 0):
    """:func:`compare` of two algorithms' runs in ``per_run``; and the reference's values."""

    def values(algo):
        present = algo in per_run.index.get_level_values(0)
        return _dropna(per_run[algo].to_numpy(dtype=float) if present else [])

    ref = values(reference)
    return compare(values(arm), ref, seed), ref


def area_tests(
    per_run: pd.Series,
    references: Sequence[str],
    family: Sequence[tuple[str, str]] = (),
    seed: int = 0,
) -> list[AreaTest]:
    """Welch's test of each ``family`` pair ``(arm, reference)``, then of every other
    algorithm against each of ``references``; Holm's correction over the family only.

    A pair whose reverse is already tested is not tested again (the same test, sign flipped);
    a pair named twice, either way round, is one test of the family.
    """
    unique = []
    for pair in family:
        if not any(set(pair) == set(kept) for kept in unique):
            unique.append(tuple(pair))
    pairs = unique + [(a, ref) for ref in references for a in algos(per_run) if a != ref]
    seen, tests = set(), []
    for arm, ref in pairs:
        if (arm, ref) in seen or (ref, arm) in seen:
            continue
        seen.add((arm, ref))
        comparison, ref_values = compare_arms(per_run, arm, ref, seed)
        tests.append(AreaTest(arm, ref, comparison, ref_values, None, False))
    n = len(unique)
    adjusted = holm([t.comparison.welch[1] if t.comparison.welch else None for t in tests[:n]])
    tests[:n] = [
        t._replace(holm_p=p, in_family=True) for t, p in zip(tests[:n], adjusted, strict=True)
    ]
    return tests


def holm_of(tests: Sequence[AreaTest], arm: str, reference: str) -> tuple[bool, float | None]:
    """Whether ``arm`` vs ``reference`` (either way round) is in the family, and its Holm p."""
    for t in tests:
        if t.in_family and {t.arm, t.reference} == {arm, reference}:
            return True, t.holm_p
    return False, None


def family_power(per_run: pd.Series, family: Sequence[AreaTest]):
    """What a Holm family can resolve: ``(seeds, pooled seed SD, difference at Holm's first
    step, difference uncorrected)``, from the family's arms' typical seeds and pooled sample
    variance (:func:`detectable_difference`, 80% power); None without two runs in any arm."""
    arms = sorted({name for t in family for name in (t.arm, t.reference)})
    present = set(algos(per_run))
    samples = [_dropna(per_run[a].to_numpy()) for a in arms if a in present]
    samples = [x for x in samples if len(x) >= 2]
    if not samples:
        return None
    sd = float(np.sqrt(np.mean([x.var(ddof=1) for x in samples])))
    n = int(np.median([len(x) for x in samples]))
    strict = detectable_difference(sd, n, CONFIDENCE_ALPHA / len(family))
    return n, sd, strict, detectable_difference(sd, n, CONFIDENCE_ALPHA)


def exact_p_floor(n: int) -> float:
    """The exact two-sided Mann-Whitney test's smallest p for ``n`` runs against ``n``.

    >>> exact_p_floor(3)
    0.1
    """
    return 2 / math.comb(2 * n, n) if n else 1.0
