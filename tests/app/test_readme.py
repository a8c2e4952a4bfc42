"""The README's commands run as written: each ``make`` target exists, each ``examples/cdpp.py`` and
``examples/evaluate.py`` command line composes and passes the app's validation, each
``benchmarks/run_suite.py`` command line parses, and each Python block is the example file that
``tests/test_integration.py`` runs. No environment is built and nothing is trained here."""

from __future__ import annotations

import itertools
import re
import shlex
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from torchrl_cdpp.app.algorithms import resolve_defaults
from torchrl_cdpp.app.hydra_store import register_configs
from torchrl_cdpp.app.validation import validate_config, validate_evaluate_config

from .test_registry import _run_suite_module

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()


def _blocks(language: str) -> list[str]:
    return re.findall(rf"^```{language}\n(.*?)^```", README, flags=re.MULTILINE | re.DOTALL)


def _commands(program: str) -> list[list[str]]:
    """The README's shell command lines that run ``program``, split as the shell would."""
    found = []
    for block in _blocks("bash"):
        # A command continued with a trailing backslash is one line to the shell.
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            if words[:2] == ["python", program] or words[:1] == [program]:
                found.append(words[2:] if words[0] == "python" else words[1:])
    return found


def _compose(config: str, overrides: list[str]):
    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config, overrides=overrides)


def _runs(overrides: list[str]) -> list[list[str]]:
    """The single runs of a command line: one, or each of a multirun's (``-m a=1,2 b=3``)."""
    if "-m" not in overrides:
        return [overrides]
    axes = [
        [f"{arg.split('=', 1)[0]}={value}" for value in arg.split("=", 1)[1].split(",")]
        for arg in overrides
        if arg != "-m"
    ]
    return [list(run) for run in itertools.product(*axes)]


def test_the_readme_shows_each_kind_of_command():
    # The front page's promise: set-up, train, evaluate, sweep, resume, scale out, suites.
    assert {line[0] for line in _commands("make")} == {"train", "test"}
    train = [" ".join(words) for words in _commands("examples/cdpp.py")]
    for needle in ("env=", "resume=", "-m ", "collector.kind="):
        assert any(needle in line for line in train), needle
    assert _commands("examples/evaluate.py") and _commands("benchmarks/run_suite.py")


def test_the_readme_shows_the_main_command_as_typed_beside_make_train_and_one_figure():
    assert len(README.splitlines()) <= 200
    lines = [line.split("#")[0].strip() for block in _blocks("bash") for line in block.splitlines()]
    assert "python examples/cdpp.py env=cheetah-run" in lines
    # `make train` runs that command: the Makefile's default task is cheetah-run.
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^ENV \?= cheetah-run$", makefile, flags=re.MULTILINE)
    assert "examples/cdpp.py env=$(ENV)" in makefile
    # One figure, committed, with the command that draws it beside it.
    figures = re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", README)
    assert len(figures) == 1 and (ROOT / figures[0]).is_file(), figures
    drawn = [block for block in _blocks("bash") if "torchrl_cdpp.analysis figure" in block]
    assert len(drawn) == 1 and f"--out {figures[0]}" in drawn[0]


def test_each_make_target_of_the_readme_exists():
    targets = set(re.findall(r"^([\w-]+):", (ROOT / "Makefile").read_text(), flags=re.MULTILINE))
    for words in _commands("make"):
        assert words[0] in targets, words


@pytest.mark.parametrize(
    "overrides", _commands("examples/cdpp.py"), ids=lambda words: " ".join(words)[:60]
)
def test_each_training_command_of_the_readme_composes_and_validates(overrides, tmp_path):
    for run in _runs(overrides):
        # The placeholder run directory stands for any run: one that exists here.
        run = [
            f"resume={tmp_path}" if arg.startswith("resume=") and "<" in arg else arg for arg in run
        ]
        assert not any("<" in arg for arg in run), run
        cfg = _compose("config", run)
        validate_config(cfg)
        resolve_defaults(cfg)
        validate_config(cfg)
        for arg in run:
            key, value = arg.split("=", 1)
            if "." in key:  # a key, not a config group (env=, algo=, logger=)
                assert str(OmegaConf.select(cfg, key)) == value, arg


@pytest.mark.parametrize("overrides", _commands("examples/evaluate.py"), ids=" ".join)
def test_each_evaluation_command_of_the_readme_composes_and_validates(overrides, tmp_path):
    checkpoint = tmp_path / "last.pt"
    checkpoint.write_bytes(b"")
    # The placeholder checkpoint path stands for a real one.
    run = [f"checkpoint={checkpoint}" if "<" in arg else arg for arg in overrides]
    cfg = _compose("evaluate", run)
    validate_evaluate_config(cfg)
    assert cfg.episodes == 10 and cfg.video is True


@pytest.mark.parametrize("argv", _commands("benchmarks/run_suite.py"), ids=" ".join)
def test_each_suite_command_of_the_readme_parses(argv):
    args = _run_suite_module().parse_args(argv)
    assert args.task and args.frames > 0 and args.algos


def test_each_python_block_of_the_readme_is_a_runnable_example_file():
    # tests/test_integration.py runs examples/own_pipeline.py; here each block must be one.
    examples = [path.read_text() for path in sorted((ROOT / "examples").glob("*.py"))]
    blocks = _blocks("python")
    assert blocks
    for block in blocks:
        assert any(block.strip() in code for code in examples), block[:200]


def test_each_number_of_the_readme_results_is_on_the_results_pages():
    # The front page copies its results; it computes none. Every number with a decimal point or
    # of three digits or more is in docs/RESULTS.md, a suite's page or a committed summary.md.
    section = README.split("\n## Results at a glance\n", 1)[1].split("\n## ", 1)[0]
    sources = [ROOT / "docs" / "RESULTS.md"]
    sources += sorted((ROOT / "benchmarks" / "results").glob("*/README.md"))
    sources += sorted((ROOT / "benchmarks" / "results").glob("*/analysis/summary.md"))
    text = "\n".join(path.read_text() for path in sources)
    numbers = {
        n for n in re.findall(r"(?:(?<![\w.])-)?\d+(?:\.\d+)?", section) if "." in n or len(n) >= 3
    }
    assert len(numbers) > 50, numbers  # the tables were found
    missing = sorted(n for n in numbers if not re.search(rf"(?<![\d.]){re.escape(n)}(?!\d)", text))
    assert not missing, f"README results not on the results pages: {missing}"
