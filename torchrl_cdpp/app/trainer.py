"""The training loop, in one read: collect, learn, evaluate, log, checkpoint.

:func:`train` starts the run (:func:`start`), then for each batch the collector gives:

1. **collect** (:meth:`Trainer.collect`): the batch's frames are counted, checked (the
   environment's NaN or infinity stops the run) and stored in the replay buffer;
2. **learn** (:meth:`Trainer.learn`): once learning has started, ``optim.utd_ratio`` updates
   per new frame (:mod:`~torchrl_cdpp.app.schedule` counts them); each samples a batch from the
   buffer and runs :meth:`Agent.update <torchrl_cdpp.app.agents.Agent.update>`: the critic's
   step, then, every ``policy_delay``-th update, the actor's step and the target networks'.
   The collector's workers then get the new weights;
3. **evaluate** (:meth:`Trainer.evaluate`): every ``logger.eval_iter`` frames, deterministic
   episodes and the diagnostics (:class:`~torchrl_cdpp.app.evaluation.Evaluator`);
4. **log** (:meth:`Trainer.log`): the batch's rows of ``metrics.csv``;
5. **checkpoint** (:meth:`Trainer.save`): every ``checkpoint.interval`` frames.

What it calls at named points lives in modules of their own: a resume's checks and restore
and the checkpoint's files (:mod:`~torchrl_cdpp.app.resume`), the schedule of the updates, the
evaluation and its diagnostics, ``status.json`` (:mod:`~torchrl_cdpp.app.rundir`). The config
arrives validated (:func:`torchrl_cdpp.app.launch.prepare_run`). :class:`Run` is the loop's
own state; :class:`Trainer` holds it with the parts the loop runs on.

SIGTERM / SIGINT stop the run after the update under way with a checkpoint (status
``"stopped"``) that carries the batch's remaining updates (they run first on resume); a NaN or
infinite loss or parameter raises :class:`~torchrl_cdpp.app.faults.NonFiniteError` after writing
``checkpoints/nonfinite.pt``. ``time/<phase>`` in the metrics is the time spent in each of
:data:`PHASES`, measured with TorchRL's ``timeit``. The order of the work, and so of the random
numbers drawn, is the one a run has always had: ``tests/app/test_behaviour.py`` checks that short
runs log bit-identical metrics. ``examples/cdpp.py`` is the Hydra entry point that calls
:func:`train` (through :func:`~torchrl_cdpp.app.launch.main`).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase
from torchrl import timeit
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import RewardScaling

from torchrl_cdpp.app import resume
from torchrl_cdpp.app.agents import Agent, make_agent, mean_over_updates
from torchrl_cdpp.app.algorithms import UpdateCheck
from torchrl_cdpp.app.bufferdump import buffer_dir, prune_dumps
from torchrl_cdpp.app.checkpoint import CheckpointError
from torchrl_cdpp.app.collectors import make_collector
from torchrl_cdpp.app.devices import resolve_device, seed_everything
from torchrl_cdpp.app.envs import env_from_config
from torchrl_cdpp.app.evaluation import EvaluationStopped, Evaluator
from torchrl_cdpp.app.faults import (
    EnvironmentFailed,
    GracefulStop,
    NonFiniteError,
    first_non_finite,
)
from torchrl_cdpp.app.metrics import (
    MetricsError,
    MetricsWriter,
    Progress,
    make_torchrl_logger,
    say,
)
from torchrl_cdpp.app.plots import plot_learning_curve
from torchrl_cdpp.app.rundir import commit_start, write_status
from torchrl_cdpp.app.schedule import updates_for_batch, updates_in_run
from torchrl_cdpp.app.settings import ConfigError, one_line
from torchrl_cdpp.app.video import record_episode
from torchrl_cdpp.app.watchdog import WorkerDied, WorkerWatchdog

__all__ = ["PHASES", "Batch", "Run", "Trainer", "make_replay_buffer", "start", "train"]

#: The phases timed with TorchRL's ``timeit`` and logged as ``time/<phase>``.
PHASES = ("restore", "collect", "update", "evaluate", "log", "checkpoint")

#: What the environment gives, checked in every batch before it is stored.
ENV_ENTRIES = (("next", "observation"), ("next", "reward"))


def train(cfg, run_dir: str | Path) -> dict:
    """Trains ``cfg.algo`` on ``cfg.env`` and writes the run's outputs in ``run_dir``.

    Outputs: ``metrics.csv`` (``step,key,value``), ``checkpoints/last.pt``, ``status.json``,
    ``learning_curve.png``. With ``cfg.resume`` set, ``run_dir`` is the run to continue from its
    last checkpoint (:func:`start`).

    Returns:
        a summary: ``frames``, ``last_eval_return``, ``wall_time_s``, ``status``.
    """
    timeit.erase()  # this run's phases only
    with timeit("restore"):
        trainer = start(cfg, Path(run_dir))
    return trainer.train()


@dataclass
class Run:
    """The loop's own state between batches: where it is, what it owes, how it ended."""

    frames: int = 0  # environment frames collected
    learning_starts: int = 0  # updates begin after this frame (later on a resume that refills)
    # Updates owed and not yet run: the fraction of one (utd_ratio < 1), plus, after a stop
    # between two updates, the batch's remaining ones (saved in the checkpoint).
    pending_updates: float = 0.0
    eval_pending: bool = False  # an evaluation a stop cut short, owed at this frame
    next_eval: int = 0  # the frame of the next evaluation, and of the next checkpoint
    next_ckpt: int = 0
    last_eval: float = math.nan  # the last evaluation's mean return
    status: str = "finished"  # "stopped" by a signal


