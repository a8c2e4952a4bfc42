"""Typed configuration of a training run, and its validation.

The dataclasses are Hydra structured-config schemas: :func:`register_configs` stores them in
Hydra's ConfigStore (the only place Hydra is imported), and the YAML files under ``conf/``
build on them, so Hydra itself rejects unknown keys and wrongly typed values. Hydra cannot
check ranges, so :func:`validate_config` checks every value and raises :class:`ConfigError`
with a one-line ``key=value is invalid: what is allowed`` message.

Example:
    >>> cfg = Config(algo=CDPPConfig(eta=-1.0))
    >>> validate_config(cfg)
    Traceback (most recent call last):
    ...
    torchrl_cdpp.app.config.ConfigError: algo.eta=-1.0 is invalid: must be a number > 0, 'auto' or null
"""

from __future__ import annotations

import importlib.util
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

from torchrl_cdpp.temperature import (
    AUTO,
    BETA_TARGET_ENTROPY,
    ETA_TARGET_ENTROPY,
    PAPER_BETA,
    PAPER_ETA,
)

__all__ = [
    "ALGO_SCHEMAS",
    "AlgoConfig",
    "CDPPConfig",
    "CheckpointConfig",
    "CollectorConfig",
    "Config",
    "ConfigError",
    "DDPGConfig",
    "SACConfig",
    "TD3Config",
    "EnvConfig",
    "EvaluateConfig",
    "LoggerConfig",
    "NetworkConfig",
    "OptimConfig",
    "ReplayBufferConfig",
    "config_dir",
    "register_configs",
    "resolve_cdpp_temperatures",
    "validate_config",
    "validate_evaluate_config",
]

# OmegaConf's marker for a mandatory value; spelled out to keep this module free of imports.
MISSING: Any = "???"

ENV_BACKENDS = ("auto", "dm_control", "gym")
CDPP_NAMES = ("cdpp", "cdpp_b")
OPERATORS = ("mellowmax", "boltzmann")
MC_DTYPES = ("float32", "bfloat16", "auto")  # algo.mc_dtype; auto: torchrl_cdpp.app.devices
COLLECTOR_KINDS = ("sync", "multi_sync", "multi_async", "ray")
ACTIVATIONS = ("relu", "tanh", "elu")
LOGGER_BACKENDS = ("csv", "wandb", "tensorboard", "none")
WANDB_MODES = ("online", "offline")
_DEVICE = re.compile(r"cpu|cuda|cuda:\d+|auto")
_MAX_SEED = 2**32 - 1  # NumPy and DM Control reject larger seeds
MIN_REWARD_SCALE = 1e-6


@dataclass
class EnvConfig:
    """Which task to train on; the backend is inferred from the name by default."""

    name: str = "cheetah-run"
    backend: str = "auto"
    frame_skip: int = 1
    max_episode_steps: int | None = None
    # Multiplies the rewards the loss sees (a replay-buffer transform, every algorithm); returns
    # are logged in the task's own units and value diagnostics divided by it.
    reward_scale: float = 1.0


@dataclass
class AlgoConfig:
    """Settings shared by every algorithm; subclasses fill in the defaults."""

    name: str = MISSING
    gamma: float = 0.99
    tau: float = MISSING
    actor_lr: float = MISSING
    critic_lr: float = MISSING


