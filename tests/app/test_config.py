"""Tests of the Hydra configuration: schemas, YAML composition and ``validate_config``."""

from __future__ import annotations

import dataclasses
import itertools
import os
import re
from pathlib import Path

import pandas as pd
import pytest
import yaml
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import DictConfig, OmegaConf

from torchrl_cdpp.app.algorithms import (
    ALGORITHMS,
    DDPG,
    CDPPConfig,
    DDPGConfig,
    resolve_defaults,
    schemas,
)
from torchrl_cdpp.app.algorithms.cdpp import resolve_cdpp_temperatures
from torchrl_cdpp.app.config import Config
from torchrl_cdpp.app.hydra_store import config_dir, register_configs
from torchrl_cdpp.app.settings import ConfigError
from torchrl_cdpp.app.validation import validate_config
from torchrl_cdpp.temperature import PAPER_ETA

ROOT = Path(__file__).resolve().parents[2]
CONF = ROOT / "conf"


@pytest.fixture(scope="module", autouse=True)
def _schemas() -> None:
    register_configs()


def compose_cfg(*overrides: str, hydra_config: bool = False) -> DictConfig:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=hydra_config)


def test_config_dir_is_the_repository_conf() -> None:
    assert config_dir() == CONF


def _yaml(path: Path) -> dict:
    """A YAML file of conf/ as OmegaConf reads it (5e-3 is a float), without its defaults list."""
    values = OmegaConf.to_container(OmegaConf.load(path))
    values.pop("defaults", None)
    return values


def test_defaults_resolve() -> None:
    # The options conf/config.yaml's defaults list names are the ones composed, with their values.
    defaults = OmegaConf.load(CONF / "config.yaml").defaults
    chosen = {k: v for entry in defaults if not isinstance(entry, str) for k, v in entry.items()}
    assert set(chosen) == {"env", "algo", "logger"}
    cfg = compose_cfg()
    for group, option in chosen.items():
        own = _yaml(CONF / group / f"{option}.yaml")
        assert own and {key: cfg[group][key] for key in own} == own, (group, option)


@pytest.mark.parametrize("preset", sorted(p.stem for p in (CONF / "algo").glob("*.yaml")))
def test_algo_presets_are_their_schema_with_their_own_values(preset: str) -> None:
    # Each preset builds on the schema registered for its algo.name, changes only the keys it
    # lists, and composes to a config that validates.
    from hydra.core.config_store import ConfigStore

    path = CONF / "algo" / f"{preset}.yaml"
    own = _yaml(path)
    schema = schemas()[own["name"]]
    (listed,) = [d for d in OmegaConf.load(path).defaults if d != "_self_"]
    stored = ConfigStore.instance().repo["algo"][f"{listed}.yaml"].node
    assert OmegaConf.get_type(stored) is schema
    cfg = compose_cfg(f"algo={preset}", "env=HalfCheetah-v5")
    assert OmegaConf.get_type(cfg.algo) is schema
    assert OmegaConf.to_object(cfg.algo) == schema(**own)
    assert set(cfg.algo) == {f.name for f in dataclasses.fields(schema)}  # no other keys
    validate_config(cfg)


@pytest.mark.parametrize(
    "overrides",
    [["env=cheetah-run"], ["env=walker-walk"], ["env=hopper-hop"], ["env.name=reacher-easy"]],
)
@pytest.mark.parametrize("algo", ["cdpp", "cdpp_b"])
def test_cdpp_runs_with_automatic_temperatures_on_dm_control(overrides, algo) -> None:
    # The paper's fixed values are inert at DM Control's reward scale (docs/MECHANISMS.md).
    cfg = compose_cfg(*overrides, f"algo={algo}")
    resolve_cdpp_temperatures(cfg)
    assert (cfg.algo.name, cfg.algo.eta, cfg.algo.beta) == (algo, "auto", "auto")
    validate_config(cfg)


@pytest.mark.parametrize(
    "overrides",
    [
        ["env=cheetah-run", "algo=cdpp_paper"],
        ["env=cheetah-run", "algo.eta=0.05", "algo.beta=1.0"],
        ["env=HalfCheetah-v5"],
        # The backend decides, not the preset: a Gymnasium task named over the default preset.
        ["env.name=Ant-v5"],
    ],
)
def test_the_papers_temperatures_are_one_override_away(overrides) -> None:
    cfg = compose_cfg(*overrides)
    resolve_cdpp_temperatures(cfg)
    assert (cfg.algo.name, cfg.algo.eta, cfg.algo.beta) == ("cdpp", 0.05, 1.0)


