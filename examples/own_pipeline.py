"""CDPP in a plain TorchRL DDPG-style loop: the README's "own pipeline" example, runnable.

The loop is TorchRL's DDPG recipe; only two lines differ from it (marked "swap").
"""

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, DoubleToFloat, GymEnv, InitTracker, TransformedEnv
from torchrl.modules import MLP, Actor, TanhModule, ValueOperator
from torchrl.objectives import SoftUpdate

from torchrl_cdpp import BoltzmannSamplingActor, CDPPLoss

torch.manual_seed(0)
env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(DoubleToFloat(), InitTracker()))
env.set_seed(0)
n_obs, n_act = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]

actor = TensorDictSequential(
    Actor(MLP(in_features=n_obs, out_features=n_act, num_cells=[64, 64]), out_keys=["param"]),
    TanhModule(in_keys=["param"], out_keys=["action"], spec=env.action_spec),
)
critic = ValueOperator(
    MLP(in_features=n_obs + n_act, out_features=1, num_cells=[64, 64]),
    in_keys=["observation", "action"],
)

loss = CDPPLoss(actor, critic)  # swap 1: was DDPGLoss(actor, critic); bounds from the TanhModule
loss.make_value_estimator(gamma=0.99)
updater = SoftUpdate(loss, tau=5e-3)
# swap 2: was TensorDictSequential(actor, AdditiveGaussianModule(...))
policy = BoltzmannSamplingActor.from_loss(loss)

optim_actor = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=5e-5)
optim_critic = torch.optim.Adam(loss.value_network_params.values(True, True), lr=5e-4)
collector = Collector(env, policy, frames_per_batch=100, total_frames=1_000, init_random_frames=200)
buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000), batch_size=64)

for data in collector:
    buffer.extend(data.reshape(-1))
    policy[1].step(data.numel())
    for _ in range(data.numel() // 10):
        out = loss(buffer.sample())
        # loss_actor only reaches the actor and loss_value only the critic: one backward.
        (out["loss_actor"] + out["loss_value"]).backward()
        optim_actor.step()
        optim_critic.step()
        optim_actor.zero_grad()
        optim_critic.zero_grad()
        updater.step()
    print(f"loss_value={out['loss_value'].item():.3f} loss_actor={out['loss_actor'].item():.3f}")
collector.shutdown()
