"""The committed suite summaries are what the analysis makes of the committed raw logs.

docs/RESULTS.md quotes these summaries; regenerating one from its suite's ``metrics.csv`` files
with the documented command must give the committed file byte for byte, so that neither an
analysis change nor an edited log can leave a published table behind.
"""

from __future__ import annotations

import re
import shlex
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
    "ablation60k": [
        *("--frames", "60000", "--budgets", "30000", "45000", "60000"),
        *("--threshold", "1000", "2000", "--area", "20000", "60000", "--reference", "cdpp"),
        "control",
        "--family",
        *(f"{arm}:cdpp" for arm in ("control", "cdpp_alpha0", "cdpp_noise0", "cdpp_beta0")),
        *(f"{arm}:cdpp" for arm in ("cdpp_online", "cdpp_klpolicy", "cdpp_klpolicy09")),
        "--effect",
        "target-actor exploration=cdpp_online:cdpp",
        "critic-guided choice=cdpp_beta0:cdpp",
        "alpha term=cdpp_alpha0:cdpp",
        "smoothing=cdpp_noise0:cdpp_alpha0",
        "kl_center policy=cdpp_klpolicy:cdpp",
        "kl_center policy, alpha 0.9=cdpp_klpolicy09:cdpp",
    ],
}
# Runs per suite: 5 algorithms x 3 seeds, except the ablation (8 arms x 5 seeds, null 2 seeds).
RUNS = {"ablation60k": 42}


@pytest.mark.slow
@pytest.mark.parametrize("suite", sorted(SUITES))
def test_committed_summary_is_the_analysis_of_the_committed_logs(suite, tmp_path):
    logs = sorted((RESULTS / suite).glob("*/*/seed*/metrics.csv"))
    assert len(logs) == RUNS.get(suite, 15)
    for log in logs:
        copy = tmp_path / suite / log.relative_to(RESULTS / suite)
        copy.parent.mkdir(parents=True)
        shutil.copy(log, copy)
        # The analysis reads a run's stdout.log for a non-finite stop (a diverged seed).
        if (log.parent / "stdout.log").exists():
            shutil.copy(log.parent / "stdout.log", copy.parent / "stdout.log")
    # --no-plots: the tables are the point here (the committed page also points to its figures).
    out = main([str(tmp_path / suite), *SUITES[suite], "--no-plots"])
    committed = RESULTS / suite / "analysis" / "summary.md"
    expected = re.sub(r" \(plot: `scores_[^`]+\.png`\)", "", committed.read_text())
    assert (out / "summary.md").read_text() == expected, (
        f"{committed} is stale: regenerate it with `python -m torchrl_cdpp.app.analysis "
        f"benchmarks/results/{suite} {shlex.join(SUITES[suite])}`"
    )
