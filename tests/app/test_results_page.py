"""The committed suite summaries are what the analysis makes of the committed raw logs.

docs/RESULTS.md quotes these summaries; regenerating one from its suite's ``metrics.csv`` files
with the documented command must give the committed file byte for byte, so that neither an
analysis change nor an edited log can leave a published table behind.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from torchrl_cdpp.app.analysis import main

RESULTS = Path(__file__).resolve().parents[2] / "benchmarks" / "results"

# Each complete suite and the analysis arguments docs/RESULTS.md gives for it.
SUITES = {
    "cheetah100k": ["--frames", "100000"],
    "pendulum15k": ["--frames", "15000", "--budgets", "5000", "10000", "15000"],
    "halfcheetah200k": [
        *("--frames", "200000", "--budgets", "50000", "100000", "200000"),
        *("--threshold", "2000", "3000", "4000"),
    ],
}


@pytest.mark.slow
@pytest.mark.parametrize("suite", sorted(SUITES))
def test_committed_summary_is_the_analysis_of_the_committed_logs(suite, tmp_path):
    logs = sorted((RESULTS / suite).glob("*/*/seed*/metrics.csv"))
    assert len(logs) == 15  # 5 algorithms x 3 seeds
    for log in logs:
        copy = tmp_path / suite / log.relative_to(RESULTS / suite)
        copy.parent.mkdir(parents=True)
        shutil.copy(log, copy)
    # --no-plots: the tables are the point here (the committed page also points to its figures).
    out = main([str(tmp_path / suite), *SUITES[suite], "--no-plots"])
    committed = RESULTS / suite / "analysis" / "summary.md"
    expected = re.sub(r" \(plot: `scores_[^`]+\.png`\)", "", committed.read_text())
    assert (out / "summary.md").read_text() == expected, (
        f"{committed} is stale: regenerate it with `python -m torchrl_cdpp.app.analysis "
        f"benchmarks/results/{suite} {' '.join(SUITES[suite])}`"
    )
