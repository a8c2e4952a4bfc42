"""The three components inside TorchRL's Collector and replay buffers on a real environment."""

import math
import runpy
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, DoubleToFloat, GymEnv, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, Actor, TanhModule, ValueOperator
from torchrl.objectives import SoftUpdate

from torchrl_cdpp import BoltzmannSamplingActor, CDPPLoss

ROOT = Path(__file__).resolve().parents[1]
pytest.importorskip("gymnasium")


def make_env():
    env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(DoubleToFloat(), InitTracker()))
    env.set_seed(0)
    return env


def make_networks(env):
    n_obs, n_act = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    actor = TensorDictSequential(
        Actor(MLP(in_features=n_obs, out_features=n_act, num_cells=[32]), out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=["action"], spec=env.action_spec),
    )
    critic = ValueOperator(
        MLP(in_features=n_obs + n_act, out_features=1, num_cells=[32]),
        in_keys=["observation", "action"],
    )
    return actor, critic


def test_collector_buffer_and_updates_on_pendulum():
    env = make_env()
    actor, critic = make_networks(env)
    loss = CDPPLoss(actor, critic, action_spec=env.action_spec, num_samples=10)
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, tau=0.01)
    policy = BoltzmannSamplingActor.from_loss(loss, num_samples=20)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    # TorchRL's PrioritizedSampler needs its C++ extension, which the torchrl 0.14-0.15 wheels build
    # against another torch than 2.13; the loss's priority handling is tested in test_loss.py.
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=32)
    collector = Collector(env, policy, frames_per_batch=50, total_frames=300)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    n_updates = 0
    for data in collector:
        assert (data["action"] >= low).all() and (data["action"] <= high).all()
        buffer.extend(data.reshape(-1))
        for _ in range(5):
            batch = buffer.sample()
            out = loss(batch)
            (out["loss_actor"] + out["loss_value"]).backward()
            optim.step()
            optim.zero_grad()
            updater.step()
            assert batch["td_error"].shape == (32,)
            assert math.isfinite(out["loss_value"].item()) and math.isfinite(
                out["loss_actor"].item()
            )
            n_updates += 1
    collector.shutdown()
    assert len(buffer) == 300 and n_updates == 30
    # Evaluation is deterministic: two rollouts from the same seed give the same actions.
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        env.set_seed(1)
        r1 = env.rollout(20, policy)
        env.set_seed(1)
        r2 = env.rollout(20, policy)
    assert torch.equal(r1["action"], r2["action"])


def _readme_block(section: str) -> str:
    text = (ROOT / "README.md").read_text()
    body = text.split(f"## {section}", 1)[1]
    return body.split("```python", 1)[1].split("```", 1)[0]


# ~17 s of Pendulum steps and updates: in the full suite. The fast tier keeps the same TorchRL
# pieces (collector, replay buffer, SoftUpdate) in test_collector_buffer_and_updates_on_pendulum.
@pytest.mark.slow
def test_readme_pipeline_example_is_the_example_file_and_runs(capsys):
    example = ROOT / "examples" / "own_pipeline.py"
    code = example.read_text()
    assert _readme_block("Drop-in swap into your own TorchRL loop").strip() in code
    runpy.run_path(str(example), run_name="__main__")
    lines = [
        line for line in capsys.readouterr().out.splitlines() if line.startswith("loss_value=")
    ]
    assert len(lines) == 10
    for line in lines:
        values = [float(part.split("=")[1]) for part in line.split()]
        assert all(math.isfinite(v) for v in values)