@dataclass
class CDPPConfig(AlgoConfig):
    """CDPP and CDPP-B (Boltzmann operator), defaults from the paper's Tables II and III."""

    name: str = "cdpp"
    tau: float = 5e-3
    actor_lr: float = 5e-5
    critic_lr: float = 5e-4
    # A number, "auto", or null: "auto" on DM Control tasks, the paper's 0.05 on Gymnasium ones
    # (resolve_cdpp_temperatures; typed Any: OmegaConf has no float-or-string type).
    eta: Any = None
    eta_target_entropy: float = ETA_TARGET_ENTROPY  # the target of eta=auto
    num_samples: int = 30  # Monte Carlo samples for the critic target
    noise_std: float = 0.1  # sampling noise of the critic-target actions
    alpha: float = 1.0  # KL term coefficient
    operator: str = "mellowmax"
    # Dtype of the target critic's hidden-to-hidden matmuls on the Monte Carlo sets (CDPPLoss's
    # mc_dtype): float32, bfloat16, or auto (bfloat16 where the device has bfloat16 matrix
    # units). float32 until learning-equivalence runs show bfloat16 learns the same.
    mc_dtype: str = "float32"
    policy_num_samples: int = 50
    policy_noise_std: float = 0.1
    beta: Any = None  # the Boltzmann policy's: a number, "auto", or null (as eta; paper: 1)
    beta_target_entropy: float = BETA_TARGET_ENTROPY  # the target of beta=auto
    policy_use_target: bool = True  # explore with the target networks, as in the paper


@dataclass
class DDPGConfig(AlgoConfig):
    """DDPG baseline."""

    name: str = "ddpg"
    tau: float = 1e-3
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    exploration_noise_std: float = 0.1


@dataclass
class TD3Config(AlgoConfig):
    """TD3 baseline (TorchRL TD3Loss) with its usual settings."""

    name: str = "td3"
    tau: float = 5e-3
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    exploration_noise_std: float = 0.1
    policy_noise: float = 0.2  # target policy smoothing noise
    noise_clip: float = 0.5
    policy_delay: int = 2  # critic updates per actor (and target) update


@dataclass
class SACConfig(AlgoConfig):
    """SAC baseline (TorchRL SACLoss) with automatic entropy tuning."""

    name: str = "sac"
    tau: float = 5e-3
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    alpha_init: float = 1.0


@dataclass
class CollectorConfig:
    """Data collection; frame counts are environment steps seen by the agent."""

    total_frames: int = 1_000_000
    init_random_frames: int = 10_000
    frames_per_batch: int = 100
    env_per_collector: int = 1
    kind: str = "sync"  # sync | multi_sync | multi_async | ray (torchrl_cdpp.app.collectors)
    num_workers: int = 2  # collector processes (multi kinds) or Ray actors (ray)
    # kind=ray: the cluster to join ("auto", "ray://head:10001"); null starts a local instance.
    ray_address: str | None = None


@dataclass
class ReplayBufferConfig:
    size: int = 1_000_000


@dataclass
class OptimConfig:
    batch_size: int = 64
    utd_ratio: float = 1.0  # gradient updates per collected frame
    max_grad_norm: float | None = None


@dataclass
class NetworkConfig:
    hidden_sizes: list[int] = field(default_factory=lambda: [256, 256])
    activation: str = "relu"


@dataclass
class LoggerConfig:
    backend: str = "csv"
    project: str = "torchrl-cdpp"
    exp_name: str | None = None
    group: str | None = None
    mode: str = "online"  # W&B mode
    eval_iter: int = 5000  # frames between evaluations
    eval_episodes: int = 5
    video: bool = False


@dataclass
class CheckpointConfig:
    interval: int = 50_000  # frames
    save_buffer: bool = False
    # Where the buffer dump goes (null: <run dir>/checkpoints/buffer); a cache outside the run
    # keeps large dumps out of a committed results tree.
    buffer_dir: str | None = None


@dataclass
class Config:
    """The whole run. ``algo`` has no default in Hydra: the ``algo`` group chooses its schema.

    Example:
        >>> Config(algo=DDPGConfig()).algo.actor_lr
        0.0001
    """

    seed: int = 0
    device: str = "cpu"
    resume: str | None = None  # a run directory to continue from
    compile: bool = False
    cudagraphs: bool = False
    env: EnvConfig = field(default_factory=EnvConfig)
    # Typed Any so that the group option (CDPPConfig or DDPGConfig) sets the node's type.
    algo: Any = MISSING
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    replay_buffer: ReplayBufferConfig = field(default_factory=ReplayBufferConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)


