"""From a composed Hydra config to a validated run: run directory, resume, saved config.

Kept apart from the Hydra entry point so that tests and other scripts can launch runs too.
"""

from __future__ import annotations

import sys
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from torchrl_cdpp.app.algorithms import resolve_defaults
from torchrl_cdpp.app.atomic import write_text
from torchrl_cdpp.app.budget import check_task_and_budget
from torchrl_cdpp.app.bufferdump import buffer_dir, check_writable
from torchrl_cdpp.app.checkpoint import CheckpointError
from torchrl_cdpp.app.config import (
    ConfigError,
    check_algo_choice,
    check_override_values,
    config_with_current_defaults,
    validate_config,
)
from torchrl_cdpp.app.devices import resolve_device, resolve_mc_dtype
from torchrl_cdpp.app.faults import NonFiniteError
from torchrl_cdpp.app.render import configure_gl_backend
from torchrl_cdpp.app.rundir import check_run_path
from torchrl_cdpp.app.settings import first_line
from torchrl_cdpp.app.trainer import train

__all__ = [
    "RESUMABLE_KEYS",
    "check_task_and_budget",
    "config_with_current_defaults",
    "main",
    "prepare_run",
]

#: Keys that may differ from the original run's when resuming (prefixes).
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


def _override_keys(overrides: list[str]) -> list[str]:
    return [o.split("=", 1)[0].lstrip("+~") for o in overrides]


def prepare_run(
    cfg: DictConfig, output_dir: str | Path, overrides: list[str]
) -> tuple[DictConfig, Path]:
    """Validates ``cfg`` and picks the run directory; for ``resume``, merges onto the run's config.

    Resuming takes the run's saved ``config.yaml``; only :data:`RESUMABLE_KEYS` may be
    overridden on the command line with a different value (anything else would silently change
    the experiment, e.g. a different task or network shape), and those overrides are applied.

    Raises:
        ConfigError: a value is invalid or an override is incompatible with the resumed run.
    """
    if cfg.resume:
        run_dir = Path(cfg.resume).expanduser().resolve()
        saved_path = run_dir / "config.yaml"
        if not (run_dir / "checkpoints" / "last.pt").is_file() or not saved_path.is_file():
            raise ConfigError(
                f"resume={cfg.resume!r} is invalid: expected a run directory with config.yaml and "
                "checkpoints/last.pt"
            )
        check_run_path(run_dir, "resume")
        saved = _load_saved_config(saved_path)
        _resolve_auto_mc_dtype(cfg)  # the saved config records what ``auto`` picked
        for key in _override_keys(overrides):
            same = OmegaConf.select(cfg, key) == OmegaConf.select(saved, key)
            if not key.startswith(RESUMABLE_KEYS) and not same:
                raise ConfigError(
                    f"{key}={OmegaConf.select(cfg, key)!r} is invalid when resuming: the run has "
                    f"{key}={OmegaConf.select(saved, key)!r}; only {', '.join(RESUMABLE_KEYS)} may change"
                )
        merged = OmegaConf.merge(saved, {})
        OmegaConf.set_struct(merged, False)
        for key in _override_keys(overrides):
            OmegaConf.update(merged, key, OmegaConf.select(cfg, key), force_add=True)
        merged.resume = str(run_dir)
        cfg = merged
    else:
        run_dir = Path(output_dir)
    try:
        validate_config(cfg)
    except ConfigError as err:
        if not cfg.resume:
            raise
        # The resumed run's config: config.yaml with the overrides applied.
        raise ConfigError(f"resume: {str(run_dir / 'config.yaml')!r}: {err}") from err
    check_task_and_budget(cfg)  # builds nothing of the run: before its directory is written
    # config.yaml records the values the run uses (a resume on another machine keeps them).
    resolve_defaults(cfg)  # the algorithm's (CDPP: eta and beta left at null)
    _resolve_auto_mc_dtype(cfg)
    if cfg.checkpoint.save_buffer:
        check_writable(buffer_dir(cfg, run_dir), "checkpoint.buffer_dir")
    if not cfg.resume:
        check_run_path(run_dir, "hydra.run.dir")
        run_dir.mkdir(parents=True, exist_ok=True)
        write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    # A resume writes config.yaml only once the checkpoint has passed its checks (steps.restore).
    return cfg, run_dir