@dataclass
class Batch:
    """A collected batch, flattened, as stored; the exploration policy's diagnostics of it."""

    data: TensorDictBase
    policy_diagnostics: dict[str, torch.Tensor]


@dataclass
class Trainer:
    """The loop (:meth:`train`) and the parts it runs on; :func:`start` builds it."""

    cfg: Any
    run_dir: Path
    agent: Agent
    buffer: TensorDictReplayBuffer
    collector: Any
    evaluator: Evaluator
    metrics: MetricsWriter
    progress: Progress
    update_check: UpdateCheck  # the algorithm's check of the first updates
    run: Run
    watchdog: WorkerWatchdog  # the collector's worker processes, if it has any
    stop: GracefulStop | None = None  # truthy once the run is asked to stop

    def train(self) -> dict:
        """The loop over the collector's batches, then the last checkpoint; the run's summary."""
        cfg, run = self.cfg, self.run
        try:
            with GracefulStop() as self.stop:
                self.owed_evaluation()  # one a stop cut short before this resume
                batches = iter(self.collector)
                while True:
                    with timeit("collect"):
                        batch = self.collect(batches)
                    if batch is None:
                        break
                    with timeit("update"):
                        train_log = self.learn(batch)
                    eval_log = {}
                    if run.frames >= run.next_eval or run.frames >= cfg.collector.total_frames:
                        with timeit("evaluate"):
                            run.next_eval += cfg.logger.eval_iter
                            eval_log = self.evaluate()
                    with timeit("log"):
                        self.log(batch, train_log, eval_log)
                    if run.frames >= run.next_ckpt:
                        with timeit("checkpoint"):
                            run.next_ckpt += cfg.checkpoint.interval
                            self.save()
                    if self.stop:
                        run.status = "stopped"
                        say(
                            f"{self.stop.requested}: stopping at frame {run.frames} with a "
                            f"checkpoint; continue with resume={self.run_dir}"
                        )
                        break
                self.save()
                self.write_status(run.status, reason=self.stop.requested)
                say(self.update_check.finish())  # a run shorter than the check's window
        except (CheckpointError, MetricsError) as err:  # a write failed: a full disk, say
            with contextlib.suppress(CheckpointError):  # status.json says why, if it fits
                self.write_status("stopped", reason=str(err))
            raise
        finally:
            self.close()
        return self.finish()

    # -- the loop's steps, in their order ----------------------------------------------------

    def collect(self, batches: Iterator[TensorDictBase]) -> Batch | None:
        """The collector's next batch, counted, checked and stored; ``None`` once the run is done.

        The exploration policy's diagnostics are taken out of the data (they are logged, not
        replayed; random warm-up frames carry none), and the exploration's annealing advances.
        """
        cfg, run = self.cfg, self.run
        try:
            with self.watchdog.waiting():
                data = next(batches, None)
        except Exception as err:  # noqa: BLE001 - the simulator's or a dead worker's, whatever it is
            self.collector_failed(err)
        if data is None or run.frames >= cfg.collector.total_frames:
            return None
        data = data.reshape(-1)
        from_policy = run.frames >= cfg.collector.init_random_frames
        run.frames += data.numel()
        found = {key[-1]: data.get(key) for key in ENV_ENTRIES if key in data.keys(True)}
        bad = first_non_finite(found)
        if bad is not None:  # it would reach the losses and read as the training's divergence
            self.fail(
                NonFiniteError(
                    f"the environment returned a non-finite {bad} in the batch ending at frame "
                    f"{run.frames} (env.name={cfg.env.name}): the task's values, not the "
                    "training's; the batch was not stored"
                ),
                "diverged",
            )
        data, found = self.agent.without_policy_diagnostics(data)
        device = self.agent.device  # the learner's: the loss's diagnostics are there too
        diagnostics = (
            {name: v.mean().to(device) for name, v in found.items()} if from_policy else {}
        )
        self.buffer.extend(data.to(device))
        self.agent.explored(data.numel())
        return Batch(data, diagnostics)

    def learn(self, batch: Batch) -> dict:
        """The batch's updates; its ``train/`` log (and ``time/fps``).

        The log holds the batch's finished episodes' return and the policy's diagnostics, then
        the means of the updates' outputs (:meth:`Agent.metrics`). A stop request between two
        updates leaves the batch's others owed (saved with the checkpoint).
        """
        cfg, run = self.cfg, self.run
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
            buffered=len(self.buffer),
            batch_size=cfg.optim.batch_size,
            owed=cfg.optim.utd_ratio * batch.data.numel(),
        )
        outputs = []
        for _ in range(n_updates):
            if self.stop:
                run.pending_updates += n_updates - len(outputs)
                break
            sample = self.buffer.sample()
            # The critic's step, then every policy_delay-th update the actor's and the targets'.
            outputs.append(self.agent.update(sample))
        if outputs:
            try:
                with self.watchdog.waiting():
                    self.collector.update_policy_weights_()  # a no-op in-process
            except WorkerDied as err:
                self.collector_failed(err)
            # Averaged over the batch's updates: one host read per batch, not per update.
            means = mean_over_updates(outputs)
            metrics = self.agent.metrics(means, value_scale=float(cfg.env.reward_scale))
            train_log.update({f"train/{name}": value for name, value in metrics.items()})
            self.check_finite(train_log)
            say(self.update_check.observe(len(outputs), train_log))
        train_log["time/fps"] = self.progress.fps(run.frames)
        return train_log

    def evaluate(self) -> dict:
        """The ``eval/`` and ``diag/`` log of an evaluation (every ``logger.eval_iter`` frames).

        The diagnostics once learning has started. A stop request during the episodes ends them
        at once: the log is empty and the evaluation is owed (``Run.eval_pending``, saved with
        the checkpoint); a resume runs it first (:meth:`owed_evaluation`).
        """
        run = self.run
        try:
            eval_log = self.evaluator(
                self.agent, self.buffer, diagnose=run.frames > run.learning_starts, stop=self.stop
            )
        except EvaluationStopped:
            run.eval_pending = True
            return {}
        run.eval_pending = False
        run.last_eval = eval_log["eval/return"]
        return eval_log

    def owed_evaluation(self) -> None:
        """The evaluation a stop cut short, run and logged at its frame before the loop goes on."""
        run = self.run
        if run.eval_pending and (eval_log := self.evaluate()):
            self.metrics.log(eval_log, step=run.frames)
            say(f"frames={run.frames} eval/return={run.last_eval:.1f} (the evaluation owed)")

    def log(self, batch: Batch, train_log: dict, eval_log: dict) -> None:
        """Writes the batch's rows to ``metrics.csv`` (and the TorchRL logger), reports progress.

        Rows: ``train/`` and ``time/`` first, then ``eval/`` and ``diag/``. ``time/<phase>`` is
        the seconds spent in each of :data:`PHASES` that ran since the previous batch's rows
        (TorchRL's ``timeit``, reset here; this batch's log and checkpoint count in the next rows).
        """
        run = self.run
        times = timeit.todict(percall=False, prefix="time")
        timeit.erase()
        for phase in PHASES:
            if times.get(f"time/{phase}", 0.0) > 0.0:  # 0: the phase did not run since
                train_log[f"time/{phase}"] = times[f"time/{phase}"]
        self.metrics.log(train_log, step=run.frames)
        fps = train_log["time/fps"]
        if eval_log:
            self.metrics.log(eval_log, step=run.frames)
            say(f"frames={run.frames} eval/return={run.last_eval:.1f} fps={fps:.0f}")
        self.progress.advance(batch.data.numel(), fps, run.last_eval)

    def save(self, path: Path | None = None) -> None:
        """A checkpoint (default ``checkpoints/last.pt``, with the buffer dump when asked).

        What the run saves: the loop's state, the agent's, the algorithm's check's, where its
        rows of ``metrics.csv`` end, its config and its logger's id (:func:`resume.save`
        adds the RNG states and writes it).
        """
        run, cfg = self.run, self.cfg
        last = path is None
        state = {
            "frames": run.frames,
            "pending_updates": run.pending_updates,
            "eval_pending": run.eval_pending,
            "agent": self.agent.state_dict(),
            "update_check_done": self.update_check.done,
            "metrics_bytes": self.metrics.position(),
            "config": OmegaConf.to_container(cfg, resolve=True),
            "wandb_id": self.metrics.run_id,
        }
        with_buffer = last and bool(cfg.checkpoint.save_buffer)
        resume.save(
            self.run_dir / resume.CHECKPOINT if last else path,
            state,
            self.buffer if with_buffer else None,
            buffer_dir(cfg, self.run_dir),
        )

    # -- what the steps call -----------------------------------------------------------------

    def check_finite(self, train_log: dict) -> None:
        """Saves ``nonfinite.pt`` and stops the run if a logged loss or a parameter is not finite."""
        named = {k: v for k, v in train_log.items() if k.startswith("train/")}
        named |= {f"parameter {k}": v for k, v in self.agent.loss.named_parameters()}
        bad = first_non_finite(named)
        if bad is not None:
            path = self.run_dir / resume.CHECKPOINT.parent / "nonfinite.pt"
            self.save(path)
            self.fail(
                NonFiniteError(
                    f"{bad} is not finite at frame {self.run.frames} (a diagnostic checkpoint "
                    f"is in {path}; consider optim.max_grad_norm or smaller learning rates)"
                ),
                "diverged",
            )

    def collector_failed(self, err: Exception) -> NoReturn:
        """A checkpoint of the run so far, then one line naming the collector's failure."""
        cfg, run = self.cfg, self.run
        # An evaluation due at this frame is owed to the resume.
        run.eval_pending = run.frames >= run.next_eval or run.frames >= cfg.collector.total_frames
        self.save()  # everything up to the last stored batch
        what = str(err) if isinstance(err, WorkerDied) else one_line(err, named=True)
        self.fail(
            EnvironmentFailed(
                f"the environment failed while collecting at frame {run.frames} "
                f"(env.name={cfg.env.name}: {what}); the run has a checkpoint at frame "
                f"{run.frames}: resume={self.run_dir}"
            ),
            "stopped",
            err,
        )

    def fail(self, error: Exception, status: str, cause: BaseException | None = None) -> NoReturn:
        """Ends the run with ``error``, recorded as ``status`` in ``status.json``."""
        self.write_status(status, reason=str(error))
        raise error from cause

    def write_status(self, status: str, reason: str | None = None) -> None:
        """``status.json`` with the run's frames, its updates and an uninterrupted run's."""
        frames = self.run.frames
        write_status(
            self.run_dir,
            status,
            frames=frames,
            updates=self.agent.num_updates,
            expected_updates=updates_in_run(self.cfg, end=frames, at_least=None),
            reason=reason,
        )

    def close(self) -> None:
        """Closes the progress bar, the collector and the loggers (whatever ended the run)."""
        self.progress.close()
        self.watchdog.stop()
        if self.watchdog.dead is None:
            self.collector.shutdown()
        else:  # its pipes and queues to the dead worker would never answer: the others end
            for proc in self.watchdog.procs:
                if proc.is_alive():
                    proc.kill()
                    proc.join(timeout=5)
        self.metrics.close()

    def finish(self) -> dict:
        """A finished run's video (``logger.video``) and learning curve; the run's summary."""
        cfg, run = self.cfg, self.run
        if run.status == "finished" and cfg.logger.video:
            video = self.run_dir / "videos" / f"eval_{run.frames}.mp4"
            record_episode(cfg, self.agent.eval_policy, video)
        title = f"{cfg.algo.name} on {cfg.env.name}"
        plot_learning_curve(
            self.run_dir / "metrics.csv", self.run_dir / "learning_curve.png", title
        )
        return {
            "frames": run.frames,
            "last_eval_return": run.last_eval,
            "wall_time_s": self.progress.wall_time(),
            "status": run.status,
        }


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