@dataclass
class EvaluateConfig:
    """``examples/evaluate.py``: score a checkpoint, optionally write an MP4 of one episode."""

    checkpoint: str = MISSING  # path to a checkpoints/last.pt
    episodes: int = 5
    seed: int = 12345  # evaluation seed, distinct from training seeds
    device: str = "cpu"
    video: bool = False
    video_path: str | None = None  # defaults to <run dir>/videos/evaluate.mp4


def validate_evaluate_config(cfg: Any) -> None:
    """Range checks of :class:`EvaluateConfig` (same one-line :class:`ConfigError` format)."""
    episodes = _get(cfg, "", "episodes")
    if not _is_int(episodes) or episodes < 1:
        _fail("episodes", episodes, "must be an integer >= 1")
    checkpoint = _get(cfg, "", "checkpoint")
    if not Path(str(checkpoint)).expanduser().is_file():
        _fail(
            "checkpoint",
            checkpoint,
            "must be the path of an existing checkpoint file (e.g. <run dir>/checkpoints/last.pt)",
        )


#: The algorithm schemas by ``algo.name`` (CDPP-B is the CDPP schema with another operator).
ALGO_SCHEMAS: dict[str, type] = {
    "cdpp": CDPPConfig,
    "cdpp_b": CDPPConfig,
    "ddpg": DDPGConfig,
    "td3": TD3Config,
    "sac": SACConfig,
}


def config_dir() -> Path:
    """The ``conf/`` folder of a source checkout (for ``initialize_config_dir``).

    Example:
        >>> (config_dir() / "config.yaml").is_file()
        True
    """
    return Path(__file__).resolve().parents[2] / "conf"


def register_configs() -> None:
    """Store the schemas in Hydra's ConfigStore; call before ``hydra.main`` or ``compose``.

    ``base_config`` is the primary schema (named first in ``conf/config.yaml``), and each
    group has a ``*_schema`` entry that its YAML options list in their own defaults.
    Calling it again is harmless.

    Example:
        >>> register_configs()
    """
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    store.store(name="base_config", node=Config)
    store.store(group="env", name="env_schema", node=EnvConfig)
    store.store(group="algo", name="cdpp_schema", node=CDPPConfig)
    store.store(group="algo", name="ddpg_schema", node=DDPGConfig)
    store.store(group="algo", name="td3_schema", node=TD3Config)
    store.store(group="algo", name="sac_schema", node=SACConfig)
    store.store(group="logger", name="logger_schema", node=LoggerConfig)
    store.store(name="evaluate_config", node=EvaluateConfig)


class ConfigError(ValueError):
    """A config value out of its allowed range; the message names key, value and rule."""


def _fail(key: str, value: Any, allowed: str) -> NoReturn:
    raise ConfigError(f"{key}={value!r} is invalid: {allowed}")


def _get(node: Any, path: str, name: str) -> Any:
    """Read ``node.name``; a missing mandatory value (``???``) becomes a ConfigError."""
    key = f"{path}.{name}" if path else name
    try:
        value = getattr(node, name)
    except AttributeError:
        _fail(key, MISSING, "the key is missing")
    except Exception:  # OmegaConf's MissingMandatoryValue, without importing OmegaConf
        _fail(key, MISSING, "a value is required")
    if value == MISSING:
        _fail(key, value, "a value is required")
    return value


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _int(key: str, value: Any, minimum: int) -> None:
    if not _is_int(value) or value < minimum:
        _fail(key, value, f"must be an integer >= {minimum}")


def _positive(key: str, value: Any) -> None:
    if not _is_number(value) or not value > 0:
        _fail(key, value, "must be > 0")


def _non_negative(key: str, value: Any) -> None:
    if not _is_number(value) or not value >= 0:
        _fail(key, value, "must be >= 0")


def _temperature(key: str, value: Any, *, allow_zero: bool) -> None:
    if value is None or value == AUTO:  # null: resolve_cdpp_temperatures fills it
        return
    if not _is_number(value) or not (value >= 0 if allow_zero else value > 0):
        _fail(key, value, f"must be a number {'>= 0' if allow_zero else '> 0'}, '{AUTO}' or null")