def test_explicit_temperatures_are_kept_and_baselines_untouched() -> None:
    # resolve_defaults: each algorithm's own hook (CDPP's is resolve_cdpp_temperatures).
    cfg = compose_cfg("env=cheetah-run", "algo.eta=0.2")
    resolve_defaults(cfg)
    assert (cfg.algo.eta, cfg.algo.beta) == (0.2, "auto")
    for name in ("ddpg", "td3", "sac"):
        cfg = compose_cfg("env=cheetah-run", f"algo={name}")
        resolve_defaults(cfg)
        assert OmegaConf.to_object(cfg.algo) == schemas()[name]()


def test_the_saved_config_records_the_resolved_temperatures(tmp_path) -> None:
    from torchrl_cdpp.app.launch import prepare_run

    # The config prepare_run returns is the one the run saves as config.yaml (trainer.start).
    cfg, run_dir, (lock,) = prepare_run(compose_cfg("env=cheetah-run"), tmp_path / "run", [])
    os.close(lock)
    assert not (run_dir / "config.yaml").exists()  # written once the run is built
    saved = OmegaConf.create(OmegaConf.to_yaml(cfg, resolve=True))
    assert (saved.algo.eta, saved.algo.beta) == ("auto", "auto")


def test_defaults_are_valid() -> None:
    validate_config(compose_cfg())


def test_defaults_match_the_dataclasses() -> None:
    assert OmegaConf.to_object(compose_cfg()) == Config(algo=CDPPConfig())


def test_cdpp_b_is_the_boltzmann_operator() -> None:
    cfg = compose_cfg("algo=cdpp_b", "env=HalfCheetah-v5")
    resolve_cdpp_temperatures(cfg)
    assert (cfg.algo.name, cfg.algo.operator, cfg.algo.eta) == ("cdpp_b", "boltzmann", PAPER_ETA)


def test_any_task_by_name_alone() -> None:
    cfg = compose_cfg("env.name=reacher-easy")
    validate_config(cfg)
    assert cfg.env.name == "reacher-easy"


@pytest.mark.parametrize("preset", sorted(p.stem for p in (CONF / "env").glob("*.yaml")))
def test_env_presets_compose_and_validate(preset: str) -> None:
    cfg = compose_cfg(f"env={preset}")
    validate_config(cfg)
    assert cfg.env.name == preset


@pytest.mark.parametrize("backend", ["csv", "wandb", "tensorboard", "none"])
def test_logger_presets_set_the_backend(backend: str) -> None:
    assert compose_cfg(f"logger={backend}").logger.backend == backend


def test_unknown_key_fails_at_composition() -> None:
    with pytest.raises(ConfigCompositionException, match="algo.etaa"):
        compose_cfg("algo.etaa=1")


def test_key_of_another_algorithm_fails_at_composition() -> None:
    with pytest.raises(ConfigCompositionException, match="algo.eta"):
        compose_cfg("algo=ddpg", "algo.eta=0.1")


@pytest.mark.parametrize(
    "override", ["algo.num_samples=abc", "env.frame_skip=1.5", "logger.video=maybe"]
)
def test_wrong_type_fails_at_composition(override: str) -> None:
    with pytest.raises(ConfigCompositionException):
        compose_cfg(override)


def test_run_dir_names_algo_env_and_seed() -> None:
    cfg = compose_cfg("algo=ddpg", "env=Pendulum-v1", "seed=3", hydra_config=True)
    assert re.fullmatch(
        r"outputs/\d{4}-\d\d-\d\d/\d\d-\d\d-\d\d_ddpg_Pendulum-v1_s3", cfg.hydra.run.dir
    )


