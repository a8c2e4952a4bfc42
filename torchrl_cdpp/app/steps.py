"""The named steps of the training loop: restore, collect, update, evaluate, log, checkpoint.

:func:`torchrl_cdpp.app.trainer.train` runs them in that order. They share one :class:`Run`:
the config, what learns and what the loop carries from one batch to the next (frame counter,
schedules, the diagnostics' probe states). Each step is a function of the run.

The order of the work, and so of the random numbers drawn, is the one a run has always had:
``tests/app/test_behaviour.py`` checks that short runs log bit-identical metrics.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict, TensorDictBase
from torchrl import timeit
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase, RewardScaling

from torchrl_cdpp.app import evaluation
from torchrl_cdpp.app.agents import Agent, make_agent
from torchrl_cdpp.app.algorithms import UpdateCheck
from torchrl_cdpp.app.atomic import crash_point, describe_os_error
from torchrl_cdpp.app.bufferdump import (
    STORED_EXTRAS,
    Layout,
    buffer_dir,
    check_dump,
    dump_folder,
    load_buffer,
    prune_dumps,
    save_buffer,
)
from torchrl_cdpp.app.checkpoint import (
    CHECKPOINT_VERSION,
    CheckpointError,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from torchrl_cdpp.app.collectors import make_collector
from torchrl_cdpp.app.devices import resolve_device, seed_everything
from torchrl_cdpp.app.diagnostics import (
    action_landscape,
    landscape_noise,
    overestimation,
    policy_shift,
)
from torchrl_cdpp.app.envs import env_from_config
from torchrl_cdpp.app.faults import EnvironmentFailed, NonFiniteError, first_non_finite
from torchrl_cdpp.app.metrics import MetricsWriter, make_torchrl_logger
from torchrl_cdpp.app.rundir import (
    check_checkpoint,
    check_counters,
    check_metrics,
    check_saved_config,
    commit_start,
    metrics_size,
    restore_agent,
    write_status,
)
from torchrl_cdpp.app.schedule import Schedule, count_updates, refill_until, updates_for_batch
from torchrl_cdpp.app.settings import ConfigError, one_line
from torchrl_cdpp.sampling import action_bounds

__all__ = [
    "CHECKPOINT_VERSION",
    "PHASES",
    "Batch",
    "Run",
    "checkpoint",
    "checkpoint_due",
    "close",
    "collect",
    "evaluate",
    "evaluation_due",
    "finish_update_check",
    "log",
    "make_replay_buffer",
    "mean_over_updates",
    "owed_evaluation",
    "restore",
    "save",
    "say",
    "stored_layout",
    "update",
    "write_run_status",
]

#: The phases timed with TorchRL's ``timeit`` and logged as ``time/<phase>``.
PHASES = ("restore", "collect", "update", "evaluate", "log", "checkpoint")


@dataclass
class Run:
    """One training run: its config, what learns, and the loop's state between batches."""

    cfg: Any
    run_dir: Path
    config_dict: dict
    device: torch.device
    eval_env: EnvBase
    agent: Agent
    buffer: TensorDictReplayBuffer
    learning_starts: int  # updates begin after this frame (later on a resume without a buffer)
    frames: int = 0
    wandb_id: str | None = None
    update_check: UpdateCheck = field(default_factory=UpdateCheck)
    collector: Any = None
    logger: Any = None
    metrics: MetricsWriter | None = None
    bar: Any = None
    next_eval: int = 0
    next_ckpt: int = 0
    # Updates owed and not yet run: the fraction of one (utd_ratio < 1), plus, after a stop
    # between two updates, the batch's remaining ones (saved in the checkpoint).
    pending_updates: float = 0.0
    stop: Any = None  # truthy once the run is asked to stop (faults.GracefulStop)
    last_eval: float = math.nan
    probe: TensorDictBase | None = None  # fixed replay states for diag/policy_shift
    probe_actions: torch.Tensor | None = None
    probe_noise: torch.Tensor | None = None  # the landscape probe's fixed perturbations
    status: str = "finished"
    eval_pending: bool = False  # an evaluation a stop cut short, owed at run.frames
    start: float = 0.0  # time.perf_counter() when the loop began
    tic: float = 0.0  # when, and at which frame, the last time/fps was measured
    tic_frames: int = 0

    @property
    def total(self) -> int:
        return self.cfg.collector.total_frames

    @property
    def ckpt_path(self) -> Path:
        return self.run_dir / "checkpoints" / "last.pt"

    @property
    def buffer_dir(self) -> Path:
        return buffer_dir(self.cfg, self.run_dir)


