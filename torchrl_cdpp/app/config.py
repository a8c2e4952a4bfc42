"""Typed configuration of a training run, and its validation.

The dataclasses are Hydra structured-config schemas: :func:`register_configs` stores them in
Hydra's ConfigStore (the only place Hydra is imported), and the YAML files under ``conf/``
build on them, so Hydra itself rejects unknown keys and wrongly typed values. Hydra cannot
check ranges: each field declares its own (:func:`setting`, a :class:`Rule` on the field, its
type from the annotation), one generic walk over the dataclasses checks them, and the rules
that relate several keys are the functions of :data:`CROSS_FIELD_RULES`. :func:`validate_config`
runs both and raises :class:`ConfigError` with a one-line ``key=value is invalid: what is
allowed`` message.

What a field is made of (:func:`setting`, :class:`Rule`, :class:`ConfigError`, ``MISSING``)
lives in :mod:`torchrl_cdpp.app.settings`, below this module and the algorithms, and is
re-exported here. The algorithms' schemas (``algo``) live with the algorithms, in
:mod:`torchrl_cdpp.app.algorithms`, whose registry this module imports: the allowed ``algo.name``
values and each one's schema come from it.

Example:
    >>> from torchrl_cdpp.app.algorithms import CDPPConfig
    >>> cfg = Config(algo=CDPPConfig(eta=-1.0))
    >>> validate_config(cfg)
    Traceback (most recent call last):
    ...
    torchrl_cdpp.app.settings.ConfigError: algo.eta=-1.0 is invalid: must be a number in (0, 1e4], 'auto' or null
"""

from __future__ import annotations

import dataclasses
import importlib.util
import typing
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_cdpp.app.algorithms import (
    AlgoConfig,
    CDPPConfig,
    DDPGConfig,
    SACConfig,
    TD3Config,
    names,
    schemas,
    store_schemas,
)
from torchrl_cdpp.app.devices import COMPILE_BACKENDS
from torchrl_cdpp.app.envs import check_env_name
from torchrl_cdpp.app.schedule import updates_in_run
from torchrl_cdpp.app.settings import (
    MISSING,
    ConfigError,
    Rule,
    doc_of,
    is_list,
    rule_of,
    setting,
    type_of,
)
from torchrl_cdpp.app.settings import fail as _fail

__all__ = [
    "CROSS_FIELD_RULES",
    "CheckpointConfig",
    "CollectorConfig",
    "Config",
    "ConfigError",
    "EnvConfig",
    "EvaluateConfig",
    "LoggerConfig",
    "NetworkConfig",
    "OptimConfig",
    "ReplayBufferConfig",
    "Rule",
    "config_dir",
    "doc_of",
    "register_configs",
    "setting",
    "ALGO_NAME_RULE",
    "check_algo_choice",
    "check_override_values",
    "config_with_current_defaults",
    "validate_config",
    "validate_evaluate_config",
]

ENV_BACKENDS = ("auto", "dm_control", "gym")
COLLECTOR_KINDS = ("sync", "multi_sync", "multi_async", "ray")
ACTIVATIONS = ("relu", "tanh", "elu")
LOGGER_BACKENDS = ("csv", "wandb", "tensorboard", "none")
WANDB_MODES = ("online", "offline")
_DEVICE = r"cpu|cuda|cuda:\d+|auto"
_DEVICE_RULE = "must be 'cpu', 'cuda', 'cuda:N' or 'auto'"
_MAX_SEED = 2**32 - 1  # NumPy and DM Control reject larger seeds
MIN_REWARD_SCALE = 1e-6