def test_sweep_dir_is_under_multirun() -> None:
    assert compose_cfg(hydra_config=True).hydra.sweep.dir.startswith("multirun/")


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["algo.eta=-1"], "algo.eta=-1 is invalid: must be a number in (0, 1e4], 'auto' or null"),
        (
            ["algo.eta=fast"],
            "algo.eta='fast' is invalid: must be a number in (0, 1e4], 'auto' or null",
        ),
        (["algo.eta=0"], "algo.eta=0 is invalid: must be a number in (0, 1e4], 'auto' or null"),
        (
            ["algo.eta_target_entropy=1.0"],
            "algo.eta_target_entropy=1.0 is invalid: must be in the open interval (0, 1)",
        ),
        (
            ["algo.beta_target_entropy=0"],
            "algo.beta_target_entropy=0.0 is invalid: must be in the open interval (0, 1)",
        ),
        (
            ["algo.beta=warm"],
            "algo.beta='warm' is invalid: must be a number in [0, 1e4], 'auto' or null",
        ),
        (["env.reward_scale=0"], "env.reward_scale=0.0 is invalid: must be in [1e-06, 1e6]"),
        (["env.reward_scale=-2"], "env.reward_scale=-2.0 is invalid: must be in [1e-06, 1e6]"),
        (["env.reward_scale=1e-7"], "env.reward_scale=1e-07 is invalid: must be in [1e-06, 1e6]"),
        (["checkpoint.buffer_dir=''"], "checkpoint.buffer_dir='' is invalid"),
        (["algo.num_samples=0"], "algo.num_samples=0 is invalid: must be an integer in [1, 4096]"),
        (["algo.noise_std=-0.1"], "algo.noise_std=-0.1 is invalid: must be in [0, 100]"),
        (["algo.alpha=-1"], "algo.alpha=-1.0 is invalid: must be in [0, 1000]"),
        (["algo.operator=softmax"], "algo.operator='softmax' is invalid: must be one of"),
        (
            ["algo.mc_dtype=float16"],
            "algo.mc_dtype='float16' is invalid: must be one of 'float32', 'bfloat16', 'auto'",
        ),
        (["algo.mc_dtype=bf16"], "algo.mc_dtype='bf16' is invalid: must be one of"),
        (["algo.policy_num_samples=0"], "algo.policy_num_samples=0 is invalid"),
        (
            ["algo.policy_noise_std=-1"],
            "algo.policy_noise_std=-1.0 is invalid: must be in [0, 100]",
        ),
        (["algo.beta=-2"], "algo.beta=-2 is invalid: must be a number in [0, 1e4], 'auto' or null"),
        (["algo.gamma=0"], "algo.gamma=0.0 is invalid: must be in (0, 1]"),
        (["algo.gamma=1.5"], "algo.gamma=1.5 is invalid: must be in (0, 1]"),
        (["algo.tau=0"], "algo.tau=0.0 is invalid: must be in (0, 1]"),
        (["algo.actor_lr=0"], "algo.actor_lr=0.0 is invalid: must be in (0, 1]"),
        (["algo.critic_lr=-1e-3"], "algo.critic_lr=-0.001 is invalid: must be in (0, 1]"),
        (["algo=ddpg", "algo.exploration_noise_std=-1"], "algo.exploration_noise_std=-1.0"),
        (["algo.name=ppo"], "algo.name='ppo' is invalid: must be one of"),
        (["seed=-1"], "seed=-1 is invalid"),
        (["device=gpu"], "device='gpu' is invalid: must be 'cpu', 'cuda', 'cuda:N' or 'auto'"),
        (["cudagraphs=true"], "cudagraphs=True is invalid: needs a CUDA device"),
        (
            ["compile=true", "compile_backend=tensorrt"],
            "compile_backend='tensorrt' is invalid: must be one of 'inductor', 'aot_eager', 'eager'",
        ),
        (["resume=''"], "resume='' is invalid: must be null or a non-empty string"),
        (["env.name=chetah-run"], "env.name='chetah-run' is invalid: unknown task"),
        (["env.backend=brax"], "env.backend='brax' is invalid: must be one of"),
        (["env.backend=gym"], "env.name='cheetah-run' is invalid: not a Gymnasium id"),
        (["env.frame_skip=0"], "env.frame_skip=0 is invalid: must be an integer in [1, 100]"),
        (["env.max_episode_steps=0"], "env.max_episode_steps=0 is invalid"),
        (["collector.total_frames=0"], "collector.total_frames=0 is invalid"),
        (["collector.init_random_frames=-1"], "collector.init_random_frames=-1 is invalid"),
        (["collector.frames_per_batch=0"], "collector.frames_per_batch=0 is invalid"),
        (
            ["collector.total_frames=50"],
            "collector.frames_per_batch=100 is invalid: must be <= collector.total_frames=50",
        ),
        (["collector.env_per_collector=3"], "must be a multiple of collector.env_per_collector=3"),
        (["collector.kind=async"], "collector.kind='async' is invalid: must be one of 'sync'"),
        (["replay_buffer.size=0"], "replay_buffer.size=0 is invalid"),
        (
            ["replay_buffer.n_steps=0"],
            "replay_buffer.n_steps=0 is invalid: must be an integer in [1, 100]",
        ),
        (["replay_buffer.n_steps=101"], "replay_buffer.n_steps=101 is invalid"),
        (
            ["replay_buffer.n_steps=51", "collector.env_per_collector=2"],
            "replay_buffer.n_steps=51 is invalid: must be <= 50, the steps of one environment "
            "in a collected batch (collector.frames_per_batch=100 / collector.env_per_collector=2",
        ),
        (
            ["replay_buffer.n_steps=26", "collector.kind=multi_sync", "collector.num_workers=4"],
            "must be <= 25, the steps of one environment in a collected batch "
            "(collector.frames_per_batch=100 / collector.env_per_collector=1 x "
            "collector.num_workers=4 with collector.kind=multi_sync)",
        ),
        (["optim.batch_size=0"], "optim.batch_size=0 is invalid"),
        (
            ["replay_buffer.size=32"],
            "optim.batch_size=64 is invalid: must be <= replay_buffer.size",
        ),
        (["optim.utd_ratio=0"], "optim.utd_ratio=0.0 is invalid: must be in (0, 64]"),
        (["optim.max_grad_norm=0"], "optim.max_grad_norm=0.0 is invalid: must be in (0, 1e6]"),
        (["network.hidden_sizes=[]"], "network.hidden_sizes=[] is invalid"),
        (["network.hidden_sizes=[64,0]"], "network.hidden_sizes=[64, 0] is invalid"),
        (["network.activation=gelu"], "network.activation='gelu' is invalid: must be one of"),
        (["logger.backend=mlflow"], "logger.backend='mlflow' is invalid: must be one of"),
        (["logger.project=''"], "logger.project='' is invalid: must be a non-empty string"),
        (["logger.exp_name=''"], "logger.exp_name='' is invalid"),
        (["logger.mode=disabled"], "logger.mode='disabled' is invalid: must be one of"),
        (["logger.eval_iter=0"], "logger.eval_iter=0 is invalid"),
        (["logger.eval_episodes=0"], "logger.eval_episodes=0 is invalid"),
        (["checkpoint.interval=0"], "checkpoint.interval=0 is invalid"),
    ],
)
def test_validate_rejects(overrides: list[str], message: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)):
        validate_config(compose_cfg(*overrides))


