"""The typed configuration of a training run and of ``examples/evaluate.py``: the schemas.

The dataclasses are Hydra structured-config schemas (:mod:`~torchrl_cdpp.app.hydra_store`
registers them), and the YAML files under ``conf/`` build on them, so Hydra itself rejects
unknown keys and wrongly typed values. Each field declares the values it allows beyond its type
(:func:`~torchrl_cdpp.app.settings.setting`, a :class:`~torchrl_cdpp.app.settings.Rule`) and
its one-line doc; :mod:`~torchrl_cdpp.app.validation` checks them and the rules that relate
several keys. The ``algo`` node's schema is its algorithm's, from the registry
(:mod:`torchrl_cdpp.app.algorithms`) by ``algo.name``; :func:`structured_config` puts a saved
config on these schemas.

Example:
    >>> from torchrl_cdpp.app.algorithms import DDPGConfig
    >>> Config(algo=DDPGConfig()).optim.batch_size
    64
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import DictConfig, OmegaConf

from torchrl_cdpp.app.algorithms import names, schemas
from torchrl_cdpp.app.devices import COMPILE_BACKENDS
from torchrl_cdpp.app.envs import BACKENDS
from torchrl_cdpp.app.networks import ACTIVATIONS
from torchrl_cdpp.app.settings import MISSING, ConfigError, Rule, setting

__all__ = [
    "ALGO_NAME_RULE",
    "COLLECTOR_KINDS",
    "MAX_FRAMES",
    "CheckpointConfig",
    "CollectorConfig",
    "Config",
    "EnvConfig",
    "EvaluateConfig",
    "LoggerConfig",
    "NetworkConfig",
    "OptimConfig",
    "ReplayBufferConfig",
    "structured_config",
]

COLLECTOR_KINDS = ("sync", "multi_sync", "multi_async", "ray")
LOGGER_BACKENDS = ("csv", "wandb", "tensorboard", "none")
WANDB_MODES = ("online", "offline")
_DEVICE = r"cpu|cuda|cuda:\d+|auto"
_DEVICE_RULE = "must be 'cpu', 'cuda', 'cuda:N' or 'auto'"
_MAX_SEED = 2**32 - 1  # NumPy and DM Control reject larger seeds


#: What ``algo.name`` allows: a registered algorithm (read when checked, so that one registered
#: later counts). The schemas declare the field; the registry, which imports them, says its values.
ALGO_NAME_RULE = Rule(choices=names)

#: The ceilings several keys share, each with the reason users read in the key's doc.
MAX_FRAMES = 10**10  # 1e10 environment steps: months of collection at a thousand frames a second
MAX_EPISODES = 1_000
_FRAMES_DOC = "at most 1e10 (months of collection at a thousand frames per second)"


@dataclass
class EnvConfig:
    """Which task to train on; the backend is inferred from the name by default."""

    name: str = setting(
        "cheetah-run",
        doc="the task: a DM Control 'domain-task' name or a Gymnasium id with its version "
        "suffix; it needs a continuous, bounded action space and state-vector observations",
    )
    backend: str = setting(
        "auto",
        choices=("auto", *BACKENDS),
        doc="the simulator library; auto infers it from env.name",
    )
    frame_skip: int = setting(
        1,
        ge=1,
        le=100,
        doc="simulator steps per agent action; at most 100, beyond which an agent acts a "
        "handful of times per episode",
    )
    max_episode_steps: int | None = setting(
        None,
        ge=1,
        le=MAX_FRAMES,
        doc="truncate episodes after this many agent steps (null: the task's own limit); "
        + _FRAMES_DOC,
    )
    reward_scale: float = setting(
        1.0,
        ge=1e-6,
        le=1e6,
        doc="multiplies the rewards the loss sees (returns are logged in the task's units); "
        "in [1e-6, 1e6]: TorchRL clamps smaller scales, and larger ones push float32 returns "
        "and critic values past the precision the updates need",
    )


@dataclass
class CollectorConfig:
    """Data collection; frame counts are environment steps seen by the agent."""

    total_frames: int = setting(
        1_000_000, ge=1, le=MAX_FRAMES, doc="environment steps of the whole run; " + _FRAMES_DOC
    )
    init_random_frames: int = setting(
        10_000,
        ge=0,
        le=MAX_FRAMES,
        doc="steps of uniformly random actions before the policy acts and learning starts; "
        "must leave frames to learn from (< collector.total_frames)",
    )
    frames_per_batch: int = setting(
        100,
        ge=1,
        le=10**6,
        doc="steps collected between two rounds of updates; at most 1e6, a batch is held in "
        "memory while its updates run",
    )
    env_per_collector: int = setting(
        1,
        ge=1,
        le=1024,
        doc="environments stepped together by each collector; at most 1024 simulators per process",
    )
    kind: str = setting(
        "sync",
        choices=COLLECTOR_KINDS,
        doc="sync (in-process), multi_sync / multi_async (collector processes) or ray",
    )
    num_workers: int = setting(
        2,
        ge=1,
        le=1024,
        doc="collector processes (multi kinds) or Ray actors (ray); at most 1024",
    )
    ray_address: str | None = setting(
        None,
        message="must be null (a local instance) or a Ray address",
        doc="with kind=ray, the cluster to join ('auto', 'ray://head:10001'); null starts a "
        "local instance",
    )


@dataclass
class ReplayBufferConfig:
    """The replay buffer, held in memory on the learner's device."""

    size: int = setting(
        1_000_000,
        ge=1,
        le=10**9,
        doc="transitions kept; at most 1e9, and the run is refused when size times the bytes "
        "of a transition exceeds the available memory",
    )
    n_steps: int = setting(
        1,
        ge=1,
        le=100,
        doc="n of the stored n-step transitions (TorchRL's MultiStep on each collected batch; "
        "every algorithm's target then discounts its bootstrap by gamma**n); 1: one-step "
        "transitions, no MultiStep; at most 100, where gamma**n at gamma=0.99 is 0.37 and the "
        "target is mostly a Monte Carlo return; at most the steps of one environment in a "
        "collected batch",
    )