@dataclass
class Batch:
    """A collected batch, flattened, as stored; the policy's diagnostics of it apart."""

    data: TensorDictBase
    policy_diagnostics: dict[str, torch.Tensor]


def make_replay_buffer(cfg, device: torch.device) -> TensorDictReplayBuffer:
    """The replay buffer; with ``env.reward_scale`` != 1 its samples carry scaled rewards.

    The scaling is a transform applied when sampling (TorchRL's :class:`RewardScaling` on
    ``("next", "reward")``): the stored data, and buffer dumps, stay in the task's units.
    """
    scale = float(cfg.env.reward_scale)
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(cfg.replay_buffer.size, device=device),
        batch_size=cfg.optim.batch_size,
        transform=None
        if scale == 1.0
        else RewardScaling(loc=0.0, scale=scale, in_keys=[("next", "reward")]),
    )


def restore(cfg, run_dir: Path, config_dict: dict) -> Run:
    """The run at its start: built from ``cfg``, and at its last checkpoint with ``cfg.resume``.

    Seeds, the evaluation env (which also gives the specs), the agent and the replay buffer;
    then, when resuming, the checkpoint's state (:func:`_load`); then compilation, the
    collector, the loggers and the progress bar.

    A resume checks the run directory first (:func:`_check_resume`: the checkpoint, the metrics,
    the buffer dump), then the checkpoint's agent against the agent built from the config, and
    loads the buffer dump; only then does it write (``metrics.csv`` trimmed, ``config.yaml``
    updated). A refused resume raises :class:`CheckpointError` with the run directory unchanged.
    """
    device = resolve_device(cfg.device)
    checkpoint, missing = _check_resume(cfg, run_dir) if cfg.resume else (None, None)
    seed_everything(cfg.seed)
    eval_env = env_from_config(cfg, seed=cfg.seed + 10_000)
    n_obs = eval_env.observation_spec["observation"].shape[-1]
    agent = make_agent(cfg, n_obs, eval_env.action_spec, device)
    buffer = make_replay_buffer(cfg, device)
    learning_starts = cfg.collector.init_random_frames
    run = Run(cfg, run_dir, config_dict, device, eval_env, agent, buffer, learning_starts)
    run.update_check = agent.algorithm.update_check(cfg.algo)
    if checkpoint is not None:
        restore_agent(agent, checkpoint["agent"], run.ckpt_path, cfg)
        if missing is None:
            dump = dump_folder(run.buffer_dir, checkpoint["frames"])
            load_buffer(run.buffer, dump, stored_layout(eval_env, agent, device))
        _load(run, checkpoint, missing)
        _check_the_rest_learns(run)
    if cfg.compile:
        agent.compile(cudagraphs=cfg.cudagraphs, backend=cfg.compile_backend)
    run.collector = make_collector(
        cfg,
        agent.exploration_policy,
        seed=cfg.seed + run.frames,
        total_frames=max(run.total - run.frames, 1),
        init_random_frames=max(cfg.collector.init_random_frames - run.frames, 0),
        policy_device=device,
    )
    run.logger = make_torchrl_logger(cfg, run_dir, config_dict, run_id=run.wandb_id)
    # Every check passed and every logger is open: only now is the run directory written.
    metrics_bytes = None if checkpoint is None else checkpoint["metrics_bytes"]
    try:
        commit_start(run_dir, OmegaConf.to_yaml(cfg, resolve=True), metrics_bytes)
    except OSError as err:  # each write is atomic: the previous file stays whole
        raise CheckpointError(
            f"run directory {str(run_dir)!r} could not be written: {describe_os_error(err)}; "
            "its files are as they were"
        ) from err
    if checkpoint is not None and cfg.checkpoint.save_buffer:
        prune_dumps(run.buffer_dir, keep=run.frames)  # what a killed save left
    run.metrics = MetricsWriter(run_dir / "metrics.csv", logger=run.logger)
    write_run_status(run, "running")
    run.next_eval = (run.frames // cfg.logger.eval_iter + 1) * cfg.logger.eval_iter
    run.next_ckpt = (run.frames // cfg.checkpoint.interval + 1) * cfg.checkpoint.interval
    run.start = run.tic = time.perf_counter()
    run.tic_frames = run.frames
    run.bar = _progress_bar(run)
    return run


def _check_the_rest_learns(run: Run) -> None:
    """A resume, like a fresh run, must still make a gradient update; refused by name otherwise.

    Raises:
        ConfigError: ``collector.total_frames`` is not past the checkpoint, or the batches left
            never learn (too few frames to refill the replay buffer with a batch).
    """
    cfg = run.cfg
    if run.total <= run.frames:
        raise ConfigError(
            f"collector.total_frames={run.total} is invalid when resuming: the checkpoint is at "
            f"frame {run.frames} already; give a larger collector.total_frames to continue"
        )
    made = count_updates(
        Schedule.of(cfg),
        start=run.frames,
        end=run.total,
        learning_starts=run.learning_starts,
        buffered=len(run.buffer),
        pending=run.pending_updates,
        at_least=1,
    )
    if made == 0:
        raise ConfigError(
            f"collector.total_frames={run.total} is invalid when resuming: the rest of the run "
            f"(frames {run.frames} to {run.total}) makes no gradient update, as the replay buffer "
            f"({len(run.buffer)} transitions) would not hold optim.batch_size="
            f"{cfg.optim.batch_size} before the end; give a larger collector.total_frames"
        )


def write_run_status(run: Run, status: str, reason: str | None = None) -> None:
    """``status.json`` with the run's frames, its updates and an uninterrupted run's."""
    cfg = run.cfg
    expected = count_updates(
        Schedule.of(cfg),
        start=0,
        end=run.frames,
        learning_starts=cfg.collector.init_random_frames,
    )
    write_status(
        run.run_dir,
        status,
        frames=run.frames,
        updates=run.agent.num_updates,
        expected_updates=expected,
        reason=reason,
    )


def stored_layout(env: EnvBase, agent: Agent, device: torch.device) -> Layout:
    """What the run stores per transition: the env's entries, the policy's, the collector's.

    One forward of the exploration policy on the env's fake data, with the RNG states put back
    after it, so that the run draws the random numbers it would without it.
    """
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices), torch.no_grad():
        data = agent.exploration_policy(env.fake_tensordict().to(device))
    data, _ = agent.without_policy_diagnostics(data)  # as collect stores it
    layout = {
        (k,) if isinstance(k, str) else tuple(k): (v.dtype, tuple(v.shape))
        for k, v in data.items(include_nested=True, leaves_only=True)
    }
    return {**layout, **STORED_EXTRAS}


def _check_resume(cfg, run_dir: Path) -> tuple[dict, str | None]:
    """The checked checkpoint of the run to resume, and why its buffer dump is not restored.

    Reads only: ``checkpoints/last.pt`` (entries, types, RNG states, finite values; the task and
    algorithm it trained on against ``config.yaml``'s), ``metrics.csv`` and the buffer dump
    (refused by name if it is in TorchRL's pickling format). ``None`` for the reason: the dump
    is the checkpoint's own and is restored.

    Raises:
        CheckpointError: the first problem, naming the file and the entry.
    """
    path = run_dir / "checkpoints" / "last.pt"
    checkpoint = check_checkpoint(load_checkpoint(path), path, CHECKPOINT_VERSION)
    check_saved_config(checkpoint["config"], cfg, path)
    check_counters(checkpoint, cfg, path)
    # The rows the resume keeps: those the checkpoint had (what came after is cut).
    checkpoint["metrics_bytes"] = metrics_size(run_dir / "metrics.csv", checkpoint)
    check_metrics(run_dir / "metrics.csv", checkpoint["metrics_bytes"])
    if not checkpoint.get("buffer_saved"):
        return checkpoint, "the replay buffer was not saved (checkpoint.save_buffer=false)"
    if not cfg.checkpoint.save_buffer:  # the way around a dump that cannot be restored
        return checkpoint, "the buffer dump is not restored (checkpoint.save_buffer=false)"
    return checkpoint, check_dump(buffer_dir(cfg, run_dir), checkpoint["frames"])


def _load(run: Run, checkpoint: dict, missing: str | None) -> None:
    """The checkpoint's frames, RNG states and pending updates (the agent and buffer are restored).

    ``missing``: why the replay buffer was not restored (``None``: it was); learning then waits
    until the current policy has refilled part of it.
    """
    cfg = run.cfg
    run.frames = int(checkpoint["frames"])
    set_rng_state(checkpoint["rng"])
    run.wandb_id = checkpoint.get("wandb_id")
    run.update_check.done = bool(checkpoint.get("update_check_done"))  # once per run
    run.pending_updates = float(checkpoint.get("pending_updates", 0.0))
    run.eval_pending = bool(checkpoint.get("eval_pending", False))
    if missing is None:
        return
    run.learning_starts = refill_until(
        Schedule.of(cfg),
        frames=run.frames,
        total=run.total,
        init_random_frames=cfg.collector.init_random_frames,
    )
    print(
        f"note: {missing}; refilling the replay buffer with the current policy until "
        f"frame {run.learning_starts} before updates resume",
        flush=True,
    )


def _progress_bar(run: Run):
    """A tqdm bar for terminals; logs of background runs get the one-line eval reports only."""
    from tqdm.auto import tqdm

    return tqdm(
        total=run.total,
        initial=run.frames,
        unit="frames",
        dynamic_ncols=True,
        mininterval=2.0,
        disable=not sys.stderr.isatty(),
    )


def collect(run: Run, batches: Iterator[TensorDictBase]) -> Batch | None:
    """The collector's next batch, stored in the replay buffer; ``None`` once the run is done.

    Counts the frames, takes the exploration policy's sampling entropy out of the data (a
    diagnostic, not replay data; random warm-up frames carry none) and advances the
    exploration module's annealing, if it has one.
    """
    try:
        data = next(batches, None)
    except Exception as err:  # noqa: BLE001 - the simulator's or a dead worker's, whatever it is
        save(run)  # everything up to the last stored batch, for a resume
        error = EnvironmentFailed(
            f"the environment failed while collecting after frame {run.frames} "
            f"(env.name={run.cfg.env.name}: {one_line(err, named=True)}); the run "
            f"has a checkpoint at frame {run.frames}: resume={run.run_dir}"
        )
        write_run_status(run, "stopped", reason=str(error))
        raise error from err
    if data is None or run.frames >= run.total:
        return None
    data = data.reshape(-1)
    from_policy = run.frames >= run.cfg.collector.init_random_frames
    run.frames += data.numel()
    _check_env_values(run, data)
    data, found = run.agent.without_policy_diagnostics(data)
    # Random warm-up frames carry none; on the learner's device, beside the loss's diagnostics.
    diagnostics = (
        {name: v.mean().to(run.device) for name, v in found.items()} if from_policy else {}
    )
    run.buffer.extend(data.to(run.device))
    step_schedule = getattr(run.agent.exploration_policy[-1], "step", None)
    if step_schedule is not None:  # the annealing hook of exploration modules
        step_schedule(data.numel())
    return Batch(data, diagnostics)


#: What the environment gives, checked in every batch before it is stored.
_ENV_ENTRIES = (("next", "observation"), ("next", "reward"))


def _check_env_values(run: Run, data: TensorDictBase) -> None:
    """Stops the run by name when the environment itself returned NaN or infinity.

    Such values would reach the losses and read as a divergence of the training.

    Raises:
        NonFiniteError: naming the entry, the frame and ``env.name``.
    """
    bad = first_non_finite(
        {key[-1]: data.get(key) for key in _ENV_ENTRIES if key in data.keys(True)}
    )
    if bad is None:
        return
    error = NonFiniteError(
        f"the environment returned a non-finite {bad} in the batch ending at frame {run.frames} "
        f"(env.name={run.cfg.env.name}): the task's values, not the training's; the batch was "
        "not stored"
    )
    write_run_status(run, "diverged", reason=str(error))
    raise error


def mean_over_updates(outputs: list[TensorDictBase]) -> TensorDict:
    """Each entry's mean over the updates that returned it (all its elements, stacked).

    With a policy delay (TD3) the critic-only updates return no actor terms: ``torch.stack`` of
    the outputs would fail on their different keys, and zeros in their place would bias the
    actor's means. An entry that every update returned gets the mean of stacking them all.
    """
    keys = dict.fromkeys(key for out in outputs for key in out.keys(True, True))
    means = {}
    for key in keys:
        values = [out.get(key) for out in outputs if key in out.keys(True, True)]
        means[key] = torch.stack(values).mean()
    return TensorDict(means, [])


def update(run: Run, batch: Batch) -> dict:
    """``optim.utd_ratio`` updates per new frame once learning has started; the ``train/`` log.

    The log holds the batch's finished episodes' return and sampling entropy, then the means of
    the loss terms and diagnostics over this batch's updates, then ``time/fps``. New weights
    go to the collector's workers; a non-finite value stops the run (:func:`_check_finite`).
    """
    cfg = run.cfg
    train_log = {}
    done = batch.data["next", "done"].squeeze(-1)
    returns = batch.data["next", "episode_reward"].squeeze(-1)[done]
    if returns.numel():
        train_log["train/return"] = returns.mean()
    for name, value in batch.policy_diagnostics.items():
        train_log[f"train/{name}"] = value
    n_updates, run.pending_updates = updates_for_batch(
        run.pending_updates,
        frames=run.frames,
        learning_starts=run.learning_starts,
        buffered=len(run.buffer),
        batch_size=cfg.optim.batch_size,
        owed=cfg.optim.utd_ratio * batch.data.numel(),
    )
    losses = []
    for _ in range(n_updates):
        if run.stop:  # a stop request: the rest are saved with the checkpoint
            run.pending_updates += n_updates - len(losses)
            break
        losses.append(run.agent.update(run.buffer.sample()))
    if losses:
        # Workers of the multi-process kinds get the new weights (a no-op in-process).
        run.collector.update_policy_weights_()
        # One host sync per batch rather than one per update.
        mean = mean_over_updates(losses)
        train_log.update(_update_log(run, mean))
        _check_finite(run, train_log)
        say(run.update_check.observe(len(losses), train_log))
    now = time.perf_counter()
    train_log["time/fps"] = (run.frames - run.tic_frames) / max(now - run.tic, 1e-9)
    run.tic, run.tic_frames = now, run.frames
    return train_log


def _update_log(run: Run, mean: TensorDictBase) -> dict:
    """The logged means of the updates' outputs (TD3's critic-only updates: no loss_actor)."""
    agent, reward_scale = run.agent, float(run.cfg.env.reward_scale)
    out = {"train/loss_value": agent.critic_loss(mean)}
    if "loss_actor" in mean.keys():
        out["train/loss_actor"] = mean["loss_actor"]
    # Values compare with returns in the task's units; the algorithm's own metrics stay in the
    # critic's, where its temperatures act on them.
    for key in ("pred_value", "target_value"):
        if key in mean.keys():
            out[f"train/{key}"] = mean[key] / reward_scale
    metrics = agent.algorithm.update_metrics(mean, agent.exploration_policy)
    out.update({f"train/{name}": value for name, value in metrics.items()})
    return out


def _check_finite(run: Run, train_log: dict) -> None:
    """Saves ``nonfinite.pt`` and raises :class:`NonFiniteError` if a loss or weight is not finite."""
    named = {k: v for k, v in train_log.items() if k.startswith("train/")}
    named |= {f"parameter {k}": v for k, v in run.agent.loss.named_parameters()}
    bad = first_non_finite(named)
    if bad is not None:
        path = run.ckpt_path.parent / "nonfinite.pt"
        save(run, path)
        error = NonFiniteError(
            f"{bad} is not finite at frame {run.frames} (a diagnostic checkpoint is in "
            f"{path}; consider optim.max_grad_norm or smaller learning rates)"
        )
        write_run_status(run, "diverged", reason=str(error))
        raise error


def evaluation_due(run: Run) -> bool:
    """Every ``logger.eval_iter`` frames, and at the end of the run."""
    return run.frames >= run.next_eval or run.frames >= run.total


def evaluate(run: Run) -> dict:
    """The ``eval/`` and ``diag/`` log of an evaluation (when :func:`evaluation_due`).

    Deterministic episodes on the evaluation env; once learning has started, also the
    diagnostics: overestimation on those episodes, and, on fixed replay states drawn at the
    first evaluation, the policy's shift and the action landscape of the online critic
    (``diag/action_grad_norm``, ``diag/local_curvature``; every algorithm logs them).

    A stop request during the episodes ends them at once: the log is empty and the evaluation
    is owed (``run.eval_pending``, saved with the checkpoint); a resume runs it first
    (:func:`owed_evaluation`).
    """
    run.next_eval += run.cfg.logger.eval_iter
    return _evaluation_log(run)


def owed_evaluation(run: Run) -> None:
    """The evaluation a stop cut short, run and logged at its frame before the loop goes on."""
    if not run.eval_pending:
        return
    eval_log = _evaluation_log(run)
    if eval_log:
        run.metrics.log(eval_log, step=run.frames)
        say(f"frames={run.frames} eval/return={run.last_eval:.1f} (the evaluation owed)")


def _evaluation_log(run: Run) -> dict:
    cfg = run.cfg
    try:
        returns, rollouts = evaluation.evaluate(
            run.eval_env,
            run.agent.eval_policy,
            cfg.logger.eval_episodes,
            max_steps=cfg.logger.eval_max_steps,
            return_rollouts=True,
            stop=run.stop,
        )
    except evaluation.EvaluationStopped:
        run.eval_pending = True
        return {}
    run.eval_pending = False
    run.last_eval = float(np.mean(returns))
    eval_log = {"eval/return": run.last_eval, "eval/return_std": float(np.std(returns))}
    if run.frames > run.learning_starts:
        eval_log["diag/overestimation"] = overestimation(
            run.agent, rollouts, cfg.algo.gamma, value_scale=float(cfg.env.reward_scale)
        )
        if run.probe is None:
            # Indexing, not sample(256): the buffer's own batch size is the training one.
            index = torch.randint(len(run.buffer), (256,))
            run.probe = run.buffer[index].select("observation").clone()
        shift, run.probe_actions = policy_shift(run.agent.eval_policy, run.probe, run.probe_actions)
        if not math.isnan(shift):
            eval_log["diag/policy_shift"] = shift
        if run.probe_noise is None:
            num_states, action_dim = run.probe_actions.shape
            run.probe_noise = landscape_noise(num_states, action_dim, cfg.seed, run.device)
        low, high = action_bounds(run.eval_env.action_spec)
        grad_norm, curvature = action_landscape(
            run.agent.critic_value,
            run.probe,
            run.probe_actions,
            run.probe_noise,
            low.to(run.device),
            high.to(run.device),
            value_scale=float(cfg.env.reward_scale),
        )
        eval_log["diag/action_grad_norm"] = grad_norm
        eval_log["diag/local_curvature"] = curvature
    return eval_log


def log(run: Run, batch: Batch, train_log: dict, eval_log: dict) -> None:
    """Writes the batch's rows to ``metrics.csv`` (and the TorchRL logger), reports progress.

    Rows: ``train/`` and ``time/`` first, then ``eval/`` and ``diag/``. ``time/<phase>`` is
    the seconds spent in each of :data:`PHASES` that ran since the previous batch's rows
    (TorchRL's ``timeit``, reset here; this batch's log and checkpoint count in the next rows).
    """
    times = timeit.todict(percall=False, prefix="time")
    timeit.erase()
    for phase in PHASES:
        if times.get(f"time/{phase}", 0.0) > 0.0:  # 0: the phase did not run since
            train_log[f"time/{phase}"] = times[f"time/{phase}"]
    run.metrics.log(train_log, step=run.frames)
    fps = train_log["time/fps"]
    if eval_log:
        run.metrics.log(eval_log, step=run.frames)
        say(f"frames={run.frames} eval/return={run.last_eval:.1f} fps={fps:.0f}")
    run.bar.update(batch.data.numel())
    run.bar.set_postfix(fps=f"{fps:.0f}", eval_return=f"{run.last_eval:.1f}")


def checkpoint_due(run: Run) -> bool:
    """Every ``checkpoint.interval`` frames (and the loop saves once more at its end)."""
    return run.frames >= run.next_ckpt


def checkpoint(run: Run) -> None:
    """Saves ``checkpoints/last.pt`` (when :func:`checkpoint_due`)."""
    run.next_ckpt += run.cfg.checkpoint.interval
    save(run)


def save(run: Run, path: Path | None = None) -> None:
    """A checkpoint at ``path`` (default ``checkpoints/last.pt``, with the buffer dump if asked).

    One commit: the buffer dump's new generation is written first, beside the previous one;
    then ``last.pt``, which names the frame of its dump and the length of ``metrics.csv`` at
    this point, is renamed into place (the commit); then the previous generation goes. A kill
    at any moment leaves the previous checkpoint with its dump and rows, or the new one with
    its own.
    """
    path = run.ckpt_path if path is None else path
    buffer_saved = bool(run.cfg.checkpoint.save_buffer) and path == run.ckpt_path
    if buffer_saved:
        save_buffer(run.buffer, run.buffer_dir, run.frames)
        crash_point("dump-complete")
    save_checkpoint(
        {
            "version": CHECKPOINT_VERSION,
            "frames": run.frames,
            "agent": run.agent.state_dict(),
            "rng": rng_state(),
            "config": run.config_dict,
            "buffer_saved": buffer_saved,
            "wandb_id": getattr(getattr(run.logger, "experiment", None), "id", None),
            "update_check_done": run.update_check.done,
            "pending_updates": run.pending_updates,
            "eval_pending": run.eval_pending,
            "metrics_bytes": run.metrics.position(),
        },
        path,
    )
    if buffer_saved:
        crash_point("checkpoint-committed")
        prune_dumps(run.buffer_dir, keep=run.frames)


def finish_update_check(run: Run) -> None:
    """Closes the algorithm's check of a run shorter than its window (its line if due)."""
    say(run.update_check.finish())


def close(run: Run) -> None:
    """Closes the progress bar, the collector and the loggers (whatever ended the run)."""
    run.bar.close()
    run.collector.shutdown()
    run.metrics.close()
    if run.logger is not None and hasattr(getattr(run.logger, "experiment", None), "finish"):
        run.logger.experiment.finish()


def say(line: str | None) -> None:
    """A line on stdout that leaves the progress bar intact (nothing for ``None``)."""
    if line:
        from tqdm.auto import tqdm

        tqdm.write(line, file=sys.stdout)