def _open_unit_interval(key: str, value: Any) -> None:
    if not _is_number(value) or not 0 < value < 1:
        _fail(key, value, "must be in the open interval (0, 1)")


def _unit_interval(key: str, value: Any) -> None:
    if not _is_number(value) or not 0 < value <= 1:
        _fail(key, value, "must be in (0, 1]")


def _choice(key: str, value: Any, choices: Iterable[str]) -> None:
    choices = tuple(choices)
    if value not in choices:
        _fail(key, value, "must be one of " + ", ".join(repr(c) for c in choices))


def _bool(key: str, value: Any) -> None:
    if not isinstance(value, bool):
        _fail(key, value, "must be true or false")


def _optional_name(key: str, value: Any) -> None:
    if value is not None and (not isinstance(value, str) or not value.strip()):
        _fail(key, value, "must be null or a non-empty string")


def _check_top_level(cfg: Any) -> None:
    seed = _get(cfg, "", "seed")
    if not _is_int(seed) or not 0 <= seed <= _MAX_SEED:
        _fail("seed", seed, f"must be an integer in [0, {_MAX_SEED}]")
    device = _get(cfg, "", "device")
    if not isinstance(device, str) or not _DEVICE.fullmatch(device):
        _fail("device", device, "must be 'cpu', 'cuda', 'cuda:N' or 'auto'")
    _optional_name("resume", _get(cfg, "", "resume"))
    _bool("compile", _get(cfg, "", "compile"))
    cudagraphs = _get(cfg, "", "cudagraphs")
    _bool("cudagraphs", cudagraphs)
    if cudagraphs and device == "cpu":
        _fail("cudagraphs", cudagraphs, "needs a CUDA device (device='cuda', 'cuda:N' or 'auto')")


def _check_env(env: Any) -> None:
    from torchrl_cdpp.app.envs import check_env_name

    backend = _get(env, "env", "backend")
    _choice("env.backend", backend, ENV_BACKENDS)
    name = _get(env, "env", "name")
    try:
        check_env_name(name, backend)  # looks the name up in registries; builds nothing
    except ValueError as err:
        raise ConfigError(str(err)) from None
    _int("env.frame_skip", _get(env, "env", "frame_skip"), 1)
    scale = _get(env, "env", "reward_scale")
    if not _is_number(scale) or not scale >= MIN_REWARD_SCALE:
        # TorchRL's RewardScaling clamps smaller scales to this floor.
        _fail("env.reward_scale", scale, f"must be a number >= {MIN_REWARD_SCALE}")
    max_steps = _get(env, "env", "max_episode_steps")
    if max_steps is not None:
        _int("env.max_episode_steps", max_steps, 1)


def _check_algo(algo: Any) -> None:
    name = _get(algo, "algo", "name")
    _choice("algo.name", name, (*CDPP_NAMES, "ddpg", "td3", "sac"))
    _unit_interval("algo.gamma", _get(algo, "algo", "gamma"))
    _unit_interval("algo.tau", _get(algo, "algo", "tau"))
    _positive("algo.actor_lr", _get(algo, "algo", "actor_lr"))
    _positive("algo.critic_lr", _get(algo, "algo", "critic_lr"))
    if name in ("ddpg", "td3"):
        _non_negative("algo.exploration_noise_std", _get(algo, "algo", "exploration_noise_std"))
    if name == "td3":
        _non_negative("algo.policy_noise", _get(algo, "algo", "policy_noise"))
        _non_negative("algo.noise_clip", _get(algo, "algo", "noise_clip"))
        _int("algo.policy_delay", _get(algo, "algo", "policy_delay"), 1)
    if name == "sac":
        _positive("algo.alpha_lr", _get(algo, "algo", "alpha_lr"))
        _positive("algo.alpha_init", _get(algo, "algo", "alpha_init"))
    if name not in CDPP_NAMES:
        return
    _temperature("algo.eta", _get(algo, "algo", "eta"), allow_zero=False)
    _open_unit_interval("algo.eta_target_entropy", _get(algo, "algo", "eta_target_entropy"))
    _int("algo.num_samples", _get(algo, "algo", "num_samples"), 1)
    _non_negative("algo.noise_std", _get(algo, "algo", "noise_std"))
    _non_negative("algo.alpha", _get(algo, "algo", "alpha"))
    _choice("algo.operator", _get(algo, "algo", "operator"), OPERATORS)
    _choice("algo.mc_dtype", _get(algo, "algo", "mc_dtype"), MC_DTYPES)
    _int("algo.policy_num_samples", _get(algo, "algo", "policy_num_samples"), 1)
    _non_negative("algo.policy_noise_std", _get(algo, "algo", "policy_noise_std"))
    _temperature("algo.beta", _get(algo, "algo", "beta"), allow_zero=True)
    _open_unit_interval("algo.beta_target_entropy", _get(algo, "algo", "beta_target_entropy"))
    _bool("algo.policy_use_target", _get(algo, "algo", "policy_use_target"))


