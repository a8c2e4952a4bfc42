"""Runs saved by an older version (commit 6d2230f, before the mechanism diagnostics) still load.

The fixtures under tests/data/ are tiny Pendulum runs (32-unit networks) written by that
version: config.yaml, metrics.csv and checkpoints/last.pt.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from torchrl_cdpp.app.agents import make_agent
from torchrl_cdpp.app.checkpoint import load_checkpoint
from torchrl_cdpp.app.config import structured_config
from torchrl_cdpp.app.envs import env_from_config
from torchrl_cdpp.app.evaluation import evaluate_checkpoint

from .test_train_app import TRAIN, metrics, run

DATA = Path(__file__).resolve().parents[1] / "data"
OLD_RUNS = {"cdpp": DATA / "run_6d2230f_cdpp", "td3": DATA / "run_6d2230f_td3"}


@pytest.mark.parametrize("algo", sorted(OLD_RUNS))
def test_an_older_checkpoint_loads_with_new_entries_at_their_defaults(algo):
    state = load_checkpoint(OLD_RUNS[algo] / "checkpoints" / "last.pt")
    assert "policy_temperatures" not in state["agent"]  # written before they existed
    cfg = structured_config(state["config"])
    assert cfg.env.reward_scale == 1.0 and cfg.checkpoint.buffer_dir is None
    env = env_from_config(cfg, seed=0)
    agent = make_agent(
        cfg, env.observation_spec["observation"].shape[-1], env.action_spec, torch.device("cpu")
    )
    agent.load_state_dict(state["agent"])
    for key, value in state["agent"]["loss"].items():
        assert torch.equal(agent.loss.state_dict()[key], value), key
    if algo == "cdpp":
        assert cfg.algo.eta == 0.05 and cfg.algo.beta == 1.0  # the run's own, fixed values
        assert agent.loss.eta_tuner is None
        assert agent.exploration_policy[1].sampling_entropy.item() == 1.0  # the new buffer
        assert agent.state_dict()["policy_temperatures"] == {}


def test_an_older_checkpoint_evaluates():
    result = evaluate_checkpoint(OLD_RUNS["cdpp"] / "checkpoints" / "last.pt", episodes=1)
    assert result["frames"] == 400 and len(result["returns"]) == 1


@pytest.mark.slow
def test_an_older_run_resumes_and_logs_the_new_diagnostics(tmp_path):
    run_dir = tmp_path / "old"
    shutil.copytree(OLD_RUNS["cdpp"], run_dir)
    # The buffer was not saved: it refills up to frame 600, then updates resume.
    proc = run(TRAIN, f"resume={run_dir}", "collector.total_frames=800", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    df = metrics(run_dir)
    assert df["step"].max() == 800
    new = df[df["step"] > 400]
    assert {"train/mellowmax_entropy", "train/sampling_entropy", "train/eta"} <= set(new["key"])
    assert "train/mellowmax_entropy" not in set(df[df["step"] <= 400]["key"])
