"""The checks of a run's config, run once at the boundary (``launch.prepare_run``, evaluate.py).

Every key against the :class:`~torchrl_cdpp.app.settings.Rule` on its field (one generic walk
over the schemas of :mod:`~torchrl_cdpp.app.config`), then the rules that relate several keys
or look outside the config, one function each, listed in :data:`CROSS_FIELD_RULES`:
:func:`validate_config`. The command line's own checks: the text of an override that the
composed config only holds converted (:func:`check_override_values`), the ``algo=`` preset
against ``algo.name`` (:func:`check_algo_choice`), and a resume's overrides against the run's
values (:func:`check_resume_overrides`). Each failure is one
:class:`~torchrl_cdpp.app.settings.ConfigError` with a one-line ``key=value is invalid: what is
allowed`` message.

Example:
    >>> from torchrl_cdpp.app.algorithms import CDPPConfig
    >>> validate_config(Config(algo=CDPPConfig(eta=-1.0)))
    Traceback (most recent call last):
    ...
    torchrl_cdpp.app.settings.ConfigError: algo.eta=-1.0 is invalid: must be a number in (0, 1e4], 'auto' or null
"""

from __future__ import annotations

import dataclasses
import importlib.util
import typing
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf

from torchrl_cdpp.app.algorithms import names
from torchrl_cdpp.app.config import Config, EvaluateConfig
from torchrl_cdpp.app.envs import check_env_name
from torchrl_cdpp.app.hydra_store import config_dir
from torchrl_cdpp.app.rundir import RESUMABLE_KEYS, is_resumable
from torchrl_cdpp.app.schedule import updates_in_run
from torchrl_cdpp.app.settings import MISSING, ConfigError, fail, is_list, rule_of, type_of

__all__ = [
    "CROSS_FIELD_RULES",
    "EVALUATE_RULES",
    "check_algo_choice",
    "check_override_values",
    "check_resume_overrides",
    "validate_config",
    "validate_evaluate_config",
]


def _get(node: Any, path: str, name: str) -> Any:
    """Read ``node.name``; a missing mandatory value (``???``) becomes a ConfigError."""
    key = f"{path}.{name}" if path else name
    try:
        value = getattr(node, name)
    except AttributeError:
        fail(key, MISSING, "the key is missing")
    except Exception:  # OmegaConf's MissingMandatoryValue, without importing OmegaConf
        fail(key, MISSING, "a value is required")
    if value == MISSING:
        fail(key, value, "a value is required")
    return value


# -- the generic check of the rules on the fields ---------------------------------------------


def _schema_by_name(node: Any, path: str, declared: dataclasses.Field) -> type:
    """The schema a node follows by its name (``algo``); an unregistered name is refused here."""
    name = _get(node, path, "name")
    rule = declared.metadata["name_rule"]
    if not rule.admits(name, str, nullable=False):
        fail(f"{path}.name", name, rule.describe(str, nullable=False))
    return declared.metadata["schemas"]()[name]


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
        if "schemas" in declared.metadata:  # a schema chosen by the node's name (algo)
            _check_fields(value, _schema_by_name(value, key, declared), key)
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
            fail(key, shown, rule.describe(kind, nullable))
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
            fail(key, _get(node, path, name), f"{where} has no such key ({schema.__name__})")


# -- the rules that relate several keys, all listed in CROSS_FIELD_RULES ----------------------


def _cudagraphs_need_cuda(cfg: Any) -> None:
    if not cfg.cudagraphs:
        return
    if cfg.device == "cpu":
        fail(
            "cudagraphs", cfg.cudagraphs, "needs a CUDA device (device='cuda', 'cuda:N' or 'auto')"
        )
    if cfg.device == "auto" and not torch.cuda.is_available():
        fail(
            "cudagraphs",
            cfg.cudagraphs,
            "needs a CUDA device, and device='auto' resolves to the CPU on this machine",
        )