@dataclass
class OptimConfig:
    """The gradient updates (Adam, one optimiser per parameter group)."""

    batch_size: int = setting(
        64,
        ge=1,
        le=2**20,
        doc="transitions per gradient update; at most 2**20, and the run is refused when the "
        "update's memory or cost (with the Monte Carlo sets) is beyond the budget",
    )
    utd_ratio: float = setting(
        1.0,
        gt=0,
        le=64,
        doc="gradient updates per collected frame; at most 64 (3 times REDQ's 20), beyond "
        "which one batch of updates runs for hours",
    )
    max_grad_norm: float | None = setting(
        None,
        gt=0,
        le=1e6,
        doc="clip each optimiser's gradient norm to this (null: no clipping); at most 1e6, "
        "above which clipping never acts",
    )


@dataclass
class NetworkConfig:
    """The actor's and critic's multilayer perceptrons."""

    hidden_sizes: list[int] = setting(
        factory=lambda: [256, 256],
        ge=1,
        le=65_536,
        doc="widths of the hidden layers, each at most 65536 (a 65536-wide square layer is "
        "17 GB with its Adam state); the run is refused when the networks do not fit in memory "
        "or an update costs too much",
    )
    activation: str = setting(
        "relu", choices=tuple(ACTIVATIONS), doc="the hidden layers' activation function"
    )


@dataclass
class LoggerConfig:
    """Where metrics go, and how often the policy is evaluated."""

    backend: str = setting(
        "csv",
        choices=LOGGER_BACKENDS,
        doc="metrics backend beside metrics.csv (which is always written)",
    )
    project: str = setting("torchrl-cdpp", doc="the W&B project")
    exp_name: str | None = setting(None, doc="the run's name for the logger (null: generated)")
    group: str | None = setting(None, doc="the W&B group of the run (null: none)")
    mode: str = setting("online", choices=WANDB_MODES, doc="W&B mode: online or offline")
    eval_iter: int = setting(
        5000, ge=1, le=MAX_FRAMES, doc="frames between evaluations; " + _FRAMES_DOC
    )
    eval_episodes: int = setting(
        5,
        ge=1,
        le=MAX_EPISODES,
        doc="episodes per evaluation; at most 1000, as training waits for them",
    )
    eval_max_steps: int = setting(
        10_000,
        ge=1,
        le=10**6,
        doc="agent steps at most per evaluation episode, so that a task without a time limit "
        "still ends its evaluation (the bundled tasks end within 1000 steps); at most 1e6",
    )
    video: bool = setting(False, doc="record an MP4 of one evaluation episode at the end")