def test_config_error_is_a_one_line_value_error() -> None:
    with pytest.raises(ValueError) as info:
        validate_config(compose_cfg("env.name=nope"))
    assert isinstance(info.value, ConfigError) and "\n" not in str(info.value)


@pytest.mark.parametrize(
    "overrides",
    [
        ["optim.max_grad_norm=1.0", "env.max_episode_steps=100"],
        ["device=cuda:1"],
        ["algo.mc_dtype=bfloat16"],
        ["algo.mc_dtype=auto"],
        ["algo=cdpp_b", "algo.mc_dtype=float32"],
        ["replay_buffer.n_steps=100"],  # one environment, frames_per_batch=100: one full window
        ["replay_buffer.n_steps=25", "collector.kind=multi_sync", "collector.num_workers=4"],
        ["replay_buffer.n_steps=100", "collector.kind=multi_async", "collector.num_workers=4"],
    ],
)
def test_validate_accepts_optional_values(overrides: list[str]) -> None:
    validate_config(compose_cfg(*overrides))


def test_validate_accepts_dataclasses() -> None:
    validate_config(Config(algo=DDPGConfig()))


def test_validate_rejects_missing_algo() -> None:
    with pytest.raises(ConfigError, match=r"^algo='\?\?\?' is invalid: a value is required$"):
        validate_config(Config())


def test_validate_rejects_wrong_python_types() -> None:
    with pytest.raises(ConfigError, match=r"algo.num_samples=2.5 is invalid"):
        validate_config(Config(algo=CDPPConfig(num_samples=2.5)))


def _sweep() -> dict:
    return yaml.safe_load((CONF / "sweep" / "eta.yaml").read_text())


def _grid(parameters: dict) -> list[list[str]]:
    """Every run of a W&B grid, as the Hydra overrides W&B passes (``key=value``)."""
    axes = [
        [f"{key}={value}" for value in spec["values"]]
        if "values" in spec
        else [f"{key}={spec['value']}"]
        for key, spec in parameters.items()
    ]
    return [list(run) for run in itertools.product(*axes)]