def _learning_has_frames(cfg: Any) -> None:
    """A run must make at least one gradient update: a run without one is refused by name."""
    collector, optim = cfg.collector, cfg.optim
    total, random_frames = collector.total_frames, collector.init_random_frames
    if random_frames >= total:
        fail(
            "collector.init_random_frames",
            random_frames,
            f"must be < collector.total_frames={total}: the run would end before learning starts",
        )
    if updates_in_run(cfg) >= 1 or optim.batch_size > cfg.replay_buffer.size:
        return  # (a batch larger than the buffer is refused by _batch_fits_the_buffer)
    per_batch = collector.frames_per_batch
    collected = -(-total // per_batch) * per_batch
    if collected < optim.batch_size:
        fail(
            "optim.batch_size",
            optim.batch_size,
            f"the replay buffer never holds one batch: the run collects {collected} frames "
            f"(collector.total_frames={total} in batches of collector.frames_per_batch="
            f"{per_batch}), so it makes no gradient update",
        )
    fail(
        "optim.utd_ratio",
        optim.utd_ratio,
        f"gives no gradient update in the run: updates are owed for each batch of "
        f"collector.frames_per_batch={per_batch} collected after collector.init_random_frames="
        f"{random_frames} once the buffer holds optim.batch_size={optim.batch_size}, up to "
        f"collector.total_frames={total}, and those come to less than one",
    )


def _env_name_is_known(cfg: Any) -> None:
    check_env_name(cfg.env.name, cfg.env.backend)  # looks the name up; builds nothing


def _batches_fit_the_collector(cfg: Any) -> None:
    collector = cfg.collector
    per_batch, total = collector.frames_per_batch, collector.total_frames
    num_envs, workers, kind = collector.env_per_collector, collector.num_workers, collector.kind
    if per_batch > total:
        fail("collector.frames_per_batch", per_batch, f"must be <= collector.total_frames={total}")
    # Each batch holds the same number of steps from every env.
    if per_batch % num_envs:
        fail(
            "collector.frames_per_batch",
            per_batch,
            f"must be a multiple of collector.env_per_collector={num_envs}",
        )
    if kind != "sync" and per_batch % (workers * num_envs):
        fail(
            "collector.frames_per_batch",
            per_batch,
            f"must be a multiple of collector.num_workers * collector.env_per_collector="
            f"{workers * num_envs} with collector.kind={kind}",
        )


def _ray_is_installed(cfg: Any) -> None:
    # Checked here, before any environment or network is built.
    if cfg.collector.kind == "ray" and importlib.util.find_spec("ray") is None:
        fail("collector.kind", cfg.collector.kind, "needs Ray: pip install -e '.[ray]'")


def _ray_learns_on_cpu(cfg: Any) -> None:
    # The policy travels pickled to CPU-only Ray actors; a CUDA learner is not wired up yet.
    if cfg.collector.kind == "ray" and cfg.device.startswith("cuda"):
        fail("device", cfg.device, "must be 'cpu' or 'auto' with collector.kind=ray")


def _batch_fits_the_buffer(cfg: Any) -> None:
    size = cfg.replay_buffer.size
    if cfg.optim.batch_size > size:
        fail("optim.batch_size", cfg.optim.batch_size, f"must be <= replay_buffer.size={size}")


def _checkpoint_exists(cfg: Any) -> None:
    if not Path(str(cfg.checkpoint)).expanduser().is_file():
        fail(
            "checkpoint",
            cfg.checkpoint,
            "must be the path of an existing checkpoint file (e.g. <run dir>/checkpoints/last.pt)",
        )


def _steps_per_row(collector: Any) -> int:
    """The consecutive steps of one environment in a collected batch (its time dimension).

    ``sync`` and ``multi_async`` batches hold one collector's ``env_per_collector`` rows;
    ``multi_sync`` and ``ray`` batches stack every worker's share.
    """
    workers = collector.num_workers if collector.kind in ("multi_sync", "ray") else 1
    return collector.frames_per_batch // (workers * collector.env_per_collector)


def _n_step_windows_fit_a_batch(cfg: Any) -> None:
    # MultiStep runs on each collected batch: a window cannot reach past its row.
    collector, n_steps = cfg.collector, cfg.replay_buffer.n_steps
    steps = _steps_per_row(collector)
    if n_steps <= steps:
        return
    split = f"collector.env_per_collector={collector.env_per_collector}"
    if collector.kind in ("multi_sync", "ray"):
        split += f" x collector.num_workers={collector.num_workers}"
    fail(
        "replay_buffer.n_steps",
        n_steps,
        f"must be <= {steps}, the steps of one environment in a collected batch "
        f"(collector.frames_per_batch={collector.frames_per_batch} / {split} with "
        f"collector.kind={collector.kind}): windows do not reach across batches",
    )


#: The rules of :class:`Config` that relate several keys (or look outside the config), run in
#: this order once every key has passed its own :class:`Rule`.
CROSS_FIELD_RULES: tuple[Callable[[Any], None], ...] = (
    _cudagraphs_need_cuda,
    _env_name_is_known,
    _batches_fit_the_collector,
    _n_step_windows_fit_a_batch,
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
            fail(key, text, "must be true or false")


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
        fail(
            "algo.name",
            name,
            f"algo={choice} chose the {expected} settings; choose algo={name} for {name} instead",
        )


def check_resume_overrides(saved: Any, resumed: Any, keys: Iterable[str]) -> None:
    """Refuses a command-line key that changes a resumed run's value, but those a resume may.

    ``saved``: the run's ``config.yaml``; ``resumed``: it with the command line's ``keys``
    applied. Only :data:`~torchrl_cdpp.app.rundir.RESUMABLE_KEYS` may differ: anything else
    would silently change the experiment (a different task or network shape).
    """
    for key in keys:
        given, had = OmegaConf.select(resumed, key), OmegaConf.select(saved, key)
        if not is_resumable(key) and given != had:
            raise ConfigError(
                f"{key}={_shown(given)} is invalid when resuming: the run has "
                f"{key}={_shown(had)}; only {', '.join(RESUMABLE_KEYS)} may change"
            )


def _shown(value) -> str:
    """A value for a message: a config group by its name, not the whole mapping."""
    if OmegaConf.is_dict(value):
        return repr(value.get("name", "<a group>"))
    return repr(OmegaConf.to_container(value) if OmegaConf.is_config(value) else value)