@dataclass
class CheckpointConfig:
    """The run's checkpoints (checkpoints/last.pt), which resume= continues from."""

    interval: int = setting(
        50_000, ge=1, le=MAX_FRAMES, doc="frames between checkpoints; " + _FRAMES_DOC
    )
    save_buffer: bool = setting(
        False, doc="also dump the replay buffer, so that a resume does not refill it"
    )
    buffer_dir: str | None = setting(
        None,
        doc="where the buffer dump goes (null: <run dir>/checkpoints/buffer); a cache outside "
        "the run keeps large dumps out of a committed results tree",
    )


@dataclass
class Config:
    """The whole run. ``algo`` has no default in Hydra: the ``algo`` group chooses its schema.

    Example:
        >>> from torchrl_cdpp.app.algorithms import DDPGConfig
        >>> Config(algo=DDPGConfig()).algo.actor_lr
        0.0001
    """

    seed: int = setting(
        0,
        ge=0,
        le=_MAX_SEED,
        doc="the run's seed; at most 2**32 - 1, which NumPy and DM Control accept",
    )
    device: str = setting(
        "cpu",
        pattern=_DEVICE,
        message=_DEVICE_RULE,
        doc="the learner's device: cpu, cuda, cuda:N or auto (CUDA when available)",
    )
    resume: str | None = setting(None, doc="a run directory to continue from (null: a new run)")
    compile: bool = setting(
        False,
        doc=(
            "torch.compile each update step's loss terms and, with collector.kind=sync, the "
            "exploration policy"
        ),
    )
    compile_backend: str = setting(
        COMPILE_BACKENDS[0],
        choices=COMPILE_BACKENDS,
        doc=(
            "with compile, torch.compile's backend: inductor generates fused code; aot_eager "
            "(Dynamo and AOTAutograd) and eager (Dynamo only) run the traced graphs as they are: "
            "no code generation to wait for, and a tracing problem told from a code-generation one"
        ),
    )
    cudagraphs: bool = setting(
        False, doc="with compile, capture the updates as CUDA graphs; needs a CUDA device"
    )
    env: EnvConfig = field(default_factory=EnvConfig)
    # The algorithm and its hyperparameters, chosen by the algo= group. Typed Any so that the
    # group option (an algorithm's schema) sets the node's type; its schema is the registry's
    # for its name, which the validation reads by algo.name.
    algo: Any = field(default=MISSING, metadata={"schemas": schemas, "name_rule": ALGO_NAME_RULE})
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    replay_buffer: ReplayBufferConfig = field(default_factory=ReplayBufferConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)


@dataclass
class EvaluateConfig:
    """``examples/evaluate.py``: score a checkpoint, optionally write an MP4 of one episode."""

    checkpoint: str = setting(MISSING, doc="path of a run's checkpoints/last.pt (it must exist)")
    episodes: int = setting(5, ge=1, le=MAX_EPISODES, doc="episodes to score; at most 1000")
    seed: int = setting(
        12345,
        ge=0,
        le=_MAX_SEED,
        doc="evaluation seed, distinct from training seeds; at most 2**32 - 1",
    )
    device: str = setting(
        "cpu",
        pattern=_DEVICE,
        message=_DEVICE_RULE,
        doc="the policy's device: cpu, cuda, cuda:N or auto",
    )
    video: bool = setting(False, doc="also write an MP4 of one episode")
    video_path: str | None = setting(
        None, doc="where the MP4 goes (null: <run dir>/videos/evaluate.mp4)"
    )


def structured_config(saved: DictConfig | dict) -> DictConfig:
    """A run's config (a mapping: a saved ``config.yaml``, a checkpoint's) on its schemas.

    :class:`Config`, with the ``algo`` node on the schema its ``algo.name`` registers; a key the
    mapping leaves out has the schema's default. Its values are not checked here
    (:func:`~torchrl_cdpp.app.validation.validate_config` does).

    Example:
        >>> structured_config({"algo": {"name": "td3"}}).algo.policy_delay
        2

    Raises:
        ConfigError: its ``algo.name`` is not a registered algorithm.
    """
    saved = OmegaConf.create(saved) if isinstance(saved, dict) else saved
    name = OmegaConf.select(saved, "algo.name")
    known = schemas()  # the algorithm registry's, by algo.name
    if name not in known:
        raise ConfigError(
            f"algo.name={name!r} is invalid in the run's config.yaml: must be one of {sorted(known)}"
        )
    return OmegaConf.merge(OmegaConf.structured(Config(algo=known[name]())), saved)