def _load_saved_config(path: Path) -> DictConfig:
    """A run's ``config.yaml`` on today's schema (its values are checked once merged).

    Raises:
        ConfigError: naming the file (YAML that does not parse or is not a mapping, an unknown
            key, a value of the wrong type).
    """
    from omegaconf.errors import OmegaConfBaseException
    from yaml import YAMLError

    try:
        loaded = OmegaConf.load(path)
    except (YAMLError, UnicodeDecodeError, OmegaConfBaseException, ValueError) as err:
        first = first_line(err) or type(err).__name__
        raise ConfigError(f"resume: {str(path)!r} is not valid YAML: {first}") from err
    if not isinstance(loaded, DictConfig):
        raise ConfigError(
            f"resume: {str(path)!r} is invalid: it holds a {type(loaded).__name__}, not the "
            "mapping of a run's config"
        )
    try:
        saved = config_with_current_defaults(loaded)
    except ConfigError as err:
        raise ConfigError(f"resume: {str(path)!r}: {err}") from err
    except OmegaConfBaseException as err:
        raise ConfigError(f"resume: {str(path)!r} is invalid: {first_line(err)}") from err
    return saved


def _one_line(err: BaseException) -> str:
    """An error's message on one line (the core's and the libraries' may span several)."""
    return " ".join(str(err).split()) or type(err).__name__


def _resolve_auto_mc_dtype(cfg: DictConfig) -> None:
    """Replaces ``algo.mc_dtype=auto`` by the dtype it picks on the run's device, in place.

    ``auto`` depends on the machine (bfloat16 where it has bfloat16 matrix units): a run
    resumed or evaluated elsewhere must keep the precision its first part trained with.
    """
    if OmegaConf.select(cfg, "algo.mc_dtype") != "auto":
        return
    dtype = resolve_mc_dtype("auto", resolve_device(cfg.device), log=True)
    cfg.algo.mc_dtype = str(dtype).removeprefix("torch.")


def _quiet_simulators(video: bool) -> None:
    """Choose MuJoCo's GL backend before dm_control is imported, and mute its info logs."""
    import logging
    import os

    if video:
        configure_gl_backend()
    else:
        # No pixels needed: without this, dm_control tries GLFW and warns that no display exists.
        os.environ.setdefault("MUJOCO_GL", "disable")
    logging.getLogger("absl").setLevel(logging.ERROR)


def main(cfg: DictConfig) -> dict:
    """Body of ``examples/cdpp.py``: prepare the run, then train. Bad input exits with code 2."""
    from hydra.core.hydra_config import HydraConfig

    _quiet_simulators(video=bool(cfg.logger.video))
    hydra_cfg = HydraConfig.get()
    overrides = list(hydra_cfg.overrides.task)
    try:
        check_override_values(cfg, overrides)
        if not cfg.resume:  # a resumed run's algorithm is the saved config's
            check_algo_choice(cfg, hydra_cfg.runtime.choices.get("algo"))
        cfg, run_dir = prepare_run(cfg, hydra_cfg.runtime.output_dir, overrides)
    except (ValueError, CheckpointError) as err:  # ConfigError included; nothing was built
        print(f"error: {_one_line(err)}", file=sys.stderr)
        sys.exit(2)
    print(f"run directory: {run_dir}", flush=True)
    try:
        # train() turns the core's and the environments' ValueErrors of its build phase into
        # ConfigError; a ValueError from the training itself keeps its traceback.
        summary = train(cfg, run_dir, OmegaConf.to_container(cfg, resolve=True))
    except (ConfigError, CheckpointError) as err:
        print(f"error: {_one_line(err)}", file=sys.stderr)
        sys.exit(2)
    except NonFiniteError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(3)
    print(
        f"{summary['status']}: {summary['frames']} frames in {summary['wall_time_s']:.0f} s, "
        f"last eval/return {summary['last_eval_return']:.1f}; outputs in {run_dir}",
        flush=True,
    )
    return summary