def start(cfg, run_dir: Path) -> Trainer:
    """The run at its start: built from ``cfg``, and at its last checkpoint with ``cfg.resume``.

    Seeds, the evaluation env (which also gives the specs), the agent and the replay buffer;
    when resuming, :func:`resume.check` first (before anything is built) and
    :func:`resume.restore` once they are; then compilation, the collector, the loggers.
    Only then is the run directory written (``config.yaml``, ``metrics.csv`` cut back to the
    checkpoint's rows, ``status.json``): a refused start leaves it as it was.

    Raises:
        ConfigError: what the config could not say up front (the core's and the environments'
            checks while the run is built), or a resume whose rest makes no update.
        CheckpointError: a refused resume (naming the file and the entry), or a run directory
            that cannot be written.
    """
    try:
        return _start(cfg, run_dir)
    except ConfigError:
        raise
    except ValueError as err:
        raise ConfigError(one_line(err)) from err


def _start(cfg, run_dir: Path) -> Trainer:
    device = resolve_device(cfg.device)
    resumed = resume.check(cfg, run_dir) if cfg.resume else None
    seed_everything(cfg.seed)
    env = env_from_config(cfg, seed=cfg.seed + 10_000)  # the evaluation's
    n_obs = env.observation_spec["observation"].shape[-1]
    agent = make_agent(cfg, n_obs, env.action_spec, device)
    buffer = make_replay_buffer(cfg, device)
    run = Run(learning_starts=cfg.collector.init_random_frames)
    update_check = agent.algorithm.update_check(cfg.algo)
    if resumed is not None:
        resume.restore(resumed, cfg, run_dir, agent, buffer, env)
        saved = resumed.checkpoint
        run.frames = int(saved["frames"])
        run.pending_updates = float(saved["pending_updates"])
        run.eval_pending = saved["eval_pending"]
        run.learning_starts = resume.learning_starts(resumed, cfg)
        update_check.done = saved["update_check_done"]  # once per run
        resume.check_learns(cfg, run.frames, run.learning_starts, len(buffer), run.pending_updates)
    if cfg.compile:
        agent.compile(cudagraphs=cfg.cudagraphs, backend=cfg.compile_backend)
    total, random_frames = cfg.collector.total_frames, cfg.collector.init_random_frames
    try:
        collector = make_collector(
            cfg,
            agent.exploration_policy,
            seed=cfg.seed + run.frames,
            total_frames=max(total - run.frames, 1),
            init_random_frames=max(random_frames - run.frames, 0),
            policy_device=device,
        )
    except (RuntimeError, OSError, EOFError) as err:  # a worker that died while it started
        raise EnvironmentFailed(
            f"the collector (collector.kind={cfg.collector.kind}) failed to start: "
            f"{one_line(err, named=True)}; nothing of the run was written"
        ) from err
    config = OmegaConf.to_container(cfg, resolve=True)
    logger = make_torchrl_logger(
        cfg, run_dir, config, run_id=None if resumed is None else resumed.checkpoint["wandb_id"]
    )
    # Every check passed and every logger is open: only now is the run directory written.
    metrics_bytes = None if resumed is None else resumed.checkpoint["metrics_bytes"]
    commit_start(run_dir, OmegaConf.to_yaml(cfg, resolve=True), metrics_bytes)
    if resumed is not None and cfg.checkpoint.save_buffer:
        prune_dumps(buffer_dir(cfg, run_dir), keep=run.frames)  # what a killed save left
    metrics = MetricsWriter(run_dir / "metrics.csv", logger=logger)
    run.next_eval = (run.frames // cfg.logger.eval_iter + 1) * cfg.logger.eval_iter
    run.next_ckpt = (run.frames // cfg.checkpoint.interval + 1) * cfg.checkpoint.interval
    evaluator, progress = Evaluator(cfg, env, device), Progress(total, run.frames)
    watchdog = WorkerWatchdog(collector).start()
    trainer = Trainer(
        cfg,
        run_dir,
        agent,
        buffer,
        collector,
        evaluator,
        metrics,
        progress,
        update_check,
        run,
        watchdog,
    )
    trainer.write_status("running")
    return trainer
