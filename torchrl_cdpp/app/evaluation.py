"""Scoring a policy: deterministic episodes, during training or from a saved checkpoint.

:func:`evaluate` runs the episodes; :class:`Evaluator` is a run's evaluation (the trainer's
evaluate step), with the diagnostics; :func:`evaluate_checkpoint` rebuilds an agent from its
checkpoint first (``examples/evaluate.py``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig
from omegaconf.errors import OmegaConfBaseException

from torchrl_cdpp.app.agents import make_agent
from torchrl_cdpp.app.atomic import WRITE_FAILURES, describe_os_error, probe_writable
from torchrl_cdpp.app.budget import check_task_and_budget
from torchrl_cdpp.app.checkpoint import CHECKPOINT_VERSION, CheckpointError, load_checkpoint
from torchrl_cdpp.app.config import structured_config
from torchrl_cdpp.app.devices import resolve_device
from torchrl_cdpp.app.diagnostics import Probe
from torchrl_cdpp.app.envs import env_from_config
from torchrl_cdpp.app.render import quiet_simulators
from torchrl_cdpp.app.rundir import (
    check_checkpoint,
    check_saved_config,
    load_run_config,
    restore_agent,
)
from torchrl_cdpp.app.settings import ConfigError, one_line
from torchrl_cdpp.app.validation import (
    check_override_values,
    validate_config,
    validate_evaluate_config,
)
from torchrl_cdpp.app.video import record_episode
from torchrl_cdpp.sampling import action_bounds

__all__ = [
    "EvaluationStopped",
    "Evaluator",
    "checkpoint_config",
    "evaluate",
    "evaluate_checkpoint",
    "main",
]


class EvaluationStopped(Exception):
    """A stop was requested (SIGTERM, SIGINT) while the evaluation's episodes ran."""


