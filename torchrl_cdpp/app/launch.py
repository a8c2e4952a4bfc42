"""From a composed Hydra config to a validated run: run directory, resume, saved config.

Kept apart from the Hydra entry point so that tests and other scripts can launch runs too.
"""

from __future__ import annotations

import os
from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from torchrl_cdpp.app.algorithms import resolve_defaults
from torchrl_cdpp.app.budget import check_task_and_budget
from torchrl_cdpp.app.bufferdump import buffer_dir, check_writable
from torchrl_cdpp.app.checkpoint import CheckpointError
from torchrl_cdpp.app.cli import INTERRUPTED_STARTING, interrupted, refuse
from torchrl_cdpp.app.faults import EnvironmentFailed, NonFiniteError
from torchrl_cdpp.app.lock import lock_run_dir
from torchrl_cdpp.app.metrics import MetricsError
from torchrl_cdpp.app.render import quiet_simulators
from torchrl_cdpp.app.rundir import (
    RUN_FILES,
    check_fresh_run_dir,
    check_logger_dir,
    check_run_path,
    load_run_config,
)
from torchrl_cdpp.app.settings import ConfigError, one_line
from torchrl_cdpp.app.trainer import train
from torchrl_cdpp.app.validation import (
    check_algo_choice,
    check_override_values,
    check_resume_overrides,
    validate_config,
)

__all__ = ["main", "prepare_run"]


def prepare_run(
    cfg: DictConfig, output_dir: str | Path, overrides: list[str], algo_choice: str | None = None
) -> tuple[DictConfig, Path, list[int]]:
    """The boundary: every check of the command line, the config and the run directory, once.

    Picks the run directory and locks it (:func:`~torchrl_cdpp.app.lock.lock_run_dir`) before
    anything is written there; then, in order: the overrides' text, the ``algo=`` preset
    (``algo_choice``) against ``algo.name``, a fresh run's folder (it must hold no run), every
    value (:func:`~torchrl_cdpp.app.validation.validate_config`), the task and the run's memory
    and cost (:func:`~torchrl_cdpp.app.budget.check_task_and_budget`), the buffer dump's folder
    and the logger's. Resuming takes the run's saved ``config.yaml`` with the command line's
    overrides applied, of which only :data:`~torchrl_cdpp.app.rundir.RESUMABLE_KEYS` may change
    a value (:func:`~torchrl_cdpp.app.validation.check_resume_overrides`). The algorithm's
    defaults are resolved into the config, which ``config.yaml`` then records. Nothing is
    written: the run's files are written once it is built (``trainer.start``).

    Returns:
        the config, the run directory and the locks' file descriptors (held until closed): the
        run directory's, and a buffer dump folder's outside it.

    Raises:
        ConfigError: a value is invalid or an override is incompatible with the resumed run.
        CheckpointError: the directory is another process's, or a fresh run's holds a run.
    """
    if cfg.resume:
        key, run_dir = "resume", Path(cfg.resume).expanduser().resolve()
        if not all((run_dir / name).is_file() for name in ("checkpoints/last.pt", "config.yaml")):
            raise ConfigError(
                f"resume={cfg.resume!r} is invalid: expected a run directory with config.yaml and "
                "checkpoints/last.pt"
            )
    else:
        key, run_dir = "hydra.run.dir", Path(output_dir)
    check_run_path(run_dir, key)
    run_dir.mkdir(parents=True, exist_ok=True)  # Hydra's, or the resumed run's: made already
    locks = [lock_run_dir(run_dir, key)]
    try:
        return _checked(cfg, run_dir, overrides, algo_choice, locks), run_dir, locks
    except BaseException:
        for fd in locks:  # a refused run leaves its folders to the next process at once
            os.close(fd)
        raise


def _checked(
    cfg: DictConfig, run_dir: Path, overrides: list[str], algo_choice: str | None, locks: list
) -> DictConfig:
    """``prepare_run``'s checks once the directory is locked; the config the run uses.

    A buffer dump's folder outside the run directory gets a lock of its own (``locks``).
    """
    check_override_values(cfg, overrides)
    if cfg.resume:
        cfg = _resumed_config(cfg, run_dir, overrides)
    else:
        check_algo_choice(cfg, algo_choice)  # a resumed run's algorithm is the saved config's
        check_fresh_run_dir(run_dir)
    try:
        validate_config(cfg)
    except ConfigError as err:
        if not cfg.resume:
            raise
        # The resumed run's config: config.yaml with the overrides applied.
        raise ConfigError(f"resume: {str(run_dir / 'config.yaml')!r}: {err}") from err
    check_task_and_budget(cfg)  # builds nothing of the run: before its directory is written
    # config.yaml records the values the run uses (a resume on another machine keeps them).
    resolve_defaults(cfg)  # the algorithm's defaults that depend on the task or the machine
    check_logger_dir(cfg, run_dir)
    if cfg.checkpoint.save_buffer:
        key, directory = "checkpoint.buffer_dir", buffer_dir(cfg, run_dir)
        if not directory.resolve().is_relative_to(run_dir.resolve()):  # no other run's lock
            check_writable(directory, key)  # before its folder and its lock are made
            directory.mkdir(parents=True, exist_ok=True)
            locks.append(lock_run_dir(directory, key))
        # Once locked (no other run dumps there now): a fresh run's folder holds no dump either.
        check_writable(directory, key, fresh=not cfg.resume)
    return cfg


