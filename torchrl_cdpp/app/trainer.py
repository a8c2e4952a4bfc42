"""The training loop: collect, store, sample, update, evaluate, log, checkpoint.

Readable top to bottom (CleanRL's habit); what differs between algorithms lives in
:mod:`torchrl_cdpp.app.agents`. ``examples/cdpp.py`` is the Hydra entry point that calls
:func:`train`.
"""

from __future__ import annotations

import math
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import RewardScaling

from torchrl_cdpp.app.agents import Agent, make_agent
from torchrl_cdpp.app.checkpoint import (
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from torchrl_cdpp.app.collectors import make_collector
from torchrl_cdpp.app.devices import resolve_device, seed_everything
from torchrl_cdpp.app.diagnostics import InertMechanismWarning, overestimation, policy_shift
from torchrl_cdpp.app.envs import env_from_config
from torchrl_cdpp.app.evaluation import evaluate
from torchrl_cdpp.app.faults import GracefulStop, NonFiniteError, first_non_finite
from torchrl_cdpp.app.metrics import MetricsWriter, make_torchrl_logger
from torchrl_cdpp.app.plots import plot_learning_curve

__all__ = ["make_replay_buffer", "mean_over_updates", "train"]

CHECKPOINT_VERSION = 1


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


def _finished_episode_returns(data: TensorDictBase) -> torch.Tensor:
    done = data["next", "done"].squeeze(-1)
    return data["next", "episode_reward"].squeeze(-1)[done]


_BUFFER_FRAMES = "frames.txt"  # in a buffer dump: the frame count of the checkpoint it matches


def _save_buffer(buffer: TensorDictReplayBuffer, directory: Path, frames: int) -> None:
    """Dumps the replay buffer with TorchRL's storage checkpointer, replacing the old dump whole."""
    tmp = directory.with_name(directory.name + ".tmp")
    old = directory.with_name(directory.name + ".old")
    shutil.rmtree(tmp, ignore_errors=True)
    directory.parent.mkdir(parents=True, exist_ok=True)
    buffer.dumps(tmp)
    (tmp / _BUFFER_FRAMES).write_text(str(frames))
    if directory.exists():
        directory.rename(old)
    tmp.rename(directory)
    shutil.rmtree(old, ignore_errors=True)


def _buffer_dump_matches(directory: Path, frames: int) -> str | None:
    """Why the dump in ``directory`` cannot restore the checkpoint at ``frames`` (None: it can)."""
    if not directory.is_dir():
        return f"no buffer dump in {directory}"
    marker = directory / _BUFFER_FRAMES
    # Dumps written before the marker existed were always the checkpoint's own.
    if marker.is_file() and marker.read_text().strip() != str(frames):
        return f"the dump in {directory} is of frame {marker.read_text().strip()}, not {frames}"
    return None


def _wandb_run_id(logger) -> str | None:
    experiment = getattr(logger, "experiment", None)
    return getattr(experiment, "id", None)


def train(cfg, run_dir: str | Path, config_dict: dict | None = None) -> dict:
    """Trains ``cfg.algo`` on ``cfg.env`` and writes the run's outputs in ``run_dir``.

    Outputs: ``metrics.csv`` (``step,key,value``), ``checkpoints/last.pt``, ``learning_curve.png``.
    With ``cfg.resume`` set, ``run_dir`` is the run to continue: the networks, optimisers, frame
    counter and RNG states come from its last checkpoint and metrics logged after that
    checkpoint are dropped (they would otherwise appear twice). The replay buffer comes back
    too when ``checkpoint.save_buffer`` was on; otherwise it is refilled by the current policy
    before learning resumes.

    SIGTERM / SIGINT stop the run after the current batch with a checkpoint (status
    ``"stopped"``); a NaN or infinite loss or parameter raises :class:`NonFiniteError` after
    writing ``checkpoints/nonfinite.pt``.

    Returns:
        a summary: ``frames``, ``last_eval_return``, ``wall_time_s``, ``status``.
    """
    from tqdm.auto import tqdm

    run_dir = Path(run_dir)
    ckpt_dir = run_dir / "checkpoints"
    ckpt_path = ckpt_dir / "last.pt"
    buffer_dir = Path(cfg.checkpoint.buffer_dir or ckpt_dir / "buffer").expanduser()
    device = resolve_device(cfg.device)
    checkpoint = load_checkpoint(ckpt_path) if cfg.resume else None
    seed_everything(cfg.seed)

    # The evaluation env also gives the specs; training envs live in the collector.
    eval_env = env_from_config(cfg, seed=cfg.seed + 10_000)
    n_obs = eval_env.observation_spec["observation"].shape[-1]
    agent: Agent = make_agent(cfg, n_obs, eval_env.action_spec, device)
    reward_scale = float(cfg.env.reward_scale)
    buffer = make_replay_buffer(cfg, device)

    frames = 0
    learning_starts = cfg.collector.init_random_frames
    wandb_id = None
    if checkpoint is not None:
        agent.load_state_dict(checkpoint["agent"])
        frames = int(checkpoint["frames"])
        set_rng_state(checkpoint["rng"])
        wandb_id = checkpoint.get("wandb_id")
        MetricsWriter.truncate(run_dir / "metrics.csv", frames)
        missing = (
            _buffer_dump_matches(buffer_dir, frames)
            if checkpoint.get("buffer_saved")
            else "the replay buffer was not saved (checkpoint.save_buffer=false)"
        )
        if missing is None:
            buffer.loads(buffer_dir)
        else:
            # Learning resumes once the current policy has refilled part of the lost buffer.
            learning_starts = frames + min(cfg.collector.init_random_frames, frames)
            print(
                f"note: {missing}; refilling the replay buffer with the current policy until "
                f"frame {learning_starts} before updates resume",
                flush=True,
            )
    if cfg.compile:
        agent.compile(cudagraphs=cfg.cudagraphs)

    total = cfg.collector.total_frames
    collector = make_collector(
        cfg,
        agent.exploration_policy,
        seed=cfg.seed + frames,
        total_frames=max(total - frames, 1),
        init_random_frames=max(cfg.collector.init_random_frames - frames, 0),
        policy_device=device,
    )
    logger = make_torchrl_logger(cfg, run_dir, config_dict or {}, run_id=wandb_id)
    metrics = MetricsWriter(run_dir / "metrics.csv", logger=logger)

    inert_check = InertMechanismWarning()
    inert_check.done = bool(checkpoint and checkpoint.get("inert_check_done"))  # once per run

    def save(path: Path = ckpt_path) -> None:
        # The buffer first: a checkpoint that says "buffer saved" always has one on disk.
        buffer_saved = bool(cfg.checkpoint.save_buffer) and path == ckpt_path
        if buffer_saved:
            _save_buffer(buffer, buffer_dir, frames)
        save_checkpoint(
            {
                "version": CHECKPOINT_VERSION,
                "frames": frames,
                "agent": agent.state_dict(),
                "rng": rng_state(),
                "config": config_dict or {},
                "buffer_saved": buffer_saved,
                "wandb_id": _wandb_run_id(logger),
                "inert_check_done": inert_check.done,
            },
            path,
        )

    def check_finite(train_log: dict) -> None:
        named = [(k, torch.as_tensor(v)) for k, v in train_log.items() if k.startswith("train/")]
        named += [(f"parameter {k}", v) for k, v in agent.loss.named_parameters()]
        bad = first_non_finite(named)
        if bad is not None:
            save(ckpt_dir / "nonfinite.pt")
            raise NonFiniteError(
                f"{bad} is not finite at frame {frames} (a diagnostic checkpoint is in "
                f"{ckpt_dir / 'nonfinite.pt'}; consider optim.max_grad_norm or smaller learning rates)"
            )

    next_eval = (frames // cfg.logger.eval_iter + 1) * cfg.logger.eval_iter
    next_ckpt = (frames // cfg.checkpoint.interval + 1) * cfg.checkpoint.interval
    pending_updates = 0.0
    last_eval = math.nan
    probe = probe_actions = None  # fixed replay states for diag/policy_shift
    entropy_key = agent.sampling_entropy_key
    status = "finished"
    start = time.perf_counter()
    tic, tic_frames = start, frames
    # The bar is for terminals; logs of background runs get the one-line eval reports only.
    bar = tqdm(
        total=total,
        initial=frames,
        unit="frames",
        dynamic_ncols=True,
        mininterval=2.0,
        disable=not sys.stderr.isatty(),
    )
    try:
        with GracefulStop() as stop:
            for data in collector:
                if frames >= total:
                    break
                data = data.reshape(-1)
                # Random warm-up frames carry no sampling distribution to report.
                from_policy = frames >= cfg.collector.init_random_frames
                frames += data.numel()
                sampling_entropy = None
                if entropy_key is not None and entropy_key in data.keys():
                    if from_policy:
                        # On the learner's device, beside the loss's diagnostics.
                        sampling_entropy = data.get(entropy_key).mean().to(device)
                    data = data.exclude(entropy_key)  # a diagnostic, not replay data
                buffer.extend(data.to(device))
                step_schedule = getattr(agent.exploration_policy[-1], "step", None)
                if step_schedule is not None:  # the annealing hook of exploration modules
                    step_schedule(data.numel())

                train_log = {}
                returns = _finished_episode_returns(data)
                if returns.numel():
                    train_log["train/return"] = returns.mean()
                if sampling_entropy is not None:
                    train_log["train/sampling_entropy"] = sampling_entropy
                if frames > learning_starts and len(buffer) >= cfg.optim.batch_size:
                    pending_updates += cfg.optim.utd_ratio * data.numel()
                    n_updates, pending_updates = int(pending_updates), pending_updates % 1
                    losses = [agent.update(buffer.sample()) for _ in range(n_updates)]
                    if losses:
                        # Workers of the multi-process kinds get the new weights (a no-op in-process).
                        collector.update_policy_weights_()
                        # One host sync per batch rather than one per update.
                        mean = mean_over_updates(losses)
                        train_log["train/loss_value"] = mean[agent.loss_keys["critic"]]
                        if "loss_actor" in mean.keys():  # absent: TD3, only critic updates
                            train_log["train/loss_actor"] = mean["loss_actor"]
                        # Values compare with returns in the task's units; the mechanism
                        # diagnostics stay in the critic's, where eta and beta act on them.
                        for key in ("pred_value", "target_value"):
                            if key in mean.keys():
                                train_log[f"train/{key}"] = mean[key] / reward_scale
                        for key in ("alpha", "kl_term", "mellowmax_entropy", "psi_spread", "eta"):
                            if key in mean.keys():
                                train_log[f"train/{key}"] = mean[key]
                        beta = agent.current_beta()
                        if beta is not None:
                            train_log["train/beta"] = beta
                        check_finite(train_log)
                        if "mellowmax_entropy" in mean.keys():
                            warning = inert_check.observe(
                                len(losses), mean["mellowmax_entropy"], sampling_entropy
                            )
                            if warning:
                                tqdm.write(warning, file=sys.stdout)
                now = time.perf_counter()
                train_log["time/fps"] = (frames - tic_frames) / max(now - tic, 1e-9)
                tic, tic_frames = now, frames
                metrics.log(train_log, step=frames)

                if frames >= next_eval or frames >= total:
                    next_eval += cfg.logger.eval_iter
                    eval_returns, rollouts = evaluate(
                        eval_env, agent.eval_policy, cfg.logger.eval_episodes, return_rollouts=True
                    )
                    last_eval = float(np.mean(eval_returns))
                    eval_log = {
                        "eval/return": last_eval,
                        "eval/return_std": float(np.std(eval_returns)),
                    }
                    if frames > learning_starts:
                        eval_log["diag/overestimation"] = overestimation(
                            agent, rollouts, cfg.algo.gamma, value_scale=reward_scale
                        )
                        if probe is None:
                            # Indexing, not sample(256): the buffer's own batch size is the training one.
                            index = torch.randint(len(buffer), (256,))
                            probe = buffer[index].select("observation").clone()
                        shift, probe_actions = policy_shift(agent.eval_policy, probe, probe_actions)
                        if not math.isnan(shift):
                            eval_log["diag/policy_shift"] = shift
                    metrics.log(eval_log, step=frames)
                    tqdm.write(
                        f"frames={frames} eval/return={last_eval:.1f} "
                        f"fps={train_log['time/fps']:.0f}",
                        file=sys.stdout,
                    )
                if frames >= next_ckpt:
                    next_ckpt += cfg.checkpoint.interval
                    save()
                bar.update(data.numel())
                bar.set_postfix(fps=f"{train_log['time/fps']:.0f}", eval_return=f"{last_eval:.1f}")
                if stop:
                    status = "stopped"
                    tqdm.write(
                        f"{stop.requested}: stopping at frame {frames} with a checkpoint; continue "
                        f"with resume={run_dir}",
                        file=sys.stdout,
                    )
                    break
            save()
            warning = inert_check.finish()  # a run shorter than the check's window
            if warning:
                tqdm.write(warning, file=sys.stdout)
    finally:
        bar.close()
        collector.shutdown()
        metrics.close()
        if logger is not None and hasattr(getattr(logger, "experiment", None), "finish"):
            logger.experiment.finish()
    if status == "finished" and cfg.logger.video:
        from torchrl_cdpp.app.video import record_episode

        record_episode(cfg, agent.eval_policy, run_dir / "videos" / f"eval_{frames}.mp4")
    plot_learning_curve(
        run_dir / "metrics.csv",
        run_dir / "learning_curve.png",
        f"{cfg.algo.name} on {cfg.env.name}",
    )
    return {
        "frames": frames,
        "last_eval_return": last_eval,
        "wall_time_s": time.perf_counter() - start,
        "status": status,
    }