def _check_collector(collector: Any) -> None:
    total = _get(collector, "collector", "total_frames")
    _int("collector.total_frames", total, 1)
    _int("collector.init_random_frames", _get(collector, "collector", "init_random_frames"), 0)
    per_batch = _get(collector, "collector", "frames_per_batch")
    _int("collector.frames_per_batch", per_batch, 1)
    if per_batch > total:
        _fail("collector.frames_per_batch", per_batch, f"must be <= collector.total_frames={total}")
    num_envs = _get(collector, "collector", "env_per_collector")
    _int("collector.env_per_collector", num_envs, 1)
    # Each batch holds the same number of steps from every env.
    if per_batch % num_envs:
        _fail(
            "collector.frames_per_batch",
            per_batch,
            f"must be a multiple of collector.env_per_collector={num_envs}",
        )
    kind = _get(collector, "collector", "kind")
    _choice("collector.kind", kind, COLLECTOR_KINDS)
    workers = _get(collector, "collector", "num_workers")
    _int("collector.num_workers", workers, 1)
    address = _get(collector, "collector", "ray_address")
    if address is not None and (not isinstance(address, str) or not address.strip()):
        _fail("collector.ray_address", address, "must be null (a local instance) or a Ray address")
    # Checked here, before any environment or network is built.
    if kind == "ray" and importlib.util.find_spec("ray") is None:
        _fail("collector.kind", kind, "needs Ray: pip install -e '.[ray]'")
    if kind != "sync" and per_batch % (workers * num_envs):
        _fail(
            "collector.frames_per_batch",
            per_batch,
            f"must be a multiple of collector.num_workers * collector.env_per_collector="
            f"{workers * num_envs} with collector.kind={kind}",
        )


def _check_optim(optim: Any, buffer_size: int) -> None:
    batch_size = _get(optim, "optim", "batch_size")
    _int("optim.batch_size", batch_size, 1)
    if batch_size > buffer_size:
        _fail("optim.batch_size", batch_size, f"must be <= replay_buffer.size={buffer_size}")
    _positive("optim.utd_ratio", _get(optim, "optim", "utd_ratio"))
    max_grad_norm = _get(optim, "optim", "max_grad_norm")
    if max_grad_norm is not None:
        _positive("optim.max_grad_norm", max_grad_norm)


def _check_network(network: Any) -> None:
    sizes = _get(network, "network", "hidden_sizes")
    if isinstance(sizes, str) or not isinstance(sizes, Iterable):
        _fail("network.hidden_sizes", sizes, "must be a non-empty list of integers >= 1")
    sizes = list(sizes)
    if not sizes or not all(_is_int(size) and size >= 1 for size in sizes):
        _fail("network.hidden_sizes", sizes, "must be a non-empty list of integers >= 1")
    _choice("network.activation", _get(network, "network", "activation"), ACTIVATIONS)