def _resumed_config(cfg: DictConfig, run_dir: Path, overrides: list[str]) -> DictConfig:
    """The run's saved ``config.yaml`` with the command line's overrides applied, checked."""
    saved = load_run_config(run_dir / "config.yaml", "resume")
    keys = [override.split("=", 1)[0].lstrip("+~") for override in overrides]
    resumed = OmegaConf.merge(saved, {})
    OmegaConf.set_struct(resumed, False)
    for key in keys:
        try:
            OmegaConf.update(resumed, key, OmegaConf.select(cfg, key), force_add=True)
        except OmegaConfBaseException:  # another schema's group (algo=td3 on a CDPP run)
            check_resume_overrides(saved, cfg, [key])  # refuses it by name
            raise
    # A value left to the algorithm (auto, null) resolves as the run's first part's did.
    resolve_defaults(resumed)
    check_resume_overrides(saved, resumed, keys)
    resumed.resume = str(run_dir)
    return resumed


def _interrupted(run_dir: Path | None) -> str:
    """What a Ctrl-C left in ``run_dir`` (None: before it was prepared), and what to do next."""
    if run_dir is None:
        return INTERRUPTED_STARTING
    if (run_dir / "checkpoints" / "last.pt").is_file():
        return f"interrupted (SIGINT); resume={run_dir} continues from its last checkpoint"
    if any((run_dir / name).exists() for name in RUN_FILES):
        return (
            f"interrupted (SIGINT) before the first checkpoint; {run_dir} has nothing to resume: "
            "delete it to start again"
        )
    return INTERRUPTED_STARTING


def _end_refused(err: BaseException, refusable: tuple, run_dir: Path | None, hydra_cfg) -> None:
    """Ends the run on one line for a Ctrl-C or a ``refusable`` error; returns for any other.

    A Ctrl-C (or what a library it interrupted part-way raised instead) exits 2 saying what it
    left in ``run_dir`` (:func:`_interrupted`); in a multirun, the whole sweep stops. A run
    that diverged exits 3, a refused one 2.
    """
    from hydra.types import RunMode

    if isinstance(err, KeyboardInterrupt) or interrupted():
        if hydra_cfg.mode == RunMode.MULTIRUN:
            raise KeyboardInterrupt  # run_hydra's one line; the jobs after it do not start
        refuse(_interrupted(run_dir), 2, hydra_cfg)
    if isinstance(err, NonFiniteError):
        refuse(str(err), 3, hydra_cfg)
    if isinstance(err, refusable):
        refuse(one_line(err), 2, hydra_cfg)


def main(cfg: DictConfig) -> dict:
    """Body of ``examples/cdpp.py``: prepare the run, then train. Bad input exits with code 2."""
    from hydra.core.hydra_config import HydraConfig

    quiet_simulators(video=bool(cfg.logger.video))
    hydra_cfg = HydraConfig.get()
    overrides = list(hydra_cfg.overrides.task)
    algo_choice = hydra_cfg.runtime.choices.get("algo")
    try:
        cfg, run_dir, locks = prepare_run(cfg, hydra_cfg.runtime.output_dir, overrides, algo_choice)
    except (KeyboardInterrupt, Exception) as err:  # prepare_run writes nothing
        _end_refused(err, (ValueError, CheckpointError), None, hydra_cfg)  # ConfigError included
        raise
    try:
        print(f"run directory: {run_dir}", flush=True)
        # train() turns the core's and the environments' ValueErrors of its build phase into
        # ConfigError; a ValueError from the training itself keeps its traceback.
        summary = train(cfg, run_dir)
    except (KeyboardInterrupt, Exception) as err:
        # A Ctrl-C while starting, or a second one (the loop stops on the first).
        refusable = (ConfigError, CheckpointError, MetricsError, EnvironmentFailed)
        _end_refused(err, refusable, run_dir, hydra_cfg)
        raise
    finally:
        for fd in locks:
            os.close(fd)
    print(
        f"{summary['status']}: {summary['frames']} frames in {summary['wall_time_s']:.0f} s, "
        f"last eval/return {summary['last_eval_return']:.1f}; outputs in {run_dir}",
        flush=True,
    )
    return summary
