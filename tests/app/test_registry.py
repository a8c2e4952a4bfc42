"""The algorithm registry: one place that names the algorithms, read by everything else.

The last tests add an algorithm from this module alone (a schema, an Algorithm subclass and a
YAML file in a copy of ``conf/``) and train it through ``make_agent`` and ``Agent.update``.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import re
import shutil
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_cdpp.app import algorithms
from torchrl_cdpp.app.agents import make_agent
from torchrl_cdpp.app.algorithms import DDPG, DDPGConfig, get_algorithm, names, register
from torchrl_cdpp.app.algorithms.cdpp import resolve_cdpp_temperatures
from torchrl_cdpp.app.config import Config, structured_config
from torchrl_cdpp.app.hydra_store import config_dir, register_configs
from torchrl_cdpp.app.settings import ConfigError, setting
from torchrl_cdpp.app.validation import validate_config

from .command_line import TRAIN, run_command_line

ROOT = Path(__file__).resolve().parents[2]
APP = ROOT / "torchrl_cdpp" / "app"
SPEC = Bounded(-torch.ones(2), torch.ones(2), (2,))
N_OBS, BATCH = 3, 8


def test_each_algorithm_has_its_yaml_file_naming_its_schema() -> None:
    for name in names():
        algorithm = get_algorithm(name)
        preset = OmegaConf.load(config_dir() / "algo" / f"{name}.yaml")
        assert preset.name == name
        assert algorithm.schema_name in preset.defaults, (name, list(preset.defaults))
        assert algorithm.config().name in names()


def test_the_config_validation_allows_exactly_the_registered_names() -> None:
    message = "algo.name='ppo' is invalid: must be one of " + ", ".join(map(repr, names()))
    with pytest.raises(ConfigError, match=re.escape(message)):
        validate_config(Config(algo=DDPGConfig(name="ppo")))
    with pytest.raises(KeyError, match="no algorithm named 'ppo'"):
        get_algorithm("ppo")


def test_the_app_page_table_lists_the_registered_algorithms() -> None:
    page = (ROOT / "docs" / "APP.md").read_text()
    section = page.split("\n## Algorithms\n", 1)[1].split("\n#", 1)[0]
    rows = re.findall(r"^\| `([a-z0-9_]+)` \|", section, flags=re.MULTILINE)
    assert rows == list(names())


def test_the_suite_runner_runs_every_registered_algorithm_by_default() -> None:
    run_suite = _run_suite_module()
    arms = run_suite.parse_args(["--suite", "s", "--task", "t", "--frames", "1"]).algos
    assert [(arm.name, arm.preset, arm.overrides) for arm in arms] == [
        (name, name, ()) for name in names()
    ]


def _run_suite_module():
    spec = importlib.util.spec_from_file_location("run_suite", ROOT / "benchmarks/run_suite.py")
    run_suite = importlib.util.module_from_spec(spec)
    sys.modules["run_suite"] = run_suite  # its dataclasses look their module up there
    spec.loader.exec_module(run_suite)
    return run_suite


def test_run_suite_names_an_override_swallowed_by_algos(capsys):
    # `--algos cdpp compile=true` reads compile=true as NAME=PRESET with the preset "true".
    run_suite = _run_suite_module()
    base = ["--suite", "s", "--task", "t"]
    with pytest.raises(SystemExit):
        run_suite.parse_args([*base, "--algos", "cdpp", "compile=true"])
    err = capsys.readouterr().err
    assert "'compile=true'" in err and "after '--'" in err
    # The remedy the message gives works: the override reaches the runs.
    args = run_suite.parse_args([*base, "--algos", "cdpp", "--", "compile=true"])
    assert ([a.name for a in args.algos], args.overrides) == (["cdpp"], ["compile=true"])
    # A misspelt preset gets no hint about overrides.
    with pytest.raises(SystemExit):
        run_suite.parse_args([*base, "--algos", "cddp"])
    err = capsys.readouterr().err
    assert "['cddp']" in err and "after '--'" not in err


def test_run_suite_arms_carry_their_own_overrides_and_seeds(tmp_path):
    run_suite = _run_suite_module()
    base = ["--suite", "s", "--task", "HalfCheetah-v5", "--seeds", "0", "1", "2"]
    args = run_suite.parse_args(
        [*base, "--algos", "cdpp", "a0=cdpp algo.alpha=0", "--", "compile=true"]
    )
    arm = args.algos[1]
    assert (arm.name, arm.preset, arm.overrides) == ("a0", "cdpp", ("algo.alpha=0",))
    # The ablation's suite file: every arm by name, the null arm on seeds 0 and 1 only.
    suite = ROOT / "benchmarks" / "suites" / "ablation60k.yaml"
    args = run_suite.parse_args([*base, "--seeds", "0", "1", "2", "3", "4", "--arms", str(suite)])
    by_name = {arm.name: arm for arm in args.algos}
    assert list(by_name) == [
        "cdpp",
        "control",
        "cdpp_alpha0",
        "cdpp_noise0",
        "cdpp_beta0",
        "cdpp_online",
        "cdpp_klpolicy",
        "cdpp_klpolicy09",
        "null",
    ]
    assert by_name["control"].preset == "ddpg_cdpp_hparams"
    assert by_name["cdpp_klpolicy09"].overrides == ("algo.kl_center=policy", "algo.alpha=0.9")
    work = run_suite.work_list(args)
    assert len(work) == 8 * 5 + 2
    assert [seed for arm, seed in work if arm.name == "null"] == [0, 1]
    assert [seed for _, seed in work] == sorted(seed for _, seed in work)  # seed-major
    # Every arm composes and validates; a typo in an arm's override is named before any run.
    for arm in args.algos:
        run_suite.compose_arm(args, arm)
    bad = run_suite.split_entry("typo=cdpp algo.alpah=0")
    with pytest.raises(ValueError, match=r"arm 'typo'.*alpah"):
        run_suite.compose_arm(args, bad)
    # A malformed suite file is refused with its path.
    broken = tmp_path / "broken.yaml"
    broken.write_text("arms:\n  x: {preset: cdpp, overides: []}\n")
    with pytest.raises(SystemExit):
        run_suite.parse_args([*base, "--arms", str(broken)])


def test_the_cdpp_online_preset_is_what_the_ablation_ran_and_its_200k_suite_composes() -> None:
    # The preset a user picks must be the arm the ablation measured: the same algo config as
    # cdpp with the arm's own overrides, read from the suite file rather than restated here.
    run_suite = _run_suite_module()
    base = ["--suite", "s", "--task", "HalfCheetah-v5"]
    suites = ROOT / "benchmarks" / "suites"
    ablation = run_suite.parse_args([*base, "--arms", str(suites / "ablation60k.yaml")])
    arm = next(arm for arm in ablation.algos if arm.name == "cdpp_online")
    register_configs()
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        preset = compose("config", overrides=["env=HalfCheetah-v5", "algo=cdpp_online"])
        measured = compose(
            "config", overrides=["env=HalfCheetah-v5", f"algo={arm.preset}", *arm.overrides]
        )
        paper = compose("config", overrides=["env=HalfCheetah-v5", "algo=cdpp"])
    assert arm.preset == "cdpp" and arm.overrides  # else the equality below says nothing
    assert preset.algo == measured.algo
    assert preset.algo != paper.algo and not preset.algo.policy_use_target
    # And what the runs recorded: the preset's resolved values on every key their config.yaml
    # holds (the temperatures resolve from null to the paper's on a Gymnasium task).
    resolve_cdpp_temperatures(preset)
    runs = sorted((ROOT / "benchmarks/results/ablation60k/HalfCheetah-v5/cdpp_online").glob("*"))
    assert len(runs) == 5
    for run in runs:
        recorded = OmegaConf.load(run / "config.yaml").algo
        assert {key: preset.algo[key] for key in recorded} == dict(recorded), run.name
    # The follow-up: the preset and a new control, three seeds each, both composing.
    follow_up = run_suite.parse_args(
        [*base, "--seeds", "0", "1", "2", "--arms", str(suites / "online200k.yaml")]
    )
    assert [(a.name, a.preset) for a in follow_up.algos] == [
        ("cdpp_online", "cdpp_online"),
        ("control", "ddpg_cdpp_hparams"),
    ]
    assert len(run_suite.work_list(follow_up)) == 6
    for arm in follow_up.algos:
        run_suite.compose_arm(follow_up, arm)


def test_the_config_imports_the_registry_and_the_algorithms_import_the_settings() -> None:
    # The layering the import test (tests/test_imports.py) keeps free of cycles: config.py reads
    # the registry with a plain import at its top, and no algorithm module imports config.py
    # (what a schema is made of is in settings.py, below both).
    def top_level(path: Path) -> set[str]:
        tree = ast.parse(path.read_text())
        return {node.module for node in tree.body if isinstance(node, ast.ImportFrom)}

    assert "torchrl_cdpp.app.algorithms" in top_level(APP / "config.py")
    for path in sorted((APP / "algorithms").glob("*.py")):
        imported = {
            node.module
            for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, ast.ImportFrom)
        }
        assert "torchrl_cdpp.app.config" not in imported, path.name
        if path.name != "__init__.py":
            assert "torchrl_cdpp.app.algorithms" not in imported, path.name  # the registry


# -- adding an algorithm: this module and one YAML file --------------------------------------


@dataclasses.dataclass
class DelayedDDPGConfig(DDPGConfig):
    """DDPG whose actor and targets move on every ``policy_delay``-th update only."""

    name: str = "ddpg_delayed"
    policy_delay: int = setting(3, ge=1, le=10, doc="critic updates per actor update")


class DelayedDDPG(DDPG):
    name = "ddpg_delayed"
    config = DelayedDDPGConfig

    def policy_delay(self, algo) -> int:
        return int(algo.policy_delay)


YAML = """\
defaults:
  - ddpg_delayed_schema
  - _self_

