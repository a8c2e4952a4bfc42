"""End-to-end runs of ``examples/cdpp.py`` and ``examples/evaluate.py`` as real processes."""

from __future__ import annotations

import math
import os
import re
import subprocess
from collections import Counter
from pathlib import Path

import pandas as pd
import pytest
import torch

from torchrl_cdpp.app.algorithms import names
from torchrl_cdpp.app.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

from . import forked
from .command_line import EVALUATE, TRAIN, run_command_line
from suite_environment import COMPILE_THREADS_FROM_ENV

# A few hundred frames, short episodes and small networks: every phase runs, quickly.
SMALL = [
    "collector.total_frames=600",
    "collector.init_random_frames=200",
    "collector.frames_per_batch=100",
    "logger.eval_iter=300",
    "logger.eval_episodes=1",
    "env.max_episode_steps=100",
    "network.hidden_sizes=[32,32]",
    "checkpoint.interval=300",
]


def run(
    script: Path, *args: str, cwd: Path, timeout: int = 240, env: dict | None = None
) -> subprocess.CompletedProcess:
    # ``env`` adds to the suite's environment; a None value removes that variable.
    env = {
        **os.environ,
        "WANDB_MODE": "offline",
        "WANDB_SILENT": "true",
        "OMP_NUM_THREADS": "1",
        **(env or {}),
    }
    env = {key: value for key, value in env.items() if value is not None}
    return forked.run(script, *args, env=env, cwd=cwd, timeout=timeout)


def train(
    tmp_path: Path,
    *args: str,
    run_dir: Path | None = None,
    timeout: int = 240,
    env: dict | None = None,
) -> tuple[Path, subprocess.CompletedProcess]:
    run_dir = run_dir or tmp_path / "run"
    proc = run(
        TRAIN, *SMALL, *args, f"hydra.run.dir={run_dir}", cwd=tmp_path, timeout=timeout, env=env
    )
    return run_dir, proc


def metrics(run_dir: Path) -> pd.DataFrame:
    return pd.read_csv(run_dir / "metrics.csv")


