"""replay_buffer.n_steps: n-step transitions from the collector, gamma**n in every algorithm."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded

from torchrl_cdpp.app.agents import make_agent
from torchrl_cdpp.app.algorithms import names, resolve_defaults
from torchrl_cdpp.app.bufferdump import dump_folder
from torchrl_cdpp.app.checkpoint import load_checkpoint
from torchrl_cdpp.app.collectors import make_collector, make_n_step_postproc
from torchrl_cdpp.app.hydra_store import config_dir, register_configs
from torchrl_cdpp.app.validation import validate_config

from .command_line import TRAIN, run_command_line

GAMMA = 0.9


def compose_cfg(*overrides: str):
    register_configs()
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose("config", overrides=["env=Pendulum-v1", *overrides])
    validate_config(cfg)
    resolve_defaults(cfg)
    return cfg


def collected_batch(n_steps: int, envs: int = 1) -> TensorDict:
    """The first batch of a sync collector: 20 steps of each of ``envs`` Pendulum envs, 8-step
    episodes, random actions."""
    cfg = compose_cfg(
        f"replay_buffer.n_steps={n_steps}",
        f"algo.gamma={GAMMA}",
        f"collector.env_per_collector={envs}",
        f"collector.frames_per_batch={20 * envs}",
        "env.max_episode_steps=8",
    )
    policy = TensorDictModule(torch.nn.Linear(3, 1), in_keys=["observation"], out_keys=["action"])
    torch.manual_seed(0)  # the random warm-up actions
    frames = 20 * envs
    collector = make_collector(
        cfg, policy, seed=0, total_frames=frames, init_random_frames=frames, policy_device="cpu"
    )
    try:
        assert (collector.postproc is None) == (n_steps == 1)
        return next(iter(collector))
    finally:
        collector.shutdown()


def test_one_step_runs_get_no_multistep():
    assert make_n_step_postproc(compose_cfg()) is None
    batch = collected_batch(1)
    assert "steps_to_next_obs" not in batch.keys()


@pytest.mark.parametrize("envs", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_the_collector_delivers_n_step_transitions_of_each_environment(envs):
    one, three = collected_batch(1, envs), collected_batch(3, envs)
    # [env, time]: a ParallelEnv's rows (slow tier: its processes), or one env's steps.
    if envs == 1:
        one, three = one.unsqueeze(0), three.unsqueeze(0)
    assert three.batch_size == one.batch_size == torch.Size([envs, 20])
    done = one["next", "done"].squeeze(-1)
    for env in range(envs):
        for t in range(20):
            # The window: up to 3 steps, not past the episode's last step nor the batch's.
            k = 1
            while k < 3 and t + k < 20 and not done[env, t + k - 1]:
                k += 1
            rewards = one["next", "reward"][env, t : t + k].squeeze(-1)
            expected = sum(GAMMA**i * r for i, r in enumerate(rewards))
            assert three["steps_to_next_obs"][env, t] == k, (env, t)
            torch.testing.assert_close(three["next", "reward"][env, t, 0], expected)
            torch.testing.assert_close(
                three["next", "observation"][env, t], one["next", "observation"][env, t + k - 1]
            )
    # Episodes of 8 steps and rows of 20: windows cut by episode ends and by the batch's end.
    assert set(three["steps_to_next_obs"].flatten().tolist()) == {1, 2, 3}
    # Returns are still logged where episodes end (done stays each step's own).
    assert torch.equal(three["next", "done"], one["next", "done"])


def critic_target(name: str, loss, batch: TensorDict) -> torch.Tensor:
    """The critic's target on ``batch`` as the algorithm's loss computes it (per sample or mean)."""
    batch = batch.clone()
    if name == "sac":
        return loss._compute_target_v2(batch)
    if name == "td3":
        return loss.value_loss(batch)[1]["target_value"]
    return loss.loss_value(batch)[1]["target_value"]


@pytest.mark.parametrize("name", names())
def test_every_algorithm_discounts_its_bootstrap_by_gamma_to_the_n(name):
    # With the same random draws, y(n) = R + gamma^n (1 - terminated) V' + (what does not
    # depend on n), so y(3) - y(2) = gamma * (y(2) - y(1)) whatever V' and the KL term are.
    cfg = compose_cfg(f"algo={name}", f"algo.gamma={GAMMA}", "network.hidden_sizes=[16]")
    spec = Bounded(-2 * torch.ones(1), 2 * torch.ones(1), (1,))
    agent = make_agent(cfg, 3, spec, torch.device("cpu"))
    batch = TensorDict(
        {
            "observation": torch.randn(32, 3),
            "action": spec.rand((32,)),
            ("next", "observation"): torch.randn(32, 3),
            ("next", "reward"): torch.randn(32, 1),
            ("next", "done"): torch.zeros(32, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(32, 1, dtype=torch.bool),
        },
        [32],
    )
    targets = []
    for n in (1, 2, 3):
        torch.manual_seed(1)
        targets.append(
            critic_target(name, agent.loss, batch.set("steps_to_next_obs", torch.full((32,), n)))
        )
    first, second = targets[1] - targets[0], targets[2] - targets[1]
    assert first.abs().min() > 1e-4
    torch.testing.assert_close(second, GAMMA * first, rtol=1e-4, atol=1e-5)


# -- through the app ------------------------------------------------------------------------

SHORT = [
    "env=Pendulum-v1",
    "collector.total_frames=600",
    "collector.init_random_frames=200",
    "collector.frames_per_batch=100",
    "logger.eval_iter=300",
    "logger.eval_episodes=1",
    "env.max_episode_steps=50",  # episode ends inside the batches, so windows are cut there
    "network.hidden_sizes=[32,32]",
    "replay_buffer.n_steps=3",
    "checkpoint.interval=300",
]


def dumped_steps(run_dir: Path) -> torch.Tensor:
    """The ``steps_to_next_obs`` of every transition in the run's buffer dump (its last one)."""
    frames = load_checkpoint(run_dir / "checkpoints" / "last.pt")["frames"]
    dump = dump_folder(run_dir / "checkpoints" / "buffer", frames)
    keys = json.loads((dump / "buffer.json").read_text())["keys"]
    tensors = torch.load(dump / "tensors.pt", weights_only=True)
    return tensors[str(keys.index(["steps_to_next_obs"]))]