name: ddpg_delayed
policy_delay: 3
"""


@pytest.fixture
def delayed_ddpg(tmp_path):
    """The algorithm registered, and a copy of ``conf/`` with its YAML file; undone after."""
    algorithm = register(DelayedDDPG())
    conf = tmp_path / "conf"
    shutil.copytree(config_dir(), conf)
    (conf / "algo" / "ddpg_delayed.yaml").write_text(YAML)
    register_configs()
    try:
        yield conf
    finally:
        algorithms.ALGORITHMS.pop(algorithm.name)


def _batch() -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(BATCH, N_OBS),
            "action": SPEC.rand((BATCH,)),
            ("next", "observation"): torch.randn(BATCH, N_OBS),
            ("next", "reward"): torch.randn(BATCH, 1),
            ("next", "done"): torch.zeros(BATCH, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(BATCH, 1, dtype=torch.bool),
        },
        [BATCH],
    )


def test_a_new_algorithm_needs_one_module_and_one_yaml_file(delayed_ddpg) -> None:
    with initialize_config_dir(config_dir=str(delayed_ddpg), version_base="1.3"):
        cfg = compose("config", overrides=["algo=ddpg_delayed", "network.hidden_sizes=[16]"])
    assert OmegaConf.get_type(cfg.algo) is DelayedDDPGConfig
    validate_config(cfg)  # algo.name is one of the registry's, policy_delay has its rule
    cfg.algo.policy_delay = 0
    with pytest.raises(ConfigError, match=re.escape("algo.policy_delay=0 is invalid")):
        validate_config(cfg)
    cfg.algo.policy_delay = 3
    agent = make_agent(cfg, N_OBS, SPEC, torch.device("cpu"))
    assert agent.policy_delay == 3 and agent.loss_keys == {
        "actor": "loss_actor",
        "critic": "loss_value",
    }
    torch.manual_seed(0)
    for n in range(1, 7):
        actor, critic = agent.loss.actor_network_params.clone(), agent.critic_params.clone()
        out = agent.update(_batch())
        assert (agent.critic_params != critic).any()
        assert bool((agent.loss.actor_network_params != actor).any()) == (n % 3 == 0)
        assert ("loss_actor" in out.keys()) == (n % 3 == 0)
    assert agent.critic_value(_batch()).shape == (BATCH,)
    # A run of it resumes: its saved config is read on its schema.
    saved = OmegaConf.to_container(cfg)
    assert OmegaConf.get_type(structured_config(saved).algo) is DelayedDDPGConfig


def test_a_name_is_registered_once(delayed_ddpg) -> None:
    with pytest.raises(ValueError, match="'ddpg_delayed' is registered already"):
        register(DelayedDDPG())
    assert "ddpg_delayed" in names()


def test_a_resume_through_the_runner_keeps_the_runs_first_hydra_record(tmp_path, monkeypatch):
    # Hydra writes .hydra/ into the run directory before the app starts; a resume that wrote
    # there would replace the run's own record (its preset and overrides) with the resume's.
    run_suite = _run_suite_module()
    argv = ["--suite", "s", "--task", "Pendulum-v1", "--frames", "2000", "--algos", "ddpg"]
    # A refused value ends both command lines before anything is built (exit 2), after Hydra
    # has written its record: the first run's, then the resume's.
    args = run_suite.parse_args([*argv, "--results", str(tmp_path), "--", "seed=-1"])
    arm = args.algos[0]
    run_dir = tmp_path / "s" / "Pendulum-v1" / "ddpg" / "seed0"
    first = run_suite.run_arguments(args, arm, 0)
    assert run_command_line(TRAIN, *first, monkeypatch=monkeypatch).returncode == 2

    def hydra_record() -> dict[str, str]:
        return {path.name: path.read_text() for path in (run_dir / ".hydra").glob("*.yaml")}

    record = hydra_record()
    assert "algo=ddpg" in record["overrides.yaml"] and "seed=-1" in record["overrides.yaml"]
    assert set(record) == {"config.yaml", "hydra.yaml", "overrides.yaml"}
    (run_dir / "checkpoints").mkdir()
    (run_dir / "checkpoints" / "last.pt").write_bytes(b"")  # no config.yaml: refused
    resume = run_suite.run_arguments(args, arm, 0)
    assert f"resume={run_dir}" in resume
    assert run_command_line(TRAIN, *resume, monkeypatch=monkeypatch).returncode == 2
    assert hydra_record() == record
    (resumed,) = (run_dir / ".hydra").glob("resume-*/overrides.yaml")
    assert f"resume={run_dir}" in resumed.read_text()
