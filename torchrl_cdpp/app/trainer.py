"""The training loop: restore, then collect, update, evaluate, log and checkpoint each batch.

The steps are in :mod:`torchrl_cdpp.app.steps`; what differs between algorithms lives in
:mod:`torchrl_cdpp.app.agents`. ``examples/cdpp.py`` is the Hydra entry point that calls
:func:`train`.
"""

from __future__ import annotations

import time
from pathlib import Path

from torchrl import timeit

from torchrl_cdpp.app import steps
from torchrl_cdpp.app.faults import GracefulStop
from torchrl_cdpp.app.plots import plot_learning_curve
from torchrl_cdpp.app.settings import ConfigError, one_line
from torchrl_cdpp.app.video import record_episode

__all__ = ["train"]


def train(cfg, run_dir: str | Path, config_dict: dict | None = None) -> dict:
    """Trains ``cfg.algo`` on ``cfg.env`` and writes the run's outputs in ``run_dir``.

    Outputs: ``metrics.csv`` (``step,key,value``), ``checkpoints/last.pt``, ``learning_curve.png``.
    With ``cfg.resume`` set, ``run_dir`` is the run to continue: the networks, optimisers, frame
    counter and RNG states come from its last checkpoint and metrics logged after that
    checkpoint are dropped (they would otherwise appear twice). The replay buffer comes back
    too when ``checkpoint.save_buffer`` was on; otherwise it is refilled by the current policy
    before learning resumes.

    SIGTERM / SIGINT stop the run after the update under way with a checkpoint (status
    ``"stopped"``) that carries the batch's remaining updates (they run first on resume); a NaN or infinite loss or parameter raises :class:`NonFiniteError` after
    writing ``checkpoints/nonfinite.pt``. ``time/<phase>`` in the metrics is the time spent in
    each step (:data:`~torchrl_cdpp.app.steps.PHASES`), measured with TorchRL's ``timeit``.

    Returns:
        a summary: ``frames``, ``last_eval_return``, ``wall_time_s``, ``status``.
    """
    timeit.erase()  # this run's phases only
    with timeit("restore"):
        try:
            run = steps.restore(cfg, Path(run_dir), config_dict or {})
        except ConfigError:
            raise
        except ValueError as err:
            # What the config could not say up front: the core's and the environments' checks
            # while the run is built, before anything of it is written.
            raise ConfigError(one_line(err)) from err
    try:
        with GracefulStop() as stop:
            run.stop = stop  # steps.update polls it between updates, the evaluation every step
            steps.owed_evaluation(run)  # one a stop cut short before this resume
            batches = iter(run.collector)
            while True:
                with timeit("collect"):
                    batch = steps.collect(run, batches)
                if batch is None:
                    break
                with timeit("update"):
                    train_log = steps.update(run, batch)
                eval_log = {}
                if steps.evaluation_due(run):
                    with timeit("evaluate"):
                        eval_log = steps.evaluate(run)
                with timeit("log"):
                    steps.log(run, batch, train_log, eval_log)
                if steps.checkpoint_due(run):
                    with timeit("checkpoint"):
                        steps.checkpoint(run)
                if stop:
                    run.status = "stopped"
                    steps.say(
                        f"{stop.requested}: stopping at frame {run.frames} with a checkpoint; "
                        f"continue with resume={run.run_dir}"
                    )
                    break
            steps.save(run)
            steps.write_run_status(run, run.status, reason=stop.requested)
            steps.finish_update_check(run)
    finally:
        steps.close(run)
    if run.status == "finished" and cfg.logger.video:
        video = run.run_dir / "videos" / f"eval_{run.frames}.mp4"
        record_episode(cfg, run.agent.eval_policy, video)
    title = f"{cfg.algo.name} on {cfg.env.name}"
    plot_learning_curve(run.run_dir / "metrics.csv", run.run_dir / "learning_curve.png", title)
    return {
        "frames": run.frames,
        "last_eval_return": run.last_eval,
        "wall_time_s": time.perf_counter() - run.start,
        "status": run.status,
    }