@pytest.mark.slow
@pytest.mark.parametrize("algo", names())
def test_an_n_step_run_of_every_algorithm(tmp_path, monkeypatch, algo):
    run_dir = tmp_path / "run"
    fast = ["algo.num_samples=4", "algo.policy_num_samples=8"] if algo.startswith("cdpp") else []
    args = [*SHORT, f"algo={algo}", *fast, "checkpoint.save_buffer=true"]
    finished = run_command_line(TRAIN, *args, f"hydra.run.dir={run_dir}", monkeypatch=monkeypatch)
    assert finished.returncode == 0, finished.stderr[-3000:]
    df = pd.read_csv(run_dir / "metrics.csv")
    assert df[df["key"] == "eval/return"]["step"].tolist() == [300, 600]
    assert df[df["key"] == "train/loss_value"]["value"].notna().all()
    steps = dumped_steps(run_dir)
    assert len(steps) == 600 and set(steps.tolist()) == {1, 2, 3}
    assert (steps == 3).float().mean() > 0.9
    if algo == "cdpp":  # the n-step buffer dump is restored on a resume (its layout checked)
        more = ["collector.total_frames=800", f"resume={run_dir}"]
        again = run_command_line(TRAIN, *more, f"hydra.run.dir={run_dir}", monkeypatch=monkeypatch)
        assert again.returncode == 0, again.stderr[-3000:]
        # 800 transitions: the 600 restored and 200 new (not refilled from 600 on).
        assert len(dumped_steps(run_dir)) == 800
