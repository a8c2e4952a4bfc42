"""Tests of the Hydra configuration: schemas, YAML composition and ``validate_config``."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import DictConfig, OmegaConf

from torchrl_cdpp.app.config import (
    CDPPConfig,
    Config,
    ConfigError,
    DDPGConfig,
    config_dir,
    register_configs,
    resolve_cdpp_temperatures,
    validate_config,
)

CONF = Path(__file__).resolve().parents[2] / "conf"


@pytest.fixture(scope="module", autouse=True)
def _schemas() -> None:
    register_configs()


def compose_cfg(*overrides: str, hydra_config: bool = False) -> DictConfig:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=hydra_config)


def test_config_dir_is_the_repository_conf() -> None:
    assert config_dir() == CONF


def test_defaults_resolve() -> None:
    cfg = compose_cfg()
    assert (cfg.env.name, cfg.optim.batch_size, cfg.env.reward_scale) == ("cheetah-run", 64, 1.0)
    assert (cfg.algo.name, cfg.algo.operator, cfg.logger.backend) == ("cdpp", "mellowmax", "csv")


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
    cfg = compose_cfg("env=cheetah-run", "algo.eta=0.2")
    resolve_cdpp_temperatures(cfg)
    assert (cfg.algo.eta, cfg.algo.beta) == (0.2, "auto")
    cfg = compose_cfg("env=cheetah-run", "algo=ddpg")
    resolve_cdpp_temperatures(cfg)
    assert OmegaConf.to_object(cfg.algo) == DDPGConfig()


def test_the_saved_config_records_the_resolved_temperatures(tmp_path) -> None:
    from torchrl_cdpp.app.launch import prepare_run

    cfg, run_dir = prepare_run(compose_cfg("env=cheetah-run"), tmp_path / "run", [])
    saved = OmegaConf.load(run_dir / "config.yaml")
    assert (saved.algo.eta, saved.algo.beta) == ("auto", "auto")


def test_defaults_are_valid() -> None:
    validate_config(compose_cfg())


def test_defaults_match_the_dataclasses() -> None:
    assert OmegaConf.to_object(compose_cfg()) == Config(algo=CDPPConfig())


def test_ddpg_option() -> None:
    cfg = compose_cfg("algo=ddpg")
    assert (cfg.algo.name, cfg.algo.actor_lr, cfg.algo.tau) == ("ddpg", 1e-4, 1e-3)
    assert OmegaConf.get_type(cfg.algo) is DDPGConfig and "eta" not in cfg.algo


def test_cdpp_b_option() -> None:
    cfg = compose_cfg("algo=cdpp_b", "env=HalfCheetah-v5")
    resolve_cdpp_temperatures(cfg)
    assert (cfg.algo.name, cfg.algo.operator, cfg.algo.eta) == ("cdpp_b", "boltzmann", 0.05)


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
        (["algo.eta=-1"], "algo.eta=-1 is invalid: must be a number > 0, 'auto' or null"),
        (["algo.eta=fast"], "algo.eta='fast' is invalid: must be a number > 0, 'auto' or null"),
        (["algo.eta=0"], "algo.eta=0 is invalid: must be a number > 0, 'auto' or null"),
        (
            ["algo.eta_target_entropy=1.0"],
            "algo.eta_target_entropy=1.0 is invalid: must be in the open interval (0, 1)",
        ),
        (
            ["algo.beta_target_entropy=0"],
            "algo.beta_target_entropy=0.0 is invalid: must be in the open interval (0, 1)",
        ),
        (["algo.beta=warm"], "algo.beta='warm' is invalid: must be a number >= 0, 'auto' or null"),
        (["env.reward_scale=0"], "env.reward_scale=0.0 is invalid: must be a number >= 1e-06"),
        (["env.reward_scale=-2"], "env.reward_scale=-2.0 is invalid: must be a number >= 1e-06"),
        (["env.reward_scale=1e-7"], "env.reward_scale=1e-07 is invalid: must be a number >= 1e-06"),
        (["checkpoint.buffer_dir=''"], "checkpoint.buffer_dir='' is invalid"),
        (["algo.num_samples=0"], "algo.num_samples=0 is invalid: must be an integer >= 1"),
        (["algo.noise_std=-0.1"], "algo.noise_std=-0.1 is invalid: must be >= 0"),
        (["algo.alpha=-1"], "algo.alpha=-1.0 is invalid: must be >= 0"),
        (["algo.operator=softmax"], "algo.operator='softmax' is invalid: must be one of"),
        (
            ["algo.mc_dtype=float16"],
            "algo.mc_dtype='float16' is invalid: must be one of 'float32', 'bfloat16', 'auto'",
        ),
        (["algo.mc_dtype=bf16"], "algo.mc_dtype='bf16' is invalid: must be one of"),
        (["algo.policy_num_samples=0"], "algo.policy_num_samples=0 is invalid"),
        (["algo.policy_noise_std=-1"], "algo.policy_noise_std=-1.0 is invalid: must be >= 0"),
        (["algo.beta=-2"], "algo.beta=-2 is invalid: must be a number >= 0, 'auto' or null"),
        (["algo.gamma=0"], "algo.gamma=0.0 is invalid: must be in (0, 1]"),
        (["algo.gamma=1.5"], "algo.gamma=1.5 is invalid: must be in (0, 1]"),
        (["algo.tau=0"], "algo.tau=0.0 is invalid: must be in (0, 1]"),
        (["algo.actor_lr=0"], "algo.actor_lr=0.0 is invalid: must be > 0"),
        (["algo.critic_lr=-1e-3"], "algo.critic_lr=-0.001 is invalid: must be > 0"),
        (["algo=ddpg", "algo.exploration_noise_std=-1"], "algo.exploration_noise_std=-1.0"),
        (["algo.name=ppo"], "algo.name='ppo' is invalid: must be one of"),
        (["seed=-1"], "seed=-1 is invalid"),
        (["device=gpu"], "device='gpu' is invalid: must be 'cpu', 'cuda', 'cuda:N' or 'auto'"),
        (["cudagraphs=true"], "cudagraphs=True is invalid: needs a CUDA device"),
        (["resume=''"], "resume='' is invalid: must be null or a non-empty string"),
        (["env.name=chetah-run"], "env.name='chetah-run' is invalid: unknown task"),
        (["env.backend=brax"], "env.backend='brax' is invalid: must be one of"),
        (["env.backend=gym"], "env.name='cheetah-run' is invalid: not a Gymnasium id"),
        (["env.frame_skip=0"], "env.frame_skip=0 is invalid: must be an integer >= 1"),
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
        (["optim.batch_size=0"], "optim.batch_size=0 is invalid"),
        (
            ["replay_buffer.size=32"],
            "optim.batch_size=64 is invalid: must be <= replay_buffer.size",
        ),
        (["optim.utd_ratio=0"], "optim.utd_ratio=0.0 is invalid: must be > 0"),
        (["optim.max_grad_norm=0"], "optim.max_grad_norm=0.0 is invalid: must be > 0"),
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


def test_sweep_spec_is_a_wandb_grid_over_eta_and_seed() -> None:
    spec = yaml.safe_load((CONF / "sweep" / "eta.yaml").read_text())
    assert (spec["program"], spec["method"]) == ("examples/cdpp.py", "grid")
    assert spec["metric"] == {"name": "eval/return", "goal": "maximize"}
    assert spec["parameters"]["algo.eta"]["values"] == [0.15, 0.05, 0.005, 0.0005]
    assert spec["parameters"]["seed"]["values"] == [0, 1, 2]
    assert spec["command"] == ["${env}", "python", "${program}", "${args_no_hyphens}"]


def test_sweep_overrides_compose_and_validate() -> None:
    spec = yaml.safe_load((CONF / "sweep" / "eta.yaml").read_text())
    for eta in spec["parameters"]["algo.eta"]["values"]:
        cfg = compose_cfg(
            f"algo.eta={eta}", "seed=2", f"logger={spec['parameters']['logger']['value']}"
        )
        validate_config(cfg)
        assert (cfg.algo.eta, cfg.logger.backend) == (eta, "wandb")