#: The ceilings the schemas share, each with the reason users read in the key's doc.
MAX_FRAMES = 10**10  # 1e10 environment steps: months of collection at a thousand frames a second
MAX_REWARD_SCALE = 1e6
MAX_HIDDEN = 65_536
MAX_BATCH = 2**20
MAX_UTD = 64
MAX_FRAME_SKIP = 100
MAX_EPISODES = 1_000
MAX_GRAD_NORM = 1e6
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
        "auto", choices=ENV_BACKENDS, doc="the simulator library; auto infers it from env.name"
    )
    frame_skip: int = setting(
        1,
        ge=1,
        le=MAX_FRAME_SKIP,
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
        ge=MIN_REWARD_SCALE,
        le=MAX_REWARD_SCALE,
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


@dataclass
class OptimConfig:
    """The gradient updates (Adam, one optimiser per parameter group)."""

    batch_size: int = setting(
        64,
        ge=1,
        le=MAX_BATCH,
        doc="transitions per gradient update; at most 2**20, and the run is refused when the "
        "update's memory or cost (with the Monte Carlo sets) is beyond the budget",
    )
    utd_ratio: float = setting(
        1.0,
        gt=0,
        le=MAX_UTD,
        doc="gradient updates per collected frame; at most 64 (3 times REDQ's 20), beyond "
        "which one batch of updates runs for hours",
    )
    max_grad_norm: float | None = setting(
        None,
        gt=0,
        le=MAX_GRAD_NORM,
        doc="clip each optimiser's gradient norm to this (null: no clipping); at most 1e6, "
        "above which clipping never acts",
    )


@dataclass
class NetworkConfig:
    """The actor's and critic's multilayer perceptrons."""

    hidden_sizes: list[int] = setting(
        factory=lambda: [256, 256],
        ge=1,
        le=MAX_HIDDEN,
        doc="widths of the hidden layers, each at most 65536 (a 65536-wide square layer is "
        "17 GB with its Adam state); the run is refused when the networks do not fit in memory "
        "or an update costs too much",
    )
    activation: str = setting(
        "relu", choices=ACTIVATIONS, doc="the hidden layers' activation function"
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
    env: EnvConfig = field(default_factory=EnvConfig, metadata={"doc": "the task"})
    # Typed Any so that the group option (CDPPConfig or DDPGConfig) sets the node's type; the
    # validation reads the node's schema from the algorithm registry by algo.name.
    algo: Any = field(
        default=MISSING,
        metadata={
            "schema": lambda algo, path: _algo_schema(algo, path),  # defined further down
            "doc": "the algorithm and its hyperparameters, chosen by the algo= group",
        },
    )
    collector: CollectorConfig = field(
        default_factory=CollectorConfig, metadata={"doc": "data collection"}
    )
    replay_buffer: ReplayBufferConfig = field(
        default_factory=ReplayBufferConfig, metadata={"doc": "the replay buffer"}
    )
    optim: OptimConfig = field(default_factory=OptimConfig, metadata={"doc": "the updates"})
    network: NetworkConfig = field(
        default_factory=NetworkConfig, metadata={"doc": "the networks' shape"}
    )
    logger: LoggerConfig = field(
        default_factory=LoggerConfig, metadata={"doc": "metrics and evaluation"}
    )
    checkpoint: CheckpointConfig = field(
        default_factory=CheckpointConfig, metadata={"doc": "checkpoints"}
    )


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
    group has a ``*_schema`` entry that its YAML options list in their own defaults (for
    ``algo``, each registered algorithm's :attr:`~torchrl_cdpp.app.algorithms.Algorithm.schema_name`).
    Calling it again is harmless, and needed after registering another algorithm.

    Example:
        >>> register_configs()
    """
    from hydra.core.config_store import ConfigStore  # lazy: Hydra only for the entry points

    store = ConfigStore.instance()
    store.store(name="base_config", node=Config)
    store.store(group="env", name="env_schema", node=EnvConfig)
    store_schemas(store)  # each registered algorithm's, group algo
    store.store(group="logger", name="logger_schema", node=LoggerConfig)
    store.store(name="evaluate_config", node=EvaluateConfig)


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


# -- the generic check of the rules on the fields ---------------------------------------------


#: What ``algo.name`` allows: a registered algorithm (read when checked, so that one registered
#: later counts). The schemas declare the field; the registry, which imports them, says its values.
ALGO_NAME_RULE = Rule(choices=names)


def _algo_schema(algo: Any, path: str) -> type:
    """The schema an ``algo`` node follows, by its name; an unregistered name is refused here."""
    name = _get(algo, path, "name")
    if not ALGO_NAME_RULE.admits(name, str, nullable=False):
        _fail(f"{path}.name", name, ALGO_NAME_RULE.describe(str, nullable=False))
    return schemas()[name]


def _check_fields(node: Any, schema: type, path: str = "") -> None:
    """Checks every field of ``node`` (a dataclass or a DictConfig) against ``schema``'s rules.

    Nested schemas (a field typed with a dataclass, or ``algo``, by its name) are walked in
    turn, so each message names the key's full dotted path.
    """
    hints = typing.get_type_hints(schema)
    for declared in dataclasses.fields(schema):
        name = declared.name
        key = f"{path}.{name}" if path else name
        value = _get(node, path, name)
        if "schema" in declared.metadata:  # a schema chosen by the value (algo)
            _check_fields(value, declared.metadata["schema"](value, key), key)
            continue
        if dataclasses.is_dataclass(hints[name]):
            _check_fields(value, hints[name], key)
            continue
        rule = rule_of(schema, name)
        if rule is None:
            raise TypeError(f"{schema.__name__}.{name} declares no Rule (use setting(...))")
        kind, nullable = type_of(hints[name])
        if not rule.admits(value, kind, nullable):
            shown = list(value) if typing.get_origin(kind) is list and is_list(value) else value
            _fail(key, shown, rule.describe(kind, nullable))
    _refuse_unknown_keys(node, schema, path)


def _refuse_unknown_keys(node: Any, schema: type, path: str) -> None:
    """A key the schema lacks (``+extra_key=1`` on the command line) is refused by name.

    Hydra refuses unknown keys of a typed node only without ``+``; ``+key=value`` adds them.
    """
    keys = getattr(node, "keys", None)
    if dataclasses.is_dataclass(node) or not callable(keys):
        return
    known = {f.name for f in dataclasses.fields(schema)}
    for name in keys():
        if name not in known:
            key = f"{path}.{name}" if path else str(name)
            where = f"the {path} group" if path else "the config"
            _fail(key, _get(node, path, name), f"{where} has no such key ({schema.__name__})")


# -- the rules that relate several keys, all listed in CROSS_FIELD_RULES ----------------------


def _cudagraphs_need_cuda(cfg: Any) -> None:
    if not cfg.cudagraphs:
        return
    if cfg.device == "cpu":
        _fail(
            "cudagraphs", cfg.cudagraphs, "needs a CUDA device (device='cuda', 'cuda:N' or 'auto')"
        )
    if cfg.device == "auto":
        if not torch.cuda.is_available():
            _fail(
                "cudagraphs",
                cfg.cudagraphs,
                "needs a CUDA device, and device='auto' resolves to the CPU on this machine",
            )


def _learning_has_frames(cfg: Any) -> None:
    """A run must make at least one gradient update: a run without one is refused by name."""
    collector, optim = cfg.collector, cfg.optim
    total, random_frames = collector.total_frames, collector.init_random_frames
    if random_frames >= total:
        _fail(
            "collector.init_random_frames",
            random_frames,
            f"must be < collector.total_frames={total}: the run would end before learning starts",
        )
    if updates_in_run(cfg) >= 1 or optim.batch_size > cfg.replay_buffer.size:
        return  # (a batch larger than the buffer is refused by _batch_fits_the_buffer)
    per_batch = collector.frames_per_batch
    collected = -(-total // per_batch) * per_batch
    if collected < optim.batch_size:
        _fail(
            "optim.batch_size",
            optim.batch_size,
            f"the replay buffer never holds one batch: the run collects {collected} frames "
            f"(collector.total_frames={total} in batches of collector.frames_per_batch="
            f"{per_batch}), so it makes no gradient update",
        )
    _fail(
        "optim.utd_ratio",
        optim.utd_ratio,
        f"gives no gradient update in the run: updates are owed for each batch of "
        f"collector.frames_per_batch={per_batch} collected after collector.init_random_frames="
        f"{random_frames} once the buffer holds optim.batch_size={optim.batch_size}, up to "
        f"collector.total_frames={total}, and those come to less than one",
    )


def _env_name_is_known(cfg: Any) -> None:
    try:
        check_env_name(cfg.env.name, cfg.env.backend)  # looks the name up; builds nothing
    except ValueError as err:
        raise ConfigError(str(err)) from None


def _batches_fit_the_collector(cfg: Any) -> None:
    collector = cfg.collector
    per_batch, total = collector.frames_per_batch, collector.total_frames
    num_envs, workers, kind = collector.env_per_collector, collector.num_workers, collector.kind
    if per_batch > total:
        _fail("collector.frames_per_batch", per_batch, f"must be <= collector.total_frames={total}")
    # Each batch holds the same number of steps from every env.
    if per_batch % num_envs:
        _fail(
            "collector.frames_per_batch",
            per_batch,
            f"must be a multiple of collector.env_per_collector={num_envs}",
        )
    if kind != "sync" and per_batch % (workers * num_envs):
        _fail(
            "collector.frames_per_batch",
            per_batch,
            f"must be a multiple of collector.num_workers * collector.env_per_collector="
            f"{workers * num_envs} with collector.kind={kind}",
        )


def _ray_is_installed(cfg: Any) -> None:
    # Checked here, before any environment or network is built.
    if cfg.collector.kind == "ray" and importlib.util.find_spec("ray") is None:
        _fail("collector.kind", cfg.collector.kind, "needs Ray: pip install -e '.[ray]'")


def _ray_learns_on_cpu(cfg: Any) -> None:
    # The policy travels pickled to CPU-only Ray actors; a CUDA learner is not wired up yet.
    if cfg.collector.kind == "ray" and cfg.device.startswith("cuda"):
        _fail("device", cfg.device, "must be 'cpu' or 'auto' with collector.kind=ray")


def _batch_fits_the_buffer(cfg: Any) -> None:
    size = cfg.replay_buffer.size
    if cfg.optim.batch_size > size:
        _fail("optim.batch_size", cfg.optim.batch_size, f"must be <= replay_buffer.size={size}")


def _checkpoint_exists(cfg: Any) -> None:
    if not Path(str(cfg.checkpoint)).expanduser().is_file():
        _fail(
            "checkpoint",
            cfg.checkpoint,
            "must be the path of an existing checkpoint file (e.g. <run dir>/checkpoints/last.pt)",
        )


#: The rules of :class:`Config` that relate several keys (or look outside the config), run in
#: this order once every key has passed its own :class:`Rule`.
CROSS_FIELD_RULES: tuple[Callable[[Any], None], ...] = (
    _cudagraphs_need_cuda,
    _env_name_is_known,
    _batches_fit_the_collector,
    _learning_has_frames,
    _ray_is_installed,
    _ray_learns_on_cpu,
    _batch_fits_the_buffer,
)

#: The same for :class:`EvaluateConfig`.
EVALUATE_RULES: tuple[Callable[[Any], None], ...] = (_checkpoint_exists,)


def validate_config(cfg: Any) -> None:
    """Check every value of a :class:`Config` (or the DictConfig Hydra composed from it).

    Every key against the :class:`Rule` on its field, then :data:`CROSS_FIELD_RULES`.
    Raises :class:`ConfigError` on the first invalid value. The env name is looked up in
    the DM Control and Gymnasium registries, but no environment is built. That lookup
    imports DM Control, which fixes its OpenGL backend: call
    :func:`torchrl_cdpp.app.render.configure_gl_backend` first when videos are wanted.

    Example:
        >>> from torchrl_cdpp.app.algorithms import CDPPConfig, DDPGConfig
        >>> validate_config(Config(algo=CDPPConfig()))
        >>> validate_config(Config(algo=DDPGConfig(tau=0.0)))
        Traceback (most recent call last):
        ...
        torchrl_cdpp.app.settings.ConfigError: algo.tau=0.0 is invalid: must be in (0, 1]
    """
    _check_fields(cfg, Config)
    for rule in CROSS_FIELD_RULES:
        rule(cfg)


def validate_evaluate_config(cfg: Any) -> None:
    """Checks an :class:`EvaluateConfig` as :func:`validate_config` does a :class:`Config`."""
    _check_fields(cfg, EvaluateConfig)
    for rule in EVALUATE_RULES:
        rule(cfg)


def check_override_values(cfg: Any, overrides: Iterable[str]) -> None:
    """Refuses a command-line ``key=value`` that the composed ``cfg`` only holds converted.

    OmegaConf turns ``compile=2`` into ``True``; the validation sees a bool, so the text of
    the override is checked here: a boolean key takes ``true`` or ``false``.

    Example:
        >>> check_override_values(Config(compile=True), ["compile=2"])
        Traceback (most recent call last):
        ...
        torchrl_cdpp.app.settings.ConfigError: compile='2' is invalid: must be true or false
    """
    for override in overrides:
        key, sep, text = override.partition("=")
        key = key.lstrip("+~")
        if not sep or "." in key and key.split(".", 1)[0] == "hydra":
            continue
        node, found = cfg, True
        for part in key.split("."):
            try:
                node = getattr(node, part)
            except Exception:  # an unknown or missing key: the validation names it
                found = False
                break
        if found and isinstance(node, bool) and text.strip().lower() not in ("true", "false"):
            _fail(key, text, "must be true or false")


def check_algo_choice(cfg: Any, choice: str | None) -> None:
    """Refuses an ``algo.name`` that is not the chosen ``algo=`` preset's own name.

    ``algo=td3 algo.name=ddpg`` would train DDPG with TD3's settings. The preset's name is
    read from ``conf/algo/<choice>.yaml`` (``cdpp_paper`` is ``cdpp``); a preset from
    elsewhere (another config path) is compared by its group name when that is an algorithm.

    Example:
        >>> from torchrl_cdpp.app.algorithms import DDPGConfig
        >>> check_algo_choice(Config(algo=DDPGConfig()), "ddpg_cdpp_hparams")
        >>> check_algo_choice(Config(algo=DDPGConfig()), "td3")
        Traceback (most recent call last):
        ...
        torchrl_cdpp.app.settings.ConfigError: algo.name='ddpg' is invalid: algo=td3 chose the td3 settings; choose algo=ddpg for ddpg instead
    """
    if not choice:
        return
    preset = config_dir() / "algo" / f"{choice}.yaml"
    if preset.is_file():
        expected = OmegaConf.load(preset).get("name")
    else:
        expected = choice if choice in names() else None
    name = cfg.algo.name
    if expected is not None and name != expected:
        _fail(
            "algo.name",
            name,
            f"algo={choice} chose the {expected} settings; choose algo={name} for {name} instead",
        )


def config_with_current_defaults(saved: DictConfig | dict) -> DictConfig:
    """A saved run config on today's schema: keys added since the run take their defaults.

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


# Names that lived here before the algorithm registry (torchrl_cdpp.app.algorithms), imported
# above and kept importable from this module for user code; the project's own code imports
# them from there.
_MOVED_TO_ALGORITHMS = (
    AlgoConfig,
    CDPPConfig,
    DDPGConfig,
    SACConfig,
    TD3Config,
)


def __getattr__(name: str) -> Any:
    if name == "ALGO_SCHEMAS":  # the schemas by algo.name, as the registry has them now
        return schemas()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
