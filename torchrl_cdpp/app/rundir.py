"""The checks of a run directory before it is started, resumed or evaluated, and its writes.

A resume reads four things: ``config.yaml``, ``checkpoints/last.pt``, the replay-buffer dump
and ``metrics.csv``. Each is checked before anything is built or written, and each problem is
one :class:`~torchrl_cdpp.app.checkpoint.CheckpointError` naming the file and the entry. The
writes of a start (:func:`commit_start`: ``config.yaml``, the metrics cut back to the
checkpoint's rows, the leftovers of a killed process removed) come after every check has
passed and after the run's loggers are open, each atomically: a refused or failed start leaves
the run directory as it was. ``status.json`` (:func:`write_status`) says how the run stands.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException
from yaml import YAMLError

from torchrl_cdpp.app.algorithms import get_algorithm, names
from torchrl_cdpp.app.atomic import describe_os_error, probe_writable, write_text
from torchrl_cdpp.app.checkpoint import CheckpointError
from torchrl_cdpp.app.config import MAX_FRAMES, structured_config
from torchrl_cdpp.app.faults import first_non_finite
from torchrl_cdpp.app.metrics import HEADER, MetricsWriter
from torchrl_cdpp.app.settings import ConfigError, one_line

__all__ = [
    "RESUMABLE_KEYS",
    "RUN_FILES",
    "check_agent_state",
    "check_checkpoint",
    "check_counters",
    "check_fresh_run_dir",
    "check_logger_dir",
    "check_metrics",
    "check_run_path",
    "check_saved_config",
    "commit_start",
    "is_resumable",
    "load_run_config",
    "metrics_size",
    "restore_agent",
    "write_status",
]

#: The keys a resume may change (a key, or a prefix ending in "."): how long the run goes on,
#: where and how it logs, evaluates and checkpoints, and where and how it computes. Every other
#: key shapes the training and stays the checkpoint's.
RESUMABLE_KEYS = (
    "resume",
    "collector.total_frames",
    "logger.",
    "checkpoint.",
    "device",
    "compile",
    "compile_backend",
    "cudagraphs",
)

#: What makes a folder a run's: a fresh run never starts in a folder that has one of them.
RUN_FILES = ("config.yaml", "metrics.csv", "checkpoints/last.pt", "status.json")


def is_resumable(key: str) -> bool:
    """Whether a resume may change ``key`` (:data:`RESUMABLE_KEYS`).

    A group whose keys may all change may change whole (``logger=tensorboard``).

    Example:
        >>> is_resumable("logger.eval_iter"), is_resumable("logger"), is_resumable("seed")
        (True, True, False)
    """
    return any(
        key in (k, k.removesuffix(".")) or (k.endswith(".") and key.startswith(k))
        for k in RESUMABLE_KEYS
    )


#: Entries of a checkpoint (``trainer.Trainer.save``, ``resume.save``) and the types each must have.
_ENTRIES = {
    "version": int,
    "frames": int,
    "agent": dict,
    "rng": dict,
    "config": dict,
    "buffer_saved": bool,
    "update_check_done": bool,
    "wandb_id": (str, type(None)),
    "pending_updates": (int, float),
    "metrics_bytes": int,
    "eval_pending": bool,
}


def _is(value: Any, kind: Any) -> bool:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    # bool is an int in Python; a frame count of True is not one.
    return isinstance(value, kinds) and (bool in kinds or not isinstance(value, bool))


def check_checkpoint(state: Any, path: Path, version: int) -> dict:
    """Checks a loaded checkpoint's entries and types, its RNG states, and that it is finite.

    Args:
        state: what ``load_checkpoint`` returned.
        path: the file, for the messages.
        version: the newest checkpoint version this code writes (newer ones are refused).

    Returns:
        ``state``, checked.

    Raises:
        CheckpointError: naming ``path`` and the first bad entry.
    """

    def refuse(what: str) -> CheckpointError:
        return CheckpointError(f"checkpoint {str(path)!r} is invalid: {what}")

    if not isinstance(state, dict):
        raise refuse(f"it holds a {type(state).__name__}, not the dict a run saves")
    for key, kind in _ENTRIES.items():
        if key not in state:
            raise refuse(f"it has no {key!r} entry")
        if not _is(state[key], kind):
            raise refuse(f"{key!r} is a {type(state[key]).__name__}: {state[key]!r}")
    if not 1 <= state["version"] <= version:
        raise refuse(f"version={state['version']} is not one this code reads (1 to {version})")
    for key in ("frames", "metrics_bytes"):
        if state[key] < 0:
            raise refuse(f"{key}={state[key]} is negative")
    pending = state["pending_updates"]
    if not (math.isfinite(pending) and pending >= 0):
        raise refuse(f"pending_updates={pending!r} must be a finite number >= 0")
    _check_rng(state["rng"], refuse)
    bad = first_non_finite(state["agent"], "agent")
    if bad is not None:
        raise refuse(f"{bad} is not finite (NaN or inf)")
    return state


def _check_rng(rng: dict, refuse) -> None:
    torch_state = rng.get("torch")
    if not (isinstance(torch_state, torch.Tensor) and torch_state.dtype == torch.uint8):
        raise refuse("rng.torch must be torch's RNG state (a uint8 tensor)")
    numpy = rng.get("numpy")
    if not isinstance(numpy, dict):
        raise refuse("rng.numpy must be NumPy's RNG state (a dict)")
    keys = numpy.get("keys")
    if not (
        isinstance(keys, torch.Tensor) and keys.shape == (624,) and not keys.is_floating_point()
    ):
        raise refuse("rng.numpy.keys must be 624 integers (MT19937's state)")
    pos = numpy.get("pos")
    if not (_is(pos, int) and 0 <= pos <= 624):
        raise refuse(f"rng.numpy.pos={pos!r} must be an int in [0, 624]")
    if not _is(numpy.get("has_gauss"), int) or not _is(numpy.get("cached_gaussian"), (int, float)):
        raise refuse("rng.numpy.has_gauss and rng.numpy.cached_gaussian must be numbers")
    python = rng.get("python")
    if not (
        isinstance(python, list)
        and len(python) == 3
        and _is(python[0], int)
        and isinstance(python[1], list)
        and len(python[1]) == 625
        and all(_is(v, int) for v in python[1])
        and (python[2] is None or _is(python[2], (int, float)))
    ):
        raise refuse("rng.python must be Python's random.getstate() as lists")


def check_agent_state(
    expected: dict, saved: dict, path: Path, hint: str, built_from: str = "the run's config.yaml"
) -> None:
    """Checks a checkpoint's ``agent`` entry against a freshly built agent's ``state_dict()``.

    The same entries, types and tensor shapes (optimiser moments: those of their parameters),
    so that loading it neither fails half-way nor trains networks of another shape.

    Args:
        hint: the config keys that decide the shapes, for the message.
        built_from: what the fresh agent was built from, for the message.

    Raises:
        CheckpointError: naming ``path`` and the first entry that differs.
    """

    def refuse(what: str) -> CheckpointError:
        return CheckpointError(
            f"checkpoint {str(path)!r} does not match the agent {built_from} builds: {what} "
            f"({hint})"
        )

    for key in expected:
        if key not in saved:
            raise refuse(f"agent.{key} is missing")
    extra = sorted(set(saved) - set(expected))
    if extra:
        raise refuse(f"agent.{extra[0]} is not an entry of this algorithm's agent")
    _same_tree(expected["loss"], saved["loss"], "agent.loss", refuse)
    optimizers = saved["optimizers"]
    if not isinstance(optimizers, dict) or sorted(optimizers) != sorted(expected["optimizers"]):
        raise refuse(f"agent.optimizers must be {sorted(expected['optimizers'])}")
    for name, fresh in expected["optimizers"].items():
        _same_optimizer(fresh, optimizers[name], f"agent.optimizers.{name}", refuse)
    if not (_is(saved["num_updates"], int) and saved["num_updates"] >= 0):
        raise refuse("agent.num_updates must be an int >= 0")
    temps = saved["policy_temperatures"]
    _same_tree(expected["policy_temperatures"], temps, "agent.policy_temperatures", refuse)


def _same_tree(expected: Any, saved: Any, name: str, refuse) -> None:
    if isinstance(expected, torch.Tensor):
        if not isinstance(saved, torch.Tensor):
            raise refuse(f"{name} is a {type(saved).__name__}, not a tensor")
        if saved.shape != expected.shape or saved.dtype != expected.dtype:
            raise refuse(
                f"{name} is {saved.dtype} of shape {tuple(saved.shape)}, expected "
                f"{expected.dtype} of shape {tuple(expected.shape)}"
            )
        return
    if isinstance(expected, dict):
        if not isinstance(saved, dict):
            raise refuse(f"{name} is a {type(saved).__name__}, not a dict")
        missing = [k for k in expected if k not in saved]
        extra = [k for k in saved if k not in expected]
        if missing or extra:
            which = (
                f"{name}.{missing[0]} is missing" if missing else f"{name}.{extra[0]} is unknown"
            )
            raise refuse(which)
        for key in expected:
            _same_tree(expected[key], saved[key], f"{name}.{key}", refuse)
        return
    if type(saved) is not type(expected) and not (
        _is(saved, (int, float)) and _is(expected, (int, float))
    ):
        raise refuse(f"{name} is a {type(saved).__name__}, expected a {type(expected).__name__}")


def _same_optimizer(fresh: dict, saved: Any, name: str, refuse) -> None:
    """An optimiser's state: its parameter groups' sizes, and each moment the shape of its parameter."""
    if not (isinstance(saved, dict) and isinstance(saved.get("param_groups"), list)):
        raise refuse(f"{name} must be an optimiser state (param_groups and state)")
    if not isinstance(saved.get("state"), dict):
        raise refuse(f"{name}.state must be a dict")
    groups = saved["param_groups"]
    if len(groups) != len(fresh["param_groups"]):
        raise refuse(
            f"{name} has {len(groups)} parameter groups, expected {len(fresh['param_groups'])}"
        )
    shapes = {}
    for i, (group, expected) in enumerate(zip(groups, fresh["param_groups"], strict=True)):
        ids = group.get("params") if isinstance(group, dict) else None
        if not isinstance(ids, list) or len(ids) != len(expected["params"]):
            raise refuse(f"{name}.param_groups.{i} must list {len(expected['params'])} parameters")
        for key in ("lr", "betas", "eps", "weight_decay"):
            if key in expected and key not in group:
                raise refuse(f"{name}.param_groups.{i}.{key} is missing")
        shapes.update(zip(ids, expected["shapes"], strict=True))
    for pid, entry in saved["state"].items():
        if pid not in shapes or not isinstance(entry, dict):
            raise refuse(f"{name}.state.{pid} is not the state of one of its parameters")
        for key, value in entry.items():
            if not isinstance(value, torch.Tensor):
                raise refuse(f"{name}.state.{pid}.{key} is a {type(value).__name__}, not a tensor")
            want = () if key == "step" else shapes[pid]
            if tuple(value.shape) != tuple(want):
                raise refuse(
                    f"{name}.state.{pid}.{key} has shape {tuple(value.shape)}, expected {tuple(want)}"
                )


def restore_agent(
    agent, saved: dict, path: Path, cfg: Any, built_from: str = "the run's config.yaml"
) -> None:
    """Loads a checkpoint's ``agent`` entry into ``agent`` once :func:`check_agent_state` passed.

    ``cfg``: what ``agent`` was built from, whose keys that decide the shapes the refusal names.

    Raises:
        CheckpointError: naming ``path`` and the first entry that differs; ``agent`` is unchanged.
    """
    hint = (
        f"algo.name={cfg.algo.name}, env.name={cfg.env.name}, "
        f"network.hidden_sizes={list(cfg.network.hidden_sizes)}"
    )
    check_agent_state(agent_layout(agent), saved, path, hint, built_from)
    agent.load_state_dict(saved)


def agent_layout(agent) -> dict:
    """What :func:`check_agent_state` compares with: the agent's state, with each optimiser
    group's parameter shapes beside its parameter ids (a fresh optimiser has no moments yet)."""
    state = agent.state_dict()
    for name, optimizer in agent.optimizers.items():
        groups = state["optimizers"][name]["param_groups"]
        for group, live in zip(groups, optimizer.param_groups, strict=True):
            group["shapes"] = [tuple(p.shape) for p in live["params"]]
    return state


