"""The committed suite summaries are what the analysis makes of the committed raw logs.

docs/RESULTS.md and each suite's page, ``benchmarks/results/<suite>/README.md``, quote these
summaries; regenerating one from its suite's ``metrics.csv`` files with the command its page
documents must give the committed file byte for byte, so that neither an analysis change nor an
edited log can leave a published table behind.
"""

from __future__ import annotations

import re
import shlex
import shutil
from pathlib import Path

import pytest

from torchrl_cdpp.analysis.cli import main
from torchrl_cdpp.analysis.loading import STATUS_FILE

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "benchmarks" / "results"
OVERVIEW = ROOT / "docs" / "RESULTS.md"
COMMAND = "python -m torchrl_cdpp.analysis benchmarks/results/"


def _page(suite: str) -> Path:
    """The suite's own page, where its analysis command is written."""
    return RESULTS / suite / "README.md"


def _commands_on(page: Path) -> list[tuple[str, list[str]]]:
    """The analysis commands a page gives: ``(suite, arguments)`` in the page's order.

    A command spans its line and the ``\\``-continued lines after it.
    """
    lines = iter(page.read_text().splitlines())
    found = []
    for line in lines:
        text = line.strip()
        if not text.startswith(COMMAND):
            continue
        while text.endswith("\\"):
            text = text[:-1] + " " + next(lines, "").strip()
        words = shlex.split(text)
        found.append((Path(words[3]).name, words[4:]))
    return found


def _documented_commands() -> dict[str, list[str]]:
    """Each suite's analysis arguments, read from the command its page gives for it.

    The suite's page is the one place these arguments are written, so the command a reader copies
    is the one this test runs: a page gives one command, for its own suite, and docs/RESULTS.md
    (which links every suite's page) gives none.
    """
    assert not _commands_on(OVERVIEW), (
        f"{OVERVIEW} gives an analysis command: it belongs on the suite's page, {_page('<suite>')}"
    )
    found = {}
    for page in sorted(RESULTS.glob("*/README.md")):
        commands = _commands_on(page)
        assert len(commands) <= 1, f"{page} gives {len(commands)} analysis commands"
        for suite, args in commands:
            assert page == _page(suite), f"{page} gives the analysis command of {suite}"
            found[suite] = args
    return found


SUITES = _documented_commands()
# Runs per suite: 5 algorithms x 3 seeds, except the ablation (8 arms x 5 seeds, null 2 seeds),
# its 200k follow-up (2 arms x 3 seeds) and Hopper-v5 (5 arms x 5 seeds; cheetah-run at the
# defaults is 3 arms x 5 seeds, 15).
RUNS = {"ablation60k": 42, "online200k": 6, "hopper200k": 25}


def test_every_committed_summary_has_its_command_on_the_page():
    # A summary without a documented command would drop out of the check below unnoticed.
    committed = {path.parents[1].name for path in RESULTS.glob("*/analysis/summary.md")}
    missing = sorted(committed - set(SUITES))
    assert not missing, f"no analysis command on {[str(_page(s)) for s in missing]}"
    assert {
        "cheetah100k",
        "pendulum15k",
        "halfcheetah200k",
        "ablation60k",
        "online200k",
    } <= committed


@pytest.mark.slow
@pytest.mark.parametrize("suite", sorted(SUITES))
def test_committed_summary_is_the_analysis_of_the_committed_logs(suite, tmp_path):
    committed = RESULTS / suite / "analysis" / "summary.md"
    if not committed.exists():  # a suite still running (the test above names the finished ones)
        pytest.skip(f"{suite}: no committed summary yet")
    logs = sorted((RESULTS / suite).glob("*/*/seed*/metrics.csv"))
    assert len(logs) == RUNS.get(suite, 15)
    for log in logs:
        copy = tmp_path / suite / log.relative_to(RESULTS / suite)
        copy.parent.mkdir(parents=True)
        shutil.copy(log, copy)
        # How the run ended (finished, stopped, diverged): what says which runs are complete.
        if (log.parent / STATUS_FILE).exists():
            shutil.copy(log.parent / STATUS_FILE, copy.parent / STATUS_FILE)
    # --no-plots: the tables are the point here (the committed page also points to its figures).
    out = main([str(tmp_path / suite), *SUITES[suite], "--no-plots"])
    expected = re.sub(r" \(plot: `scores_[^`]+\.png`\)", "", committed.read_text())
    assert (out / "summary.md").read_text() == expected, (
        f"{committed} is stale: regenerate it with the command {_page(suite)} gives: "
        f"`{COMMAND}{suite} {shlex.join(SUITES[suite])}`"
    )
