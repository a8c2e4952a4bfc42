"""Long runs survive faults: kills, pre-emption signals, non-finite values, W&B outages."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pandas as pd
import pytest
import torch

from torchrl_cdpp.app import checkpoint as ckpt_module
from torchrl_cdpp.app.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

from . import forked

ROOT = Path(__file__).resolve().parents[2]
TRAIN = ROOT / "examples" / "cdpp.py"

# Pendulum: 200-step episodes, cheap steps; small networks so each phase is quick.
BASE = [
    "env=Pendulum-v1",
    "collector.init_random_frames=200",
    "collector.frames_per_batch=100",
    "logger.eval_iter=400",
    "logger.eval_episodes=1",
    "network.hidden_sizes=[32,32]",
    "algo.num_samples=4",
    "algo.policy_num_samples=8",
]


def child_env(**extra: str) -> dict:
    return {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "WANDB_SILENT": "true",
        **extra,
    }


def start(run_dir: Path, *args: str, **env: str) -> forked.Started | subprocess.Popen:
    args = [*BASE, *args, f"hydra.run.dir={run_dir}"]
    return forked.start(TRAIN, *args, env=child_env(**env), cwd=run_dir.parent)


def run(run_dir: Path, *args: str, timeout: int = 240, **env: str) -> subprocess.CompletedProcess:
    args = [*BASE, *args, f"hydra.run.dir={run_dir}"]
    return forked.run(TRAIN, *args, env=child_env(**env), cwd=run_dir.parent, timeout=timeout)


def wait_for(predicate, proc, timeout: float = 180) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if proc.poll() is not None:
            raise AssertionError(f"training exited early: {proc.communicate()[1][-2000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError("timed out waiting for the training process")
        time.sleep(0.2)


def logged_steps(run_dir: Path, key: str) -> list[int]:
    df = pd.read_csv(run_dir / "metrics.csv")
    return df[df["key"] == key]["step"].tolist()


@pytest.mark.slow
def test_kill_9_then_resume_continues_with_one_history(tmp_path):
    run_dir = tmp_path / "run"
    proc = start(run_dir, "collector.total_frames=1200", "checkpoint.interval=400")
    ckpt = run_dir / "checkpoints" / "last.pt"
    # Kill -9 once a checkpoint exists and the run has moved past it.
    wait_for(lambda: ckpt.exists() and len(logged_steps(run_dir, "time/fps")) >= 6, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    saved = load_checkpoint(ckpt)["frames"]  # the previous checkpoint is intact and loadable
    assert saved >= 400
    resumed = run(tmp_path / "unused", f"resume={run_dir}", "collector.total_frames=1200")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "refilling" in resumed.stdout  # the buffer was not saved: a note says so
    assert load_checkpoint(ckpt)["frames"] == 1200
    assert logged_steps(run_dir, "eval/return") == [400, 800, 1200]
    df = pd.read_csv(run_dir / "metrics.csv")
    assert df.groupby(["step", "key"]).size().max() == 1


@pytest.mark.slow
def test_sigterm_writes_a_checkpoint_and_exits_cleanly(tmp_path):
    run_dir = tmp_path / "run"
    proc = start(run_dir, "collector.total_frames=100000", "checkpoint.interval=100000")
    wait_for(
        lambda: (run_dir / "metrics.csv").exists() and len(logged_steps(run_dir, "time/fps")) >= 4,
        proc,
    )
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-3000:]
    assert "SIGTERM" in out and "stopped" in out
    frames = load_checkpoint(run_dir / "checkpoints" / "last.pt")["frames"]
    assert 400 <= frames < 100000
    assert logged_steps(run_dir, "time/fps")[-1] == frames  # logs flushed up to the stop


@pytest.mark.slow
def test_sigint_is_handled_like_sigterm(tmp_path):
    run_dir = tmp_path / "run"
    proc = start(run_dir, "collector.total_frames=100000")
    wait_for(
        lambda: (run_dir / "metrics.csv").exists() and len(logged_steps(run_dir, "time/fps")) >= 3,
        proc,
    )
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-3000:]
    assert "SIGINT" in out
    assert (run_dir / "checkpoints" / "last.pt").is_file()


@pytest.mark.slow
def test_saved_buffer_is_restored_on_resume(tmp_path):
    run_dir = tmp_path / "run"
    first = run(run_dir, "collector.total_frames=400", "checkpoint.save_buffer=true")
    assert first.returncode == 0, first.stderr[-3000:]
    assert (run_dir / "checkpoints" / "buffer").is_dir()
    resumed = run(tmp_path / "unused", f"resume={run_dir}", "collector.total_frames=800")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "refilling" not in resumed.stdout
    assert load_checkpoint(run_dir / "checkpoints" / "last.pt")["frames"] == 800


@pytest.mark.slow
def test_non_finite_loss_stops_with_a_diagnostic_checkpoint(tmp_path):
    # Every key is bounded, so no valid config diverges within a test's budget (a learning rate
    # of 1e30 is refused up front now): the run's critic is made non-finite after it is built,
    # and the loop's own check must stop it at the next update, with its diagnostic checkpoint.
    from omegaconf import OmegaConf

    from torchrl_cdpp.app.config import structured_config
    from torchrl_cdpp.app.faults import NonFiniteError
    from torchrl_cdpp.app.trainer import start

    cfg = structured_config(
        OmegaConf.create(
            {
                "algo": {"name": "cdpp", "num_samples": 4, "policy_num_samples": 8},
                "env": {"name": "Pendulum-v1"},
                "collector": {
                    "init_random_frames": 200,
                    "frames_per_batch": 100,
                    "total_frames": 600,
                },
                "network": {"hidden_sizes": [32, 32]},
                "logger": {"eval_iter": 400, "eval_episodes": 1},
            }
        )
    )
    trainer = start(cfg, tmp_path)
    try:
        with torch.no_grad():
            next(iter(trainer.agent.critic_params.values(True, True))).fill_(float("nan"))
        batches = iter(trainer.collector)
        with pytest.raises(NonFiniteError, match="is not finite at frame"):
            while (batch := trainer.collect(batches)) is not None:
                trainer.learn(batch)
    finally:
        trainer.close()
    assert (tmp_path / "checkpoints" / "nonfinite.pt").is_file()


@pytest.mark.slow
def test_unreachable_wandb_falls_back_to_offline(tmp_path):
    run_dir = tmp_path / "run"
    proc = run(
        run_dir,
        "collector.total_frames=400",
        "logger=wandb",
        "logger.mode=online",
        timeout=300,
        # A closed port on this machine: the W&B client cannot connect.
        WANDB_API_KEY="x" * 40,
        WANDB_BASE_URL="http://127.0.0.1:9",
        WANDB_INIT_TIMEOUT="10",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "offline" in proc.stderr
    assert list((run_dir / "wandb").glob("offline-run-*"))


# Same seed, one thread, same metrics: test_behaviour's runs are compared row by row, bit for bit,
# with recorded ones (or, where those do not apply, with runs of the recorded commit here; it
# skips only in a shallow clone on a machine unlike the recorded ones). test_update checks the
# same seed gives the same parameters for every algorithm, in the fast tier.


def test_a_crash_while_saving_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    save_checkpoint({"frames": 1, "w": torch.zeros(3)}, path)

    def torn_save(obj, f, *args, **kwargs):
        f.write(b"partial bytes")
        raise OSError("disk full")

    monkeypatch.setattr(ckpt_module.torch, "save", torn_save)
    with pytest.raises(CheckpointError, match="disk full"):
        save_checkpoint({"frames": 2, "w": torch.ones(3)}, path)
    monkeypatch.undo()
    assert load_checkpoint(path)["frames"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]