def test_the_sweep_runs_the_training_app_on_a_metric_it_logs() -> None:
    spec = _sweep()
    assert (ROOT / spec["program"]).is_file()
    assert spec["method"] == "grid" and spec["metric"]["goal"] in ("maximize", "minimize")
    # The metric is one a training run logs (the metrics.csv of a recorded CDPP run), and W&B
    # passes Hydra overrides without dashes.
    logged = pd.read_csv(ROOT / "tests/data/behaviour/cdpp/metrics.csv")["key"]
    assert spec["metric"]["name"] in set(logged)
    assert spec["command"] == ["${env}", "python", "${program}", "${args_no_hyphens}"]


def test_every_run_of_the_sweep_composes_with_its_values_and_validates() -> None:
    runs = _grid(_sweep()["parameters"])
    assert len(runs) > 1
    for run in runs:
        cfg = compose_cfg(*run)
        resolve_cdpp_temperatures(cfg)
        validate_config(cfg)
        for override in run:
            key, value = override.split("=", 1)
            if key == "logger":  # a config group: it sets the backend
                assert cfg.logger.backend == value
            else:
                assert OmegaConf.select(cfg, key) == yaml.safe_load(value), override


@pytest.mark.parametrize("page", ["README.md", "docs/APP.md"])
def test_the_docs_multirun_is_the_same_study_as_the_sweep(page) -> None:
    # The README's app commands and docs/APP.md's Sweeps section give the paper's eta study as a
    # Hydra multirun; APP.md gives it as this W&B sweep too.
    lines = [
        line.split("#", 1)[0]  # the shell comment after the command
        for line in (ROOT / page).read_text().splitlines()
        if line.startswith("python examples/cdpp.py -m algo.eta=")
    ]
    assert len(lines) == 1, lines
    multirun = dict(arg.split("=", 1) for arg in lines[0].split("-m", 1)[1].split())
    expected = {
        key: ",".join(str(v) for v in spec["values"]) if "values" in spec else str(spec["value"])
        for key, spec in _sweep()["parameters"].items()
        if key != "logger"  # the multirun logs to the default backend
    }
    assert multirun == expected


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"checkpoint": "no/such/last.pt"}, "checkpoint='no/such/last.pt' is invalid: must be the"),
        ({"episodes": 0}, "episodes=0 is invalid: must be an integer in [1, 1000]"),
        ({"seed": -1}, "seed=-1 is invalid: must be an integer in [0, 4294967295]"),
        ({"device": "gpu"}, "device='gpu' is invalid: must be 'cpu', 'cuda', 'cuda:N' or 'auto'"),
        ({"video": "yes"}, "video='yes' is invalid: must be true or false"),
        ({"video_path": ""}, "video_path='' is invalid: must be null or a non-empty string"),
    ],
)
def test_validate_evaluate_config_rejects(tmp_path, kwargs, message) -> None:
    from torchrl_cdpp.app.config import EvaluateConfig
    from torchrl_cdpp.app.validation import validate_evaluate_config

    checkpoint = tmp_path / "last.pt"
    checkpoint.write_bytes(b"")
    validate_evaluate_config(EvaluateConfig(checkpoint=str(checkpoint)))
    with pytest.raises(ConfigError, match=re.escape(message)):
        validate_evaluate_config(EvaluateConfig(**{"checkpoint": str(checkpoint), **kwargs}))


def test_a_subclass_that_changes_a_default_keeps_the_base_rule() -> None:
    # DDPGConfig writes `tau: float = 1e-3`; the range comes from AlgoConfig's setting().
    from torchrl_cdpp.app.algorithms import AlgoConfig

    assert "rule" not in DDPGConfig.__dataclass_fields__["tau"].metadata
    assert "rule" in AlgoConfig.__dataclass_fields__["tau"].metadata
    with pytest.raises(ConfigError, match=re.escape("algo.tau=2.0 is invalid: must be in (0, 1]")):
        validate_config(Config(algo=DDPGConfig(tau=2.0)))


def test_a_field_without_a_rule_is_a_programming_error(monkeypatch) -> None:
    @dataclasses.dataclass
    class Loose(DDPGConfig):
        extra: int = 3

    # The schema is looked up in the registry by algo.name.
    monkeypatch.setitem(ALGORITHMS, "ddpg", DDPG(config=Loose))
    with pytest.raises(TypeError, match="Loose.extra declares no Rule"):
        validate_config(Config(algo=Loose()))