@torch.no_grad()
def evaluate(env, policy, num_episodes: int, max_steps: int, *, stop=None):
    """``(returns, rollouts)`` of ``num_episodes`` deterministic episodes
    (``ExplorationType.DETERMINISTIC``): the return of each, and each episode itself (for the
    diagnostics).

    Each episode ends at the task's own end or after ``max_steps`` steps
    (``logger.eval_max_steps``), whichever comes first.

    Raises:
        EvaluationStopped: ``stop`` (polled at every step) became truthy: a stop request is
            honoured within a step, not after the episodes.
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    def poll(*_) -> None:
        if stop:
            raise EvaluationStopped

    returns, rollouts = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(num_episodes):
            rollout = env.rollout(
                max_steps,
                policy,
                callback=poll if stop is not None else None,
                break_when_any_done=True,
            )
            returns.append(rollout["next", "reward"].sum().item())
            rollouts.append(rollout)
    return returns, rollouts


class Evaluator:
    """A run's evaluations: ``logger.eval_episodes`` deterministic episodes on an env of their
    own, and the diagnostics of :class:`~torchrl_cdpp.app.diagnostics.Probe` when asked.

    Args:
        cfg: the run's config.
        env: the evaluation's environment (seeded apart from the training's).
        device: the learner's device, where the diagnostics compute.
    """

    def __init__(self, cfg, env, device: torch.device) -> None:
        self.env = env
        self.episodes, self.max_steps = cfg.logger.eval_episodes, cfg.logger.eval_max_steps
        low, high = action_bounds(env.action_spec)
        value_scale = float(cfg.env.reward_scale)
        self.probe = Probe(cfg.algo.gamma, value_scale, cfg.seed, low.to(device), high.to(device))

    def __call__(self, agent, buffer, *, diagnose: bool, stop=None) -> dict[str, float]:
        """The ``eval/`` log of one evaluation, and its ``diag/`` log with ``diagnose``.

        Raises:
            EvaluationStopped: ``stop`` became truthy during the episodes.
        """
        returns, rollouts = evaluate(
            self.env,
            agent.eval_policy,
            self.episodes,
            max_steps=self.max_steps,
            stop=stop,
        )
        log = {"eval/return": float(np.mean(returns)), "eval/return_std": float(np.std(returns))}
        if diagnose:
            log.update(self.probe(agent, rollouts, buffer))
        return log


def checkpoint_config(state: dict, path: Path, device: str) -> DictConfig:
    """The config a checkpoint trained with, checked as a run's is before it starts.

    On its schemas (:func:`~torchrl_cdpp.app.config.structured_config`), with the evaluation's
    ``device`` and no compilation (what the evaluation runs with), then
    :func:`~torchrl_cdpp.app.validation.validate_config` and
    :func:`~torchrl_cdpp.app.budget.check_task_and_budget`, as ``prepare_run`` does.

    Raises:
        CheckpointError: naming the checkpoint and the invalid key.
    """
    try:
        cfg = structured_config(state["config"])
        cfg.device, cfg.compile, cfg.cudagraphs = device, False, False
        validate_config(cfg)
        check_task_and_budget(cfg, training=False)  # no buffer, no update: the networks
    except (ConfigError, OmegaConfBaseException) as err:
        raise CheckpointError(
            f"checkpoint {str(path)!r}: its 'config' is invalid: {one_line(err)}"
        ) from err
    return cfg


def _check_run_config(state: dict, path: Path) -> None:
    """The run's ``config.yaml`` beside ``checkpoints/``, if any, says what the checkpoint trained.

    The evaluation builds the agent from the checkpoint's own config; a ``config.yaml`` that
    says otherwise (edited since) is refused by name rather than left to mislead whoever reads
    the run.

    Raises:
        CheckpointError: naming ``config.yaml`` and the first key that differs.
    """
    run_config = path.parent.parent / "config.yaml"
    if path.parent.name != "checkpoints" or not run_config.is_file():
        return
    try:
        beside = load_run_config(run_config, "checkpoint")
    except ConfigError as err:
        raise CheckpointError(str(err)) from err
    check_saved_config(state["config"], beside, path, source=str(run_config))


def evaluate_checkpoint(
    checkpoint_path: str | Path,
    *,
    episodes: int = 5,
    seed: int = 12345,
    device: str = "cpu",
    video_path: str | Path | None = None,
) -> dict:
    """Returns ``{"returns": [...], "mean": m, "std": s, "frames": n, "video": path | None}``."""
    path = Path(checkpoint_path)
    state = check_checkpoint(load_checkpoint(path), path, CHECKPOINT_VERSION)
    _check_run_config(state, path)
    cfg = checkpoint_config(state, path, device)
    env = env_from_config(cfg, seed)
    n_obs = env.observation_spec["observation"].shape[-1]
    agent = make_agent(cfg, n_obs, env.action_spec, resolve_device(device))
    restore_agent(agent, state["agent"], path, cfg, "its own config")
    returns, _ = evaluate(env, agent.eval_policy, episodes, cfg.logger.eval_max_steps)
    video = None
    if video_path is not None:
        video = record_episode(cfg, agent.eval_policy, video_path, seed=seed)
    return {
        "returns": returns,
        "mean": float(np.mean(returns)),
        "std": float(np.std(returns)),
        "frames": int(state["frames"]),
        "video": video,
    }


def main(cfg) -> dict:
    """Body of ``examples/evaluate.py``; bad input exits with code 2 and a one-line message."""
    if quiet_simulators(video=bool(cfg.video)) is None and cfg.video:
        print("no video: no headless OpenGL backend (EGL or OSMesa) renders here", file=sys.stderr)
    from hydra.core.hydra_config import HydraConfig

    video_path = None
    try:
        if HydraConfig.initialized():  # examples/evaluate.py: the command line's text
            check_override_values(cfg, HydraConfig.get().overrides.task)
        validate_evaluate_config(cfg)
        ckpt = Path(cfg.checkpoint).expanduser().resolve()
        if cfg.video:
            video_path = Path(cfg.video_path or ckpt.parent.parent / "videos" / "evaluate.mp4")
            try:  # before the episodes: a read-only mount, a file where the folder goes
                probe_writable(video_path.parent)
            except OSError as err:
                raise ConfigError(
                    f"video_path={str(video_path)!r} is invalid: no file can be created in its "
                    f"folder: {describe_os_error(err)}"
                ) from None
        result = evaluate_checkpoint(
            ckpt, episodes=cfg.episodes, seed=cfg.seed, device=cfg.device, video_path=video_path
        )
    except (ConfigError, CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except OSError as err:  # the video's own write: a full disk
        if video_path is None or err.errno not in WRITE_FAILURES:
            raise
        print(
            f"error: video_path={str(video_path)!r} could not be written: {describe_os_error(err)}",
            file=sys.stderr,
        )
        sys.exit(2)
    print(
        f"checkpoint at {result['frames']} frames: return {result['mean']:.1f} +- {result['std']:.1f} "
        f"over {cfg.episodes} deterministic episodes"
    )
    if result["video"] is not None:
        print(f"video: {result['video']}")
    return result