def check_counters(state: dict, cfg: Any, path: Path) -> None:
    """The checkpoint's ``frames`` and ``pending_updates`` within what a run of ``cfg`` reaches.

    Frames: the schemas' ceiling on ``collector.total_frames``, plus the last batch (the
    collector rounds the total up to whole batches). Pending updates: what one batch owes,
    ``optim.utd_ratio * collector.frames_per_batch``, plus the fraction carried over.

    Raises:
        CheckpointError: naming ``path``, the entry and its bound.
    """
    per_batch = cfg.collector.frames_per_batch
    most_frames = MAX_FRAMES + per_batch
    if state["frames"] > most_frames:
        raise CheckpointError(
            f"checkpoint {str(path)!r} is invalid: frames={state['frames']} is beyond what a run "
            f"reaches ({most_frames}: at most 1e10 frames, plus a batch)"
        )
    most_owed = cfg.optim.utd_ratio * per_batch + 1
    pending = state["pending_updates"]
    if pending > most_owed:
        raise CheckpointError(
            f"checkpoint {str(path)!r} is invalid: pending_updates={pending!r} is more than one "
            f"batch owes (optim.utd_ratio * collector.frames_per_batch + 1 = {most_owed:g})"
        )


def _leaves(tree: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a.b": value}`` for every leaf of nested dicts (lists are leaves)."""
    if not isinstance(tree, dict):
        return {prefix: tree}
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_leaves(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def check_saved_config(saved: dict, cfg: Any, path: Path, source: str = "config.yaml") -> None:
    """Every key that shapes training has the value the checkpoint trained with.

    ``saved``: the checkpoint's own copy of its config; ``cfg``: the config about to be used
    (``config.yaml`` with the command line's resumable overrides). Only
    :data:`RESUMABLE_KEYS` may differ. A key the checkpoint does not have (it predates the
    key) is not compared.

    Raises:
        CheckpointError: naming the first key that differs (``config.yaml`` edited, or a
            checkpoint of another run).
    """
    current = cfg if isinstance(cfg, dict) else OmegaConf.to_container(cfg, resolve=True)
    now = _leaves(current)
    for key, value in _leaves(saved).items():
        if key.endswith(".") or is_resumable(key) or key not in now:
            continue
        if now[key] != value:
            raise CheckpointError(
                f"checkpoint {str(path)!r} was trained with {key}={value!r}, but {source} has "
                f"{key}={now[key]!r}: a run goes on with the settings it trained with (only "
                f"{', '.join(RESUMABLE_KEYS)} may change); put {key} back, or start a new run"
            )


def check_metrics(path: Path, size: int | None = None) -> list[list[str]]:
    """The rows of ``metrics.csv`` (``[]`` when it does not exist yet), checked.

    ``size``: check only the file's first ``size`` bytes, the rows a resume keeps (what was
    logged after the checkpoint, a row torn by a kill included, is cut).

    Raises:
        CheckpointError: the file is unreadable, lacks the ``step,key,value`` header, or has a row
            whose step is not an integer.
    """
    if not path.exists():
        return []
    try:
        with open(path, "rb") as f:
            text = f.read(size if size is not None else -1).decode()
        rows = list(csv.reader(io.StringIO(text)))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise CheckpointError(f"metrics file {str(path)!r} is unreadable: {err}") from err
    if not rows:
        return []
    if tuple(rows[0]) != HEADER:
        raise CheckpointError(
            f"metrics file {str(path)!r} is invalid: its header is {rows[0]}, expected {list(HEADER)}"
        )
    for number, row in enumerate(rows[1:], start=2):
        if row and (len(row) != 3 or not row[0].lstrip("-").isdigit()):
            raise CheckpointError(
                f"metrics file {str(path)!r} is invalid: line {number} is {row}, expected "
                "step,key,value with an integer step"
            )
    return rows


def metrics_size(path: Path, checkpoint: dict) -> int:
    """The length of ``metrics.csv`` when the checkpoint was written: what a resume keeps.

    The checkpoint records it (``metrics_bytes``).

    Raises:
        CheckpointError: the file is shorter than the checkpoint says, or its rows up to there
            do not end where a row ends (it was edited since).
    """
    data = path.read_bytes() if path.exists() else b""
    size = checkpoint["metrics_bytes"]
    if len(data) < size or (size and data[size - 1 : size] != b"\n"):
        raise CheckpointError(
            f"metrics file {str(path)!r} is invalid: the checkpoint was written when it held "
            f"{size} bytes of whole rows, and it now has {len(data)} bytes that do not end a "
            "row there (edited or cut since)"
        )
    return size


def commit_start(run_dir: Path, config_yaml: str, metrics_bytes: int | None) -> None:
    """The start's writes, once every check passed and the loggers are open.

    ``config.yaml`` saved, ``metrics.csv`` cut back to the checkpoint's ``metrics_bytes``
    (a resume; ``None`` for a fresh run), and the temporaries a killed process left in the run
    directory removed (the lock says no other process writes there).

    Raises:
        CheckpointError: a file could not be written (a full disk, a read-only mount), named.
    """
    for folder in (run_dir, run_dir / "checkpoints"):
        for leftover in folder.glob(".*.tmp-*"):
            if leftover.is_file():
                leftover.unlink()
    # The cut first: the rows it drops are past the checkpoint, which every resume drops.
    path = run_dir / "metrics.csv"
    try:
        if metrics_bytes is not None:
            MetricsWriter.cut(path, metrics_bytes)
        path = run_dir / "config.yaml"
        write_text(path, config_yaml)
    except OSError as err:  # each write is atomic: the file stays whole, as it was
        raise CheckpointError(
            f"{str(path)!r} could not be written: {describe_os_error(err)}; the run "
            "directory's files are as they were"
        ) from err


def write_status(run_dir: Path, status: str, **fields: Any) -> None:
    """``status.json``: how the run stands, for people and for the suites' analysis.

    ``status`` is ``running``, ``finished``, ``stopped`` or ``diverged``; ``fields`` are the
    frames collected, the updates made and those an uninterrupted run makes to that frame, and
    the reason of a stop or a divergence.
    """
    path = run_dir / "status.json"
    try:
        write_text(path, json.dumps({"status": status, **fields}, indent=1) + "\n")
    except OSError as err:
        raise CheckpointError(
            f"{str(path)!r} could not be written: {describe_os_error(err)}"
        ) from err


def load_run_config(path: Path, key: str) -> Any:
    """A run's ``config.yaml`` on today's schema (its values are checked once merged).

    ``key`` names what pointed at the run (``resume``, ``checkpoint``), for the messages.

    Raises:
        ConfigError: naming the file (YAML that does not parse or is not a mapping, an unknown
            key, a value of the wrong type).
    """
    try:
        loaded = OmegaConf.load(path)
    except (YAMLError, UnicodeDecodeError, OmegaConfBaseException, ValueError) as err:
        raise ConfigError(f"{key}: {str(path)!r} is not valid YAML: {one_line(err)}") from err
    if not isinstance(loaded, DictConfig):
        raise ConfigError(
            f"{key}: {str(path)!r} is invalid: it holds a {type(loaded).__name__}, not the "
            "mapping of a run's config"
        )
    if not OmegaConf.is_dict(loaded.get("algo")):  # text, or a mapping of something else
        raise ConfigError(
            f"{key}: {str(path)!r} is invalid: it is not a run's config (it has no algo section)"
        )
    _fill_unrecorded(loaded.algo)
    try:
        saved = structured_config(loaded)
    except ConfigError as err:
        raise ConfigError(f"{key}: {str(path)!r}: {err}") from err
    except OmegaConfBaseException as err:
        raise ConfigError(f"{key}: {str(path)!r} is invalid: {one_line(err)}") from err
    return saved


def _fill_unrecorded(algo: DictConfig) -> None:
    """Sets each key a saved ``algo`` section lacks to what its run used before the key existed.

    The algorithm's :attr:`~torchrl_cdpp.app.algorithms.base.Algorithm.unrecorded` values; any
    other missing key takes today's default. An unknown name is left to the schema's check.
    """
    name = algo.get("name")
    if not isinstance(name, str) or name not in names():
        return
    for setting_name, value in get_algorithm(name).unrecorded.items():
        if setting_name not in algo:
            algo[setting_name] = value


def check_logger_dir(cfg: Any, run_dir: Path) -> None:
    """The folder ``logger.backend`` writes into (W&B's, TensorBoard's) can be made or is one.

    Raises:
        CheckpointError: naming ``logger.backend`` and the file in the way.
    """
    if cfg.logger.backend not in ("tensorboard", "wandb"):
        return
    path = run_dir / cfg.logger.backend  # each writes into a folder of its name
    if path.exists() and not path.is_dir():
        raise CheckpointError(
            f"logger.backend={cfg.logger.backend} is invalid in {str(run_dir)!r}: it writes into "
            f"{str(path)!r}, which is a file; move that file away, or choose another backend"
        )


def check_fresh_run_dir(run_dir: Path) -> None:
    """A fresh run starts only in a folder that holds no run (Hydra's ``.hydra/`` aside).

    Raises:
        CheckpointError: naming the run's files found and the remedy.
    """
    found = [name for name in RUN_FILES if (run_dir / name).exists()]
    if not found:
        return
    if (run_dir / "checkpoints" / "last.pt").exists():
        remedy = f"continue it with resume={run_dir}, or choose another hydra.run.dir"
    else:
        remedy = "it has no checkpoint to resume from: delete it, or choose another hydra.run.dir"
    raise CheckpointError(
        f"hydra.run.dir={str(run_dir)!r} is invalid: it already holds a run "
        f"({', '.join(found)}); {remedy}"
    )


def check_run_path(path: Path, key: str) -> None:
    """Refuses a run directory that is an existing file or a folder this process cannot write.

    Raises:
        CheckpointError: naming ``key`` and ``path``.
    """
    if path.exists() and not path.is_dir():
        raise CheckpointError(
            f"{key}={str(path)!r} is invalid: it is an existing file, not a folder"
        )
    try:
        probe_writable(path)
    except OSError as err:
        raise CheckpointError(
            f"{key}={str(path)!r} is invalid: a file cannot be created there "
            f"({describe_os_error(err)})"
        ) from None
