"""Scale-out: batched environments, multi-process collectors, Ray, cluster launcher presets."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict.nn import TensorDictModule

from torchrl_cdpp.app.collectors import make_collector
from torchrl_cdpp.app.config import ConfigError, config_dir, register_configs, validate_config

ROOT = Path(__file__).resolve().parents[2]
TRAIN = ROOT / "examples" / "cdpp.py"

SMALL = [
    "env=Pendulum-v1",
    "collector.total_frames=1600",
    "collector.init_random_frames=400",
    "collector.frames_per_batch=200",
    "logger.eval_iter=800",
    "logger.eval_episodes=1",
    "network.hidden_sizes=[32,32]",
    "algo.num_samples=4",
    "algo.policy_num_samples=8",
]


def train(tmp_path: Path, *args: str) -> tuple[Path, subprocess.CompletedProcess]:
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, str(TRAIN), *SMALL, *args, f"hydra.run.dir={run_dir}"],
        cwd=tmp_path,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    return run_dir, proc


def check_trained(run_dir: Path, proc: subprocess.CompletedProcess) -> pd.DataFrame:
    assert proc.returncode == 0, proc.stderr[-3000:]
    df = pd.read_csv(run_dir / "metrics.csv")
    assert df[df["key"] == "eval/return"]["step"].tolist() == [800, 1600]
    assert df[df["key"] == "train/loss_value"]["value"].notna().all()
    return df


@pytest.mark.slow
def test_batched_envs_with_the_boltzmann_policy(tmp_path):
    run_dir, proc = train(tmp_path, "collector.env_per_collector=2")
    df = check_trained(run_dir, proc)
    # Two envs of 200-step episodes: returns of finished episodes are logged.
    assert "train/return" in set(df["key"])


@pytest.mark.slow
def test_multi_sync_with_two_workers_and_two_envs_each(tmp_path):
    run_dir, proc = train(
        tmp_path,
        "collector.kind=multi_sync",
        "collector.num_workers=2",
        "collector.env_per_collector=2",
    )
    check_trained(run_dir, proc)


@pytest.mark.slow
def test_multi_async_collects_and_trains(tmp_path):
    run_dir, proc = train(tmp_path, "collector.kind=multi_async", "collector.num_workers=2")
    check_trained(run_dir, proc)


@pytest.mark.slow
def test_ray_collector_trains_on_a_local_ray_instance(tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[ray]')")
    run_dir, proc = train(tmp_path, "collector.kind=ray", "collector.num_workers=2")
    check_trained(run_dir, proc)


def _compose(*overrides: str):
    register_configs()
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return compose("config", overrides=list(overrides))


@pytest.mark.parametrize("kind", ["sync", "multi_sync", "ray"])
def test_new_weights_reach_the_collecting_policy_before_the_next_batch(kind):
    if kind == "ray":
        pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[ray]')")
    cfg = _compose(
        "env=Pendulum-v1",
        f"collector.kind={kind}",
        "collector.num_workers=2",
        "collector.frames_per_batch=20",
    )
    # A constant policy: every action of a batch shows which weights collected it.
    linear = torch.nn.Linear(3, 1)
    with torch.no_grad():
        linear.weight.zero_()
        linear.bias.fill_(0.5)
    policy = TensorDictModule(linear, in_keys=["observation"], out_keys=["action"])
    collector = make_collector(
        cfg, policy, seed=0, total_frames=60, init_random_frames=0, policy_device="cpu"
    )
    try:
        batches = iter(collector)
        assert torch.allclose(next(batches)["action"], torch.tensor(0.5))
        with torch.no_grad():
            linear.bias.fill_(-1.0)
        collector.update_policy_weights_()
        assert torch.allclose(next(batches)["action"], torch.tensor(-1.0))
    finally:
        collector.shutdown()
        if kind == "ray":  # the local instance started in this process: free its CPUs
            import ray

            ray.shutdown()


def test_ray_needs_a_cpu_learner():
    with pytest.raises(ConfigError, match="device='cuda' is invalid"):
        validate_config(_compose("collector.kind=ray", "device=cuda"))


def test_frames_per_batch_must_split_across_workers_and_envs():
    register_configs()
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(
            "config",
            overrides=[
                "collector.kind=multi_sync",
                "collector.num_workers=3",
                "collector.frames_per_batch=100",
            ],
        )
    with pytest.raises(ConfigError, match="collector.frames_per_batch"):
        validate_config(cfg)


@pytest.mark.parametrize(
    "launcher, plugin, key",
    [
        ("local", "hydra_plugins.hydra_joblib_launcher", "n_jobs"),
        ("slurm", "hydra_plugins.hydra_submitit_launcher", "timeout_min"),
    ],
)
def test_cluster_launcher_presets_compose(launcher, plugin, key):
    try:
        found = importlib.util.find_spec(plugin) is not None
    except ModuleNotFoundError:  # no hydra_plugins package at all
        found = False
    if not found:
        pytest.skip(f"{plugin} is not installed (pip install -e '.[cluster]')")
    register_configs()
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose("config", overrides=[f"hydra/launcher={launcher}"], return_hydra_config=True)
    assert key in cfg.hydra.launcher