@pytest.fixture(scope="module")
def cheetah_run(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    tmp = tmp_path_factory.mktemp("cheetah")
    return train(tmp, "env=cheetah-run", "algo.num_samples=8")


@pytest.mark.slow
def test_cdpp_on_cheetah_run_writes_metrics_checkpoint_and_plot(cheetah_run):
    run_dir, proc = cheetah_run
    assert proc.returncode == 0, proc.stderr[-3000:]
    df = metrics(run_dir)
    assert list(df.columns) == ["step", "key", "value"]
    keys = set(df["key"])
    assert {"eval/return", "train/loss_value", "train/loss_actor", "time/fps"} <= keys
    # Episodes of 100 steps finish during collection, so train/return is logged too.
    assert "train/return" in keys
    assert sorted(df[df["key"] == "eval/return"]["step"]) == [300, 600]
    assert df[df["key"].str.startswith("train/loss")]["value"].notna().all()
    assert (run_dir / "learning_curve.png").stat().st_size > 1000
    assert (run_dir / "config.yaml").is_file()
    state = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    assert state["frames"] == 600 and state["config"]["env"]["name"] == "cheetah-run"
    assert "eval/return" in proc.stdout


@pytest.mark.slow
def test_resume_continues_the_frame_count(cheetah_run, tmp_path):
    run_dir, proc = cheetah_run
    assert proc.returncode == 0, proc.stderr[-3000:]
    # Repeating the original overrides is allowed; only the frame budget changes.
    args = [a for a in SMALL if not a.startswith("collector.total_frames")] + ["algo.num_samples=8"]
    resumed = run(
        TRAIN,
        *args,
        "collector.total_frames=900",
        f"resume={run_dir}",
        f"hydra.run.dir={tmp_path / 'new'}",
        cwd=tmp_path,
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    df = metrics(run_dir)
    evals = df[df["key"] == "eval/return"]["step"].tolist()
    assert evals == [300, 600, 900]  # one history, no duplicated steps
    assert load_checkpoint(run_dir / "checkpoints" / "last.pt")["frames"] == 900
    assert df.groupby(["step", "key"]).size().max() == 1


@pytest.mark.slow
def test_resume_refuses_a_different_task(cheetah_run, tmp_path, monkeypatch):
    run_dir, _ = cheetah_run
    monkeypatch.chdir(tmp_path)
    # In this process (a refusal before any work; a real process's refusals: test_rundir).
    proc = run_command_line(
        TRAIN,
        f"resume={run_dir}",
        "env.name=walker-walk",
        f"hydra.run.dir={tmp_path / 'x'}",
        monkeypatch=monkeypatch,
    )
    assert proc.returncode == 2
    assert "env.name" in proc.stderr and "resuming" in proc.stderr


@pytest.mark.slow
def test_evaluate_scores_a_checkpoint(cheetah_run, tmp_path):
    run_dir, _ = cheetah_run
    proc = run(
        EVALUATE,
        f"checkpoint={run_dir / 'checkpoints' / 'last.pt'}",
        "episodes=2",
        f"hydra.run.dir={tmp_path / 'eval'}",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "over 2 deterministic episodes" in proc.stdout


@pytest.mark.slow
def test_evaluate_writes_an_mp4_where_rendering_works(cheetah_run, tmp_path):
    from torchrl_cdpp.app.render import available_gl_backend

    if available_gl_backend() is None:
        pytest.skip("no headless OpenGL backend (EGL or OSMesa) renders on this machine")
    run_dir, _ = cheetah_run
    video = tmp_path / "episode.mp4"
    proc = run(
        EVALUATE,
        f"checkpoint={run_dir / 'checkpoints' / 'last.pt'}",
        "episodes=1",
        "video=true",
        f"video_path={video}",
        f"hydra.run.dir={tmp_path / 'eval'}",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    # A render that fails leaves a warning on stderr and no file, with exit status 0.
    assert video.is_file(), proc.stderr[-3000:]
    assert video.stat().st_size > 10_000


@pytest.mark.slow
def test_ddpg_on_a_gymnasium_mujoco_task_with_wandb_offline(tmp_path):
    run_dir, proc = train(
        tmp_path, "env.name=Hopper-v5", "algo=ddpg", "logger=wandb", "logger.mode=offline"
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    df = metrics(run_dir)
    assert {"eval/return", "train/loss_value"} <= set(df["key"])
    offline_runs = list((run_dir / "wandb").glob("offline-run-*"))
    assert offline_runs, f"no W&B offline run in {run_dir}"
    assert any(f.suffix == ".wandb" for f in offline_runs[0].iterdir())


class Payload:
    """Any pickled object: a safe load must refuse it (it could run code on unpickling)."""


def test_checkpoints_refuse_pickled_objects(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"agent": Payload()}, path)
    with pytest.raises(CheckpointError, match="refused"):
        load_checkpoint(path)
    good = save_checkpoint({"frames": 3, "w": torch.ones(2)}, tmp_path / "good.pt")
    assert load_checkpoint(good)["frames"] == 3
    assert not list(tmp_path.glob(".good.pt.tmp*"))


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["td3", "sac", "cdpp_b"])
def test_baselines_train_with_diagnostics(tmp_path, algo):
    run_dir, proc = train(tmp_path, "env=Pendulum-v1", f"algo={algo}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    df = metrics(run_dir)
    assert {"eval/return", "train/loss_value", "train/loss_actor", "diag/overestimation"} <= set(
        df["key"]
    )
    # Logged from the second evaluation on; the actor trained in between, so it moved.
    shifts = df[df["key"] == "diag/policy_shift"]["value"]
    assert len(shifts) > 0 and shifts.gt(0).all()


# CDPP compiles with Inductor, as users run it, with both temperatures automatic (eta's tuner in
# the compiled critic terms; beta adapts eagerly in the actor step), and with Inductor's default
# pool of compile workers: the suite compiles in-process elsewhere (tests/suite_environment.py),
# so this run is the one that goes the way a user's does. The baselines trace the same way with
# compile_backend=aot_eager (Dynamo and AOTAutograd, as Inductor gets them; no code generated):
# what they add (their steps and guards under Dynamo, the compiled Gaussian exploration policy) is
# tracing, and Inductor's code generation added 30-45 s a run under load on a 2-core machine. Not
# covered on a CPU since: Inductor's code for the baselines' loss terms and the Gaussian policy
# (the GPU check compiles DDPG's and TD3's, nothing compiles SAC's). Inductor's code for CDPP's
# update is checked against eager in test_update. TD3's update is traced the same way by the GPU
# check's dry run (td3_cudagraph_check: the app's make_agent and agent.compile, 16 updates, the
# policy delay checked), so it is not traced a second time here.
_COMPILED_RUN_ARGS = {"cdpp": ["algo.num_samples=4", "algo.eta=auto", "algo.beta=auto"]}
COMPILED_RUN_ALGOS = [name for name in names() if name != "td3"]


@pytest.mark.slow
@pytest.mark.parametrize("algo", COMPILED_RUN_ALGOS)
def test_compile_true_trains_with_both_steps_loss_terms_compiled(tmp_path, algo):
    # 400 learning frames at 0.05 updates per frame: 20 updates, 5 per batch.
    args = ["env=Pendulum-v1", f"algo={algo}", "compile=true", "optim.utd_ratio=0.05"]
    extra = _COMPILED_RUN_ARGS.get(algo, ["compile_backend=aot_eager"])
    # Dynamo logs each frame it starts tracing: each step's terms (and any frame that resumes
    # them after a graph break) traced more than once were retraced partway through the run,
    # which costs a compile (tens of seconds with Inductor) each time. Both steps' terms must be
    # in the log, so the check cannot pass on a log that lost them. (The collecting policy, which
    # TorchRL's collector compiles, is retraced once its reused tensordict holds the policy's
    # outputs: not ours.)
    env = {"TORCH_LOGS": "recompiles,dynamo"}
    if algo == "cdpp" and COMPILE_THREADS_FROM_ENV is None:
        env["TORCHINDUCTOR_COMPILE_THREADS"] = None  # Inductor's default: one worker a core
    run_dir, proc = train(tmp_path, *args, *extra, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    df = metrics(run_dir)
    for key in ("train/loss_value", "train/loss_actor"):
        values = df[df["key"] == key]["value"]
        assert len(values) == 4 and values.map(math.isfinite).all(), (key, values)
    traced = Counter(re.findall(r"torchdynamo start tracing (\S+) ", proc.stderr))
    terms = {name: n for name, n in traced.items() if "_terms" in name}
    assert {"_critic_terms", "_actor_terms"} <= set(terms), traced
    assert set(terms.values()) == {1}, terms


def test_a_partial_config_takes_the_schemas_defaults():
    from omegaconf import OmegaConf

    from torchrl_cdpp.app.config import structured_config

    saved = OmegaConf.create(
        {"algo": {"name": "ddpg", "tau": 0.002}, "collector": {"total_frames": 5000}}
    )
    merged = structured_config(saved)
    assert merged.collector.num_workers == 2  # a key the mapping does not have
    assert merged.algo.tau == 0.002 and merged.collector.total_frames == 5000
    assert "eta" not in merged.algo
