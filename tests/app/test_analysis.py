"""The suite analysis: curves, steps-to-threshold, diagnostics, stability and the summary."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from torchrl_cdpp.app.analysis import (
    compare,
    complete_runs,
    default_threshold,
    diagnostic_table,
    largest_drop,
    load_suite,
    main,
    measures,
    overestimation_table,
    probability_of_improvement,
    significance_table,
    stability_table,
    steps_to_threshold,
    summary_table,
    threshold_table,
)


def write_run(path: Path, returns: list[float], over: list[float]) -> None:
    path.mkdir(parents=True)
    with open(path / "metrics.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["step", "key", "value"])
        for i, (ret, gap) in enumerate(zip(returns, over, strict=True)):
            step = (i + 1) * 5000
            writer.writerow([step, "eval/return", ret])
            writer.writerow([step, "diag/overestimation", gap])
            # As in the app: no shift at the first evaluation (nothing to compare with).
            if i:
                writer.writerow([step, "diag/policy_shift", 0.1 * gap])
            writer.writerow([step, "time/fps", 50.0])


@pytest.fixture
def suite(tmp_path: Path) -> Path:
    root = tmp_path / "suite"
    for seed, offset in enumerate([0.0, 10.0]):
        write_run(
            root / "cheetah-run" / "cdpp" / f"seed{seed}",
            [100 + offset, 300 + offset, 500 + offset, 600],
            [5, 3, 2, 1],
        )
        write_run(
            root / "cheetah-run" / "ddpg" / f"seed{seed}",
            [50 + offset, 100, 200, 250 + offset],
            [20, 30, 40, 50],
        )
    return root


def test_load_suite_reads_every_run(suite):
    df = load_suite(suite)
    assert set(df["algo"]) == {"cdpp", "ddpg"} and set(df["seed"]) == {0, 1}


def test_steps_to_threshold(suite):
    steps = steps_to_threshold(load_suite(suite), 300)
    assert steps[("cdpp", 0)] == 10000 and steps[("cdpp", 1)] == 10000
    assert all(v != v for (algo, _), v in steps.items() if algo == "ddpg")  # never reached: NaN


def test_threshold_table_counts_seeds_and_averages_those_that_reached(suite):
    table = threshold_table(load_suite(suite), 300)
    assert "| cdpp | 2 of 2 | 10000 +- 0 (n=2) |" in table
    assert "| ddpg | 0 of 2 | - |" in table


def test_several_thresholds_get_a_pair_of_columns_each(suite):
    table = threshold_table(load_suite(suite), [300, 550])
    assert "| cdpp | 2 of 2 | 10000 +- 0 (n=2) | 2 of 2 | 20000 +- 0 (n=2) |" in table
    assert "| ddpg | 0 of 2 | - | 0 of 2 | - |" in table
    summary = (main([str(suite), "--threshold", "300", "550"]) / "summary.md").read_text()
    assert "Steps to the thresholds 300, 550" in summary and table in summary


def test_default_threshold_is_halfway_from_the_start_to_the_best_final(suite, tmp_path):
    # First evaluations 100, 110, 50, 60 (mean 80); best mean final: cdpp's 600.
    assert default_threshold(load_suite(suite)) == 340.0
    # Negative returns (Pendulum-like): halfway from -1400 to -200, not half of -200.
    write_run(tmp_path / "p" / "Pendulum-v1" / "sac" / "seed0", [-1400, -600, -200], [0, 0, 0])
    assert default_threshold(load_suite(tmp_path / "p")) == -800.0


def test_summary_table_reports_budgets_final_and_max(suite):
    table = summary_table(load_suite(suite), [10_000, 20_000])
    cdpp = next(line for line in table.splitlines() if line.startswith("| cdpp"))
    assert "305.0 +- 5.0 (n=2)" in cdpp  # return at 10k
    assert "600.0 +- 0.0 (n=2)" in cdpp  # final and max


def test_main_writes_plots_and_summary(suite):
    out = main([str(suite), "--budgets", "10000", "20000"])
    for name in (
        "curves_cheetah-run.png",
        "overestimation_cheetah-run.png",
        "policy_shift_cheetah-run.png",
        "steps_to_threshold_cheetah-run.png",
        "scores_cheetah-run.png",
    ):
        assert (out / name).stat().st_size > 1000
    summary = (out / "summary.md").read_text()
    assert "| cdpp |" in summary
    assert "Stability" in summary and "Policy shift" in summary
    assert "Steps to the threshold" in summary
    # Policy shifts are small fractions of the action range: two digits in the summary.
    assert "| ddpg | 2 | 4.00 +- 0.00 (n=2) |" in summary


def test_overestimation_table_means_per_run_then_over_seeds(suite):
    table = overestimation_table(load_suite(suite), after=10_000)
    cdpp = next(line for line in table.splitlines() if line.startswith("| cdpp"))
    ddpg = next(line for line in table.splitlines() if line.startswith("| ddpg"))
    assert cdpp == "| cdpp | 2 | 2.8 +- 0.0 (n=2) | 1.5 +- 0.0 (n=2) | 1.0 +- 0.0 (n=2) |"
    assert ddpg == "| ddpg | 2 | 35.0 +- 0.0 (n=2) | 45.0 +- 0.0 (n=2) | 50.0 +- 0.0 (n=2) |"


def test_policy_shift_table_skips_the_first_evaluation(suite):
    table = diagnostic_table(load_suite(suite), "diag/policy_shift", after=10_000)
    ddpg = next(line for line in table.splitlines() if line.startswith("| ddpg"))
    # Shifts 3, 4, 5 (0.1 x the gaps 30, 40, 50): the first evaluation has none.
    assert ddpg == "| ddpg | 2 | 4.0 +- 0.0 (n=2) | 4.5 +- 0.0 (n=2) | 5.0 +- 0.0 (n=2) |"


def test_largest_drop_measures_falls_below_the_running_best(suite):
    write_run(suite / "cheetah-run" / "td3" / "seed0", [100, 400, 150, 300], [0, 0, 0, 0])
    write_run(suite / "cheetah-run" / "td3" / "seed1", [100, 200, 180, 50], [0, 0, 0, 0])
    df = load_suite(suite)
    drops = largest_drop(df)
    assert drops[("td3", 0)] == 250 and drops[("td3", 1)] == 150
    assert drops[("cdpp", 0)] == 0  # a curve that never goes down
    td3 = next(line for line in stability_table(df).splitlines() if line.startswith("| td3"))
    # Relative to the ranges 300 and 150: 83.3% and 100%.
    assert td3 == "| td3 | 2 | 200.0 +- 50.0 (n=2) | 91.7 +- 8.3 (n=2) | 1.5 +- 0.5 (n=2) |"


def test_runs_in_progress_are_left_out_and_listed(suite):
    # A third seed stopped after two evaluations: it must not pull the curves or the table.
    write_run(suite / "cheetah-run" / "cdpp" / "seed2", [0.0, 0.0], [99, 99])
    df, incomplete = complete_runs(load_suite(suite))
    assert incomplete == {("cdpp", 2): 10000}
    assert set(zip(df["algo"], df["seed"], strict=True)) == {
        ("cdpp", 0),
        ("cdpp", 1),
        ("ddpg", 0),
        ("ddpg", 1),
    }
    summary = (main([str(suite), "--budgets", "10000", "20000"]) / "summary.md").read_text()
    assert "cdpp seed2 at 10000" in summary
    assert "| cdpp | 2 | 305.0 +- 5.0 (n=2)" in summary  # seed 2 is not averaged in
    # With an explicit budget no run is complete yet.
    assert complete_runs(load_suite(suite), frames=25_000)[0].empty


def test_empty_results_dir_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="metrics.csv"):
        load_suite(tmp_path)


def test_probability_of_improvement_counts_pairs_of_runs():
    assert probability_of_improvement([3, 4], [1, 2]) == 1.0
    assert probability_of_improvement([1, 2], [3, 4]) == 0.0
    # 200 loses both pairs, 400 wins both; a tie counts half.
    assert probability_of_improvement([200, 400], [375, 382.5]) == 0.5
    assert probability_of_improvement([1.0], [1.0]) == 0.5


def test_compare_intervals_of_the_mean():
    values = [150.0, 155.0, 152.0, 149.0, 160.0]
    c = compare(values)
    mean = sum(values) / 5
    # Five seeds: the bootstrap interval lies strictly inside the seeds' range...
    low, high = c.bootstrap_ci
    assert 149.0 < low < mean < high < 160.0
    # ... and the t-interval is mean +- t(0.975, 4) * s / sqrt(5), s the sample deviation.
    s = (sum((v - mean) ** 2 for v in values) / 4) ** 0.5
    half = 2.7764451051977987 * s / 5**0.5
    assert c.t_interval == pytest.approx((mean - half, mean + half))
    # Three seeds: the percentile bootstrap is their range (documented, not hidden).
    assert compare([1.0, 2.0, 4.0]).bootstrap_ci == (1.0, 4.0)
    # One seed, or no spread: no interval at all, rather than a zero-width one.
    assert compare([400.0]).bootstrap_ci is None and compare([3.0, 3.0]).t_interval is None


def test_compare_runs_welch_not_student_and_drops_missing_runs():
    values, ref = [150.0, 170.0, 152.0, float("nan")], [375.0, 382.5]
    c = compare(values, ref=ref)
    assert len(c.values) == 3  # the run without the measure is left out
    # Welch's statistic with unequal sizes and variances (Student's pooled one differs).
    m1, m2 = 472 / 3, 378.75
    v1 = sum((v - m1) ** 2 for v in values[:3]) / 2
    v2 = sum((v - m2) ** 2 for v in ref) / 1
    t = (m1 - m2) / (v1 / 3 + v2 / 2) ** 0.5
    assert c.welch[0] == pytest.approx(t)
    assert c.welch[1] < 0.01
    assert c.improvement == 0.0 and c.improvement_ci == (0.0, 0.0)
    # Exact Mann-Whitney: 3 runs below 2 others is the least likely order, 1 in C(5, 2) = 10,
    # twice for two sides.
    assert c.mann_whitney_p == pytest.approx(0.2)


def test_probability_of_improvement_interval_resamples_each_side_alone():
    # Unequal sizes: a paired bootstrap could not run at all. Overlapping runs: the interval
    # contains 0.5, the point estimate, on both sides.
    c = compare([200.0, 400.0, 390.0], ref=[375.0, 382.5])
    assert c.improvement == pytest.approx(4 / 6)
    low, high = c.improvement_ci
    assert low < 0.5 < c.improvement < high
    # A side with a single run: the estimate exists but there is no interval to draw from it.
    single = compare([400.0], ref=[375.0, 382.5])
    assert single.improvement == 1.0 and single.improvement_ci is None and single.welch is None


def test_significance_table_compares_each_budget_and_the_score(suite):
    # A third algorithm evaluated only every 10k, one run missing its last evaluation.
    write_run(suite / "cheetah-run" / "td3" / "seed0", [0, 10, 0, 20], [0, 0, 0, 0])
    df = load_suite(suite)
    df = df[~((df["algo"] == "td3") & (df["step"] % 10_000 != 0))]
    assert [label for label, _ in measures(df, [5_000, 10_000, 99_000])] == [
        "return @ 5k",
        "return @ 10k",
        "score (mean of last 4 evals)",
    ]  # a budget no run reached has no row
    table = significance_table(df, budgets=[5_000, 10_000])
    rows = {tuple(line.split(" | ")[:2]): line.split(" | ")[2:] for line in table.splitlines()}
    assert rows[("| return @ 5k", "td3")][:2] == ["0", "-"]  # td3 has no evaluation at 5k
    # At 10k: cdpp 300 / 310, ddpg 100 / 100: every ddpg run below every cdpp run.
    ddpg = rows[("| return @ 10k", "ddpg")]
    assert ddpg[:4] == ["2", "100.0 +- 0.0 (n=2)", "-", "-"]  # no spread, no interval
    assert ddpg[4].startswith("-41.00 (") and ddpg[5] == "0.00 [0.00, 0.00]"
    assert ddpg[6] == "0.333 |"  # 2 against 2 never overlapping: 2 / C(4, 2)
    # Scores (last 4 of 4): cdpp 375 and 382.5; the reference has no test against itself.
    cdpp = rows[("| score (mean of last 4 evals)", "cdpp")]
    assert cdpp[:3] == ["2", "378.8 +- 3.8 (n=2)", "[375.0, 382.5]"]
    assert cdpp[4:] == ["-", "-", "- |"]


def test_unknown_reference_is_a_clear_error_before_anything_is_written(suite):
    with pytest.raises(ValueError, match="--reference 'cdpP'.*cdpp, ddpg"):
        main([str(suite), "--reference", "cdpP"])
    assert not (suite / "analysis").exists()