def _check_logger(logger: Any) -> None:
    _choice("logger.backend", _get(logger, "logger", "backend"), LOGGER_BACKENDS)
    project = _get(logger, "logger", "project")
    if not isinstance(project, str) or not project.strip():
        _fail("logger.project", project, "must be a non-empty string")
    _optional_name("logger.exp_name", _get(logger, "logger", "exp_name"))
    _optional_name("logger.group", _get(logger, "logger", "group"))
    _choice("logger.mode", _get(logger, "logger", "mode"), WANDB_MODES)
    _int("logger.eval_iter", _get(logger, "logger", "eval_iter"), 1)
    _int("logger.eval_episodes", _get(logger, "logger", "eval_episodes"), 1)
    _bool("logger.video", _get(logger, "logger", "video"))


def _check_checkpoint(checkpoint: Any) -> None:
    _int("checkpoint.interval", _get(checkpoint, "checkpoint", "interval"), 1)
    _bool("checkpoint.save_buffer", _get(checkpoint, "checkpoint", "save_buffer"))
    _optional_name("checkpoint.buffer_dir", _get(checkpoint, "checkpoint", "buffer_dir"))


def resolve_cdpp_temperatures(cfg: Any) -> None:
    """Fills a CDPP config's ``algo.eta`` / ``algo.beta`` left at null, in place.

    Null means: ``"auto"`` on DM Control tasks, whose rewards (at most 1 per step) leave the
    paper's fixed values inert (docs/MECHANISMS.md), and the paper's values (0.05, 1) on
    Gymnasium tasks. The task's backend decides, not the env preset's name. Explicit values,
    and other algorithms, are left as they are.

    Example:
        >>> cfg = Config(algo=CDPPConfig())
        >>> resolve_cdpp_temperatures(cfg)
        >>> cfg.algo.eta, cfg.algo.beta
        ('auto', 'auto')
        >>> cfg = Config(env=EnvConfig(name="HalfCheetah-v5"), algo=CDPPConfig(beta=0.5))
        >>> resolve_cdpp_temperatures(cfg)
        >>> cfg.algo.eta, cfg.algo.beta
        (0.05, 0.5)
    """
    algo = cfg.algo
    if getattr(algo, "name", None) not in CDPP_NAMES:
        return
    if algo.eta is not None and algo.beta is not None:
        return
    from torchrl_cdpp.app.envs import check_env_name

    dm_control = check_env_name(cfg.env.name, cfg.env.backend) == "dm_control"
    if algo.eta is None:
        algo.eta = AUTO if dm_control else PAPER_ETA
    if algo.beta is None:
        algo.beta = AUTO if dm_control else PAPER_BETA


def validate_config(cfg: Any) -> None:
    """Check every value of a :class:`Config` (or the DictConfig Hydra composed from it).

    Raises :class:`ConfigError` on the first invalid value. The env name is looked up in
    the DM Control and Gymnasium registries, but no environment is built. That lookup
    imports DM Control, which fixes its OpenGL backend: call
    :func:`torchrl_cdpp.app.render.configure_gl_backend` first when videos are wanted.

    Example:
        >>> validate_config(Config(algo=CDPPConfig()))
        >>> validate_config(Config(algo=DDPGConfig(tau=0.0)))
        Traceback (most recent call last):
        ...
        torchrl_cdpp.app.config.ConfigError: algo.tau=0.0 is invalid: must be in (0, 1]
    """
    _check_top_level(cfg)
    _check_env(_get(cfg, "", "env"))
    _check_algo(_get(cfg, "", "algo"))
    collector = _get(cfg, "", "collector")
    _check_collector(collector)
    device = _get(cfg, "", "device")
    if _get(collector, "collector", "kind") == "ray" and device.startswith("cuda"):
        # The policy travels pickled to CPU-only Ray actors; a CUDA learner is not wired up yet.
        _fail("device", device, "must be 'cpu' or 'auto' with collector.kind=ray")
    buffer_size = _get(_get(cfg, "", "replay_buffer"), "replay_buffer", "size")
    _int("replay_buffer.size", buffer_size, 1)
    _check_optim(_get(cfg, "", "optim"), buffer_size)
    _check_network(_get(cfg, "", "network"))
    _check_logger(_get(cfg, "", "logger"))
    _check_checkpoint(_get(cfg, "", "checkpoint"))
