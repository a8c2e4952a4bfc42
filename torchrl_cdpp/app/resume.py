"""A run's checkpoint: written in one commit, checked before a resume reads it, restored.

:func:`save` writes ``checkpoints/last.pt`` (and, with ``checkpoint.save_buffer``, the replay
buffer's dump). A resume runs :func:`check` before anything is built (it only reads: the
checkpoint, ``metrics.csv`` and the buffer dump), then :func:`restore` into the agent and the
replay buffer built from the config, and :func:`check_learns` that the rest of the run still
makes an update. A refused resume raises before the run directory is written.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase

from torchrl_cdpp.app.agents import Agent
from torchrl_cdpp.app.atomic import crash_point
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
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from torchrl_cdpp.app.collectors import make_n_step_postproc
from torchrl_cdpp.app.rundir import (
    check_checkpoint,
    check_counters,
    check_metrics,
    check_saved_config,
    metrics_size,
    restore_agent,
)
from torchrl_cdpp.app.schedule import Schedule, count_updates, refill_until
from torchrl_cdpp.app.settings import ConfigError

__all__ = [
    "CHECKPOINT",
    "Resumed",
    "check",
    "check_learns",
    "learning_starts",
    "restore",
    "save",
    "stored_layout",
]

#: The run's checkpoint, in its run directory.
CHECKPOINT = Path("checkpoints") / "last.pt"


@dataclass(frozen=True)
class Resumed:
    """A checked checkpoint, and why its buffer dump is not restored (``None``: it is)."""

    checkpoint: dict
    missing: str | None


def save(path: Path, state: dict[str, Any], buffer=None, dump_dir: Path | None = None) -> None:
    """A checkpoint of ``state`` at ``path``, with the RNG states and, given ``buffer``, its dump.

    One commit: the buffer dump's new generation is written first, beside the previous one
    (in ``dump_dir``); then the checkpoint, which names the frame of its dump, is renamed into
    place (the commit); then the previous generation goes. A kill at any moment leaves the
    previous checkpoint with its dump, or the new one with its own.
    """
    if buffer is not None:
        save_buffer(buffer, dump_dir, state["frames"])
        crash_point("dump-complete")
    entries = {"version": CHECKPOINT_VERSION, **state, "rng": rng_state()}
    save_checkpoint({**entries, "buffer_saved": buffer is not None}, path)
    if buffer is not None:
        crash_point("checkpoint-committed")
        prune_dumps(dump_dir, keep=state["frames"])


def check(cfg: Any, run_dir: Path) -> Resumed:
    """The checked checkpoint of the run to resume, and why its buffer dump is not restored.

    Reads only: the checkpoint (entries, types, RNG states, finite values; the settings it
    trained with against ``cfg``'s), ``metrics.csv`` and the buffer dump (refused by name if it
    is in TorchRL's pickling format).

    Raises:
        CheckpointError: the first problem, naming the file and the entry.
    """
    path = run_dir / CHECKPOINT
    checkpoint = check_checkpoint(load_checkpoint(path), path, CHECKPOINT_VERSION)
    check_saved_config(checkpoint["config"], cfg, path)
    check_counters(checkpoint, cfg, path)
    # The rows the resume keeps: those the checkpoint had (what came after is cut).
    checkpoint["metrics_bytes"] = metrics_size(run_dir / "metrics.csv", checkpoint)
    check_metrics(run_dir / "metrics.csv", checkpoint["metrics_bytes"])
    if not checkpoint["buffer_saved"]:
        missing = "the replay buffer was not saved (checkpoint.save_buffer=false)"
    elif not cfg.checkpoint.save_buffer:  # the way around a dump that cannot be restored
        missing = "the buffer dump is not restored (checkpoint.save_buffer=false)"
    else:
        missing = check_dump(buffer_dir(cfg, run_dir), checkpoint["frames"])
    return Resumed(checkpoint, missing)


def restore(
    resumed: Resumed,
    cfg: Any,
    run_dir: Path,
    agent: Agent,
    buffer: TensorDictReplayBuffer,
    env: EnvBase,
) -> None:
    """The checkpoint's agent (checked against ``agent`` first), buffer dump and RNG states.

    Raises:
        CheckpointError: the agent or the dump does not match what ``cfg`` builds.
    """
    checkpoint = resumed.checkpoint
    restore_agent(agent, checkpoint["agent"], run_dir / CHECKPOINT, cfg)
    if resumed.missing is None:
        dump = dump_folder(buffer_dir(cfg, run_dir), checkpoint["frames"])
        load_buffer(buffer, dump, stored_layout(env, agent, make_n_step_postproc(cfg)))
    set_rng_state(checkpoint["rng"])


def learning_starts(resumed: Resumed, cfg: Any) -> int:
    """The frame after which updates resume: at once with the buffer restored, later without.

    Without its dump the replay buffer is refilled by the current policy first
    (:func:`~torchrl_cdpp.app.schedule.refill_until`), which a note says.
    """
    if resumed.missing is None:
        return cfg.collector.init_random_frames
    frames = resumed.checkpoint["frames"]
    starts = refill_until(
        Schedule.of(cfg),
        frames=frames,
        total=cfg.collector.total_frames,
        init_random_frames=cfg.collector.init_random_frames,
    )
    print(
        f"note: {resumed.missing}; refilling the replay buffer with the current policy until "
        f"frame {starts} before updates resume",
        flush=True,
    )
    return starts


def check_learns(cfg: Any, frames: int, learning_starts: int, buffered: int, pending: float):
    """A resume, like a fresh run, must still make a gradient update; refused by name otherwise.

    Raises:
        ConfigError: ``collector.total_frames`` is not past the checkpoint, or the batches left
            never learn (too few frames to refill the replay buffer with a batch).
    """
    total = cfg.collector.total_frames
    if total <= frames:
        raise ConfigError(
            f"collector.total_frames={total} is invalid when resuming: the checkpoint is at "
            f"frame {frames} already; give a larger collector.total_frames to continue"
        )
    made = count_updates(
        Schedule.of(cfg),
        start=frames,
        end=total,
        learning_starts=learning_starts,
        buffered=buffered,
        pending=pending,
        at_least=1,
    )
    if made == 0:
        raise ConfigError(
            f"collector.total_frames={total} is invalid when resuming: the rest of the run "
            f"(frames {frames} to {total}) makes no gradient update, as the replay buffer "
            f"({buffered} transitions) would not hold optim.batch_size="
            f"{cfg.optim.batch_size} before the end; give a larger collector.total_frames"
        )


def stored_layout(env: EnvBase, agent: Agent, postproc=None) -> Layout:
    """What the run stores per transition: the env's entries, the policy's, the collector's.

    One forward of the exploration policy on the env's fake data, with the RNG states put back
    after it, so that the run draws the random numbers it would without it; then the
    collector's ``postproc``, if any (n-step transitions: the entries ``MultiStep`` adds).
    """
    device = agent.device
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices), torch.no_grad():
        data = agent.exploration_policy(env.fake_tensordict().to(device))
    if postproc is not None:  # on a one-step trajectory: it needs a time dimension
        data = postproc(data.unsqueeze(-1)).squeeze(-1)
    data, _ = agent.without_policy_diagnostics(data)  # as the loop stores it
    layout = {
        (k,) if isinstance(k, str) else tuple(k): (v.dtype, tuple(v.shape))
        for k, v in data.items(include_nested=True, leaves_only=True)
    }
    return {**layout, **STORED_EXTRAS}
