"""The suite analysis: curves, steps-to-threshold, overestimation and the summary table."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from torchrl_cdpp.app.analysis import load_suite, main, steps_to_threshold, summary_table


def write_run(path: Path, returns: list[float], over: list[float]) -> None:
    path.mkdir(parents=True)
    with open(path / "metrics.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["step", "key", "value"])
        for i, (ret, gap) in enumerate(zip(returns, over, strict=True)):
            step = (i + 1) * 5000
            writer.writerow([step, "eval/return", ret])
            writer.writerow([step, "diag/overestimation", gap])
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
        "steps_to_threshold_cheetah-run.png",
    ):
        assert (out / name).stat().st_size > 1000
    assert "| cdpp |" in (out / "summary.md").read_text()


def test_empty_results_dir_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="metrics.csv"):
        load_suite(tmp_path)
