"""Typed configuration of a training run, and its validation.

The dataclasses are Hydra structured-config schemas: :func:`register_configs` stores them in
Hydra's ConfigStore (the only place Hydra is imported), and the YAML files under ``conf/``
build on them, so Hydra itself rejects unknown keys and wrongly typed values. Hydra cannot
check ranges: each field declares its own (:func:`setting`, a :class:`Rule` on the field, its
type from the annotation), one generic walk over the dataclasses checks them, and the rules
that relate several keys are the functions of :data:`CROSS_FIELD_RULES`. :func:`validate_config`
runs both and raises :class:`ConfigError` with a one-line ``key=value is invalid: what is
allowed`` message.

The algorithms' schemas (``algo``) live with the algorithms, in :mod:`torchrl_cdpp.app.algorithms`,
whose registry this module reads (lazily, inside functions: it imports no algorithm).

Example:
    >>> from torchrl_cdpp.app.algorithms import CDPPConfig
    >>> cfg = Config(algo=CDPPConfig(eta=-1.0))
    >>> validate_config(cfg)
    Traceback (most recent call last):
    ...
    torchrl_cdpp.app.config.ConfigError: algo.eta=-1.0 is invalid: must be a number in (0, 1e4], 'auto' or null
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import operator
import re
import types
import typing
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

from torchrl_cdpp.temperature import AUTO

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
    "check_algo_choice",
    "check_override_values",
    "validate_config",
    "validate_evaluate_config",
]

# OmegaConf's marker for a mandatory value; spelled out to keep this module free of imports.
MISSING: Any = "???"

ENV_BACKENDS = ("auto", "dm_control", "gym")
COLLECTOR_KINDS = ("sync", "multi_sync", "multi_async", "ray")
ACTIVATIONS = ("relu", "tanh", "elu")
LOGGER_BACKENDS = ("csv", "wandb", "tensorboard", "none")
WANDB_MODES = ("online", "offline")
_DEVICE = r"cpu|cuda|cuda:\d+|auto"
_DEVICE_RULE = "must be 'cpu', 'cuda', 'cuda:N' or 'auto'"
_MAX_SEED = 2**32 - 1  # NumPy and DM Control reject larger seeds
MIN_REWARD_SCALE = 1e-6


@dataclass(frozen=True)
class Rule:
    """The values a config key allows, beyond the type its annotation gives.

    The field's annotation says the type: ``int`` (not bool), ``float`` (an int or a float),
    ``bool``, ``str`` (non-empty unless ``choices``), ``list[int]`` (non-empty), and
    ``X | None`` for a key that may be null. A key typed ``Any`` says it with ``auto``.

    Attributes:
        ge, gt, le, lt: bounds of a number (of every element of a list).
        choices: the allowed values (a callable returning them, for names defined later).
        auto: a temperature: a number within the bounds, ``"auto"`` or null.
        pattern: a regular expression the whole string must match.
        message: what is allowed, when the generated wording would say less (e.g. a pattern).

    Example:
        >>> Rule(gt=0, le=1).describe(float, nullable=False)
        'must be in (0, 1]'
        >>> Rule(ge=1).admits(0, int, nullable=False)
        False
    """

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple | Callable[[], tuple] | None = None
    auto: bool = False
    pattern: str | None = None
    message: str | None = None

    def _choices(self) -> tuple:
        return self.choices() if callable(self.choices) else self.choices

    def _within(self, value: Any) -> bool:
        # inf and NaN fail here for every schema, whatever its bounds (NaN fails every compare).
        if isinstance(value, float) and not math.isfinite(value):
            return False
        checks = ((self.ge, operator.ge), (self.gt, operator.gt), (self.le, operator.le))
        checks += ((self.lt, operator.lt),)
        return all(bound is None or compare(value, bound) for bound, compare in checks)

    def _bounds(self) -> str:
        """The bounds in words: ``> 0``, ``in (0, 1]``, ``in the open interval (0, 1)``."""
        low = next(((op, b) for op, b in ((">=", self.ge), (">", self.gt)) if b is not None), None)
        high = next(((op, b) for op, b in (("<=", self.le), ("<", self.lt)) if b is not None), None)
        if low and high:
            if low[0] == ">" and high[0] == "<":
                return f"in the open interval ({_shown(low[1])}, {_shown(high[1])})"
            left, right = "[("[low[0] == ">"], "])"[high[0] == "<"]
            return f"in {left}{_shown(low[1])}, {_shown(high[1])}{right}"
        op, bound = low or high
        return f"a finite number {op} {_shown(bound)}" if high is None else f"{op} {_shown(bound)}"

    def admits(self, value: Any, kind: Any, nullable: bool) -> bool:
        """Whether ``value`` is allowed for a field of type ``kind`` (``nullable``: may be null)."""
        if value is None:
            return nullable or self.auto  # a null temperature: the algorithm resolves it
        if self.choices is not None:
            return value in self._choices()
        if self.auto:
            return value == AUTO or (_is_number(value) and self._within(value))
        if kind is bool:
            return isinstance(value, bool)
        if kind is int:
            return _is_int(value) and self._within(value)
        if typing.get_origin(kind) is list:
            values = list(value) if _is_list(value) else []
            return bool(values) and all(_is_int(v) and self._within(v) for v in values)
        if kind is str:
            return (
                isinstance(value, str)
                and bool(value.strip())
                and (self.pattern is None or re.fullmatch(self.pattern, value) is not None)
            )
        return _is_number(value) and self._within(value)

    def describe(self, kind: Any, nullable: bool) -> str:
        """What is allowed, in the words of the error messages."""
        if self.message is not None:
            return self.message
        if self.choices is not None:
            return "must be one of " + ", ".join(repr(c) for c in self._choices())
        if self.auto:
            return f"must be a number {self._bounds()}, '{AUTO}' or null"
        if kind is bool:
            return "must be true or false"
        if kind is int:
            return f"must be an integer {self._bounds()}"
        if typing.get_origin(kind) is list:
            return f"must be a non-empty list of integers {self._bounds()}"
        if kind is str:
            return (
                "must be null or a non-empty string" if nullable else "must be a non-empty string"
            )
        return f"must be {self._bounds()}"


def _shown(bound: float) -> str:
    """A bound as the messages write it: ``1e9`` for a large power of ten, ``100`` for 100.0."""
    if bound >= 10**4 and math.log10(bound).is_integer():
        return f"1e{int(math.log10(bound))}"
    if isinstance(bound, float) and bound.is_integer() and bound >= 1:
        return str(int(bound))
    return repr(bound)


def setting(
    default: Any = dataclasses.MISSING,
    *,
    doc: str,
    factory: Callable | None = None,
    **rule,
) -> Any:
    """A dataclass field with its :class:`Rule` and its one-line ``doc`` for users.

    ``setting(0.99, gt=0, le=1, doc="discount factor")``. The doc says what the key does and,
    for a bounded key, why the bound is where it is; it is the field's ``metadata["doc"]``
    (:func:`doc_of`), from which the documentation's key table is generated. A subclass that
    only changes a default writes ``name: type = value``: the rule and doc of the nearest base
    class that declares them apply.

    Example:
        >>> import dataclasses
        >>> @dataclasses.dataclass
        ... class Demo:
        ...     rate: float = setting(0.1, gt=0, le=1, doc="a rate; at most 1")
        >>> doc_of(Demo, "rate")
        'a rate; at most 1'
    """
    if not doc or "\n" in doc:
        raise ValueError(f"setting(doc=...) must be one non-empty line, got {doc!r}")
    metadata = {"rule": Rule(**rule), "doc": doc}
    if factory is not None:
        return field(default_factory=factory, metadata=metadata)
    return field(default=default, metadata=metadata)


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
    compile: bool = setting(False, doc="torch.compile the update steps")
    cudagraphs: bool = setting(
        False, doc="with compile, capture the updates as CUDA graphs; needs a CUDA device"
    )
    env: EnvConfig = field(default_factory=EnvConfig, metadata={"doc": "the task"})
    # Typed Any so that the group option (CDPPConfig or DDPGConfig) sets the node's type; the
    # validation reads the node's schema from the algorithm registry by algo.name.
    algo: Any = field(
        default=MISSING,
        metadata={
            "schema": lambda algo: _algo_schema(algo),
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
    from hydra.core.config_store import ConfigStore

    from torchrl_cdpp.app.algorithms import store_schemas

    store = ConfigStore.instance()
    store.store(name="base_config", node=Config)
    store.store(group="env", name="env_schema", node=EnvConfig)
    store_schemas(store)  # each registered algorithm's, group algo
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


# -- the generic check of the rules on the fields ---------------------------------------------


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_list(value: Any) -> bool:
    return isinstance(value, Iterable) and not isinstance(value, str)


def _algo_schema(algo: Any) -> type:
    """The schema an ``algo`` node follows: by its name (the base schema for an unknown one)."""
    from torchrl_cdpp.app.algorithms import AlgoConfig, schemas  # the registry

    try:
        name = algo.name
    except Exception:  # missing: the base schema's check of algo.name says so
        return AlgoConfig
    return schemas().get(name, AlgoConfig) if isinstance(name, str) else AlgoConfig


def _type_of(annotation: Any) -> tuple[Any, bool]:
    """``(type, nullable)`` of a field annotation (``int | None`` -> ``(int, True)``)."""
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return (args[0] if len(args) == 1 else Any), True
    return annotation, False


def doc_of(schema: type, name: str) -> str | None:
    """The one-line doc of field ``name``: its own, else that of the nearest base declaring one."""
    for cls in schema.__mro__:
        declared = getattr(cls, "__dataclass_fields__", {}).get(name)
        if declared is not None and "doc" in declared.metadata:
            return declared.metadata["doc"]
    return None


def _rule_of(schema: type, name: str) -> Rule | None:
    """The rule of field ``name``: its own, else that of the nearest base class declaring one."""
    for cls in schema.__mro__:
        declared = getattr(cls, "__dataclass_fields__", {}).get(name)
        if declared is not None and "rule" in declared.metadata:
            return declared.metadata["rule"]
    return None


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
            _check_fields(value, declared.metadata["schema"](value), key)
            continue
        if dataclasses.is_dataclass(hints[name]):
            _check_fields(value, hints[name], key)
            continue
        rule = _rule_of(schema, name)
        if rule is None:
            raise TypeError(f"{schema.__name__}.{name} declares no Rule (use setting(...))")
        kind, nullable = _type_of(hints[name])
        if not rule.admits(value, kind, nullable):
            shown = list(value) if typing.get_origin(kind) is list and _is_list(value) else value
            _fail(key, shown, rule.describe(kind, nullable))
    # After the fields: an unknown algo.name picks the base schema, and says so itself first.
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
        import torch  # only here: the schemas themselves need no torch

        if not torch.cuda.is_available():
            _fail(
                "cudagraphs",
                cfg.cudagraphs,
                "needs a CUDA device, and device='auto' resolves to the CPU on this machine",
            )


def _learning_has_frames(cfg: Any) -> None:
    """A run must make at least one gradient update: a run without one is refused by name."""
    collector = cfg.collector
    total, random_frames = collector.total_frames, collector.init_random_frames
    if random_frames >= total:
        _fail(
            "collector.init_random_frames",
            random_frames,
            f"must be < collector.total_frames={total}: the run would end before learning starts",
        )
    # Learning starts after init_random_frames and once the buffer holds a batch; the updates
    # are utd_ratio per frame collected from then on.
    learning_frames = total - max(random_frames, cfg.optim.batch_size) - collector.frames_per_batch
    if cfg.optim.utd_ratio * max(learning_frames, 0) < 1:
        _fail(
            "optim.utd_ratio",
            cfg.optim.utd_ratio,
            f"gives no gradient update in the run: about {max(learning_frames, 0)} frames are "
            "collected after learning starts (collector.total_frames - "
            "collector.init_random_frames - collector.frames_per_batch)",
        )


def _env_name_is_known(cfg: Any) -> None:
    from torchrl_cdpp.app.envs import check_env_name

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
        torchrl_cdpp.app.config.ConfigError: algo.tau=0.0 is invalid: must be in (0, 1]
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
        torchrl_cdpp.app.config.ConfigError: compile='2' is invalid: must be true or false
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
        torchrl_cdpp.app.config.ConfigError: algo.name='ddpg' is invalid: algo=td3 chose the td3 settings; choose algo=ddpg for ddpg instead
    """
    if not choice:
        return
    from omegaconf import OmegaConf

    preset = config_dir() / "algo" / f"{choice}.yaml"
    if preset.is_file():
        expected = OmegaConf.load(preset).get("name")
    else:
        from torchrl_cdpp.app.algorithms import names

        expected = choice if choice in names() else None
    name = cfg.algo.name
    if expected is not None and name != expected:
        _fail(
            "algo.name",
            name,
            f"algo={choice} chose the {expected} settings; choose algo={name} for {name} instead",
        )


# Names that lived here before the algorithm registry (torchrl_cdpp.app.algorithms), kept
# importable from this module for user code; the project's own code imports them from there.
_MOVED_TO_ALGORITHMS = (
    "AlgoConfig",
    "CDPPConfig",
    "DDPGConfig",
    "SACConfig",
    "TD3Config",
    "resolve_cdpp_temperatures",
)


def __getattr__(name: str) -> Any:
    if name in _MOVED_TO_ALGORITHMS:
        from torchrl_cdpp.app import algorithms

        return getattr(algorithms, name)
    if name == "ALGO_SCHEMAS":  # the schemas by algo.name, as the registry has them now
        from torchrl_cdpp.app.algorithms import schemas

        return schemas()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
