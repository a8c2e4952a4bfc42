"""CDPP in TorchRL's sota DDPG script (``sota-implementations/ddpg``) with only its two swaps.

``run_ddpg_script`` follows that script's ``make_ddpg_agent``, ``make_loss_module``,
``make_optimizer`` and training loop, scaled down: the actor is
``TensorDictSequential(MLP writing "param", TanhModule)`` with no ``spec`` (bounds [-1, 1],
TanhModule's default), the critic a ``ValueOperator`` reading ``["action", "observation"]``, and
both MLPs are lazy, initialised by one forward pass on a reset. The ``swap`` argument changes
exactly the script's two lines: the exploration wrapper and the loss class.
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    EnvCreator,
    GymEnv,
    InitTracker,
    ParallelEnv,
    RewardSum,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, AdditiveGaussianModule, TanhModule, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate

from torchrl_cdpp import BoltzmannSamplingActor, CDPPLoss

pytest.importorskip("gymnasium")

TASK = "HalfCheetah-v5"  # the script's default task family; its action bounds are [-1, 1]
HIDDEN = [64, 64]
FRAMES_PER_BATCH, TOTAL_FRAMES, INIT_RANDOM_FRAMES = 100, 500, 200
UTD_RATIO, BATCH_SIZE = 0.1, 64


def make_train_env() -> TransformedEnv:
    # make_environment + apply_env_transforms: one env in a ParallelEnv (serial for one).
    parallel = ParallelEnv(1, EnvCreator(lambda: GymEnv(TASK)), serial_for_single=True)
    parallel.set_seed(0)
    return TransformedEnv(
        parallel, Compose(InitTracker(), StepCounter(1000), DoubleToFloat(), RewardSum())
    )


def make_ddpg_model(env) -> tuple[nn.ModuleList, object]:
    """The networks of the script's make_ddpg_agent."""
    action_spec = env.action_spec_unbatched
    actor_net = MLP(num_cells=HIDDEN, out_features=action_spec.shape[-1], activation_class=nn.ReLU)
    actor = TensorDictSequential(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=["action"]),
    )
    qvalue = ValueOperator(
        in_keys=["action", "observation"],
        module=MLP(num_cells=HIDDEN, out_features=1, activation_class=nn.ReLU),
    )
    model = nn.ModuleList([actor, qvalue])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = env.reset()
        for net in model:
            net(td)
    return model, action_spec


def _target_moved(loss, start) -> bool:
    now = loss.target_value_network_params
    return all(not torch.equal(now[key], start[key]) for key in start.keys(True, True))


def run_ddpg_script(swap: str) -> dict:
    """The script with ``swap``: ``"ddpg"`` (as published), ``"online"`` or ``"target"``."""
    torch.manual_seed(0)
    train_env = make_train_env()
    model, action_spec = make_ddpg_model(train_env)

    # make_ddpg_agent's exploration wrapper, built before the loss.
    if swap == "ddpg":
        exploration_policy = TensorDictSequential(
            model[0],
            AdditiveGaussianModule(
                spec=action_spec, sigma_init=1.0, sigma_end=1.0, mean=0.0, std=0.1, safe=False
            ),
        )
    elif swap == "online":
        # Swap 2, online networks (the authors' released code).
        exploration_policy = BoltzmannSamplingActor(model[0], model[1], action_spec=action_spec)

    # make_loss_module. Swap 1: DDPGLoss -> CDPPLoss, same arguments.
    loss_class = DDPGLoss if swap == "ddpg" else CDPPLoss
    loss_module = loss_class(
        actor_network=model[0],
        value_network=model[1],
        loss_function="l2",
        delay_actor=True,
        delay_value=True,
    )
    loss_module.make_value_estimator(gamma=0.99)
    target_net_updater = SoftUpdate(loss_module, eps=0.995)

    if swap == "target":
        # Swap 2, the paper's target networks: needs the loss, so it comes after it.
        exploration_policy = BoltzmannSamplingActor.from_loss(loss_module)

    collector = Collector(
        train_env,
        exploration_policy,
        frames_per_batch=FRAMES_PER_BATCH,
        init_random_frames=INIT_RANDOM_FRAMES,
        total_frames=TOTAL_FRAMES,
    )
    replay_buffer = TensorDictReplayBuffer(
        storage=LazyMemmapStorage(10_000), batch_size=BATCH_SIZE, pin_memory=False
    )
    # make_optimizer
    critic_params = list(loss_module.value_network_params.flatten_keys().values())
    actor_params = list(loss_module.actor_network_params.flatten_keys().values())
    optimizer_actor = torch.optim.Adam(actor_params, lr=3e-4)
    optimizer_critic = torch.optim.Adam(critic_params, lr=3e-4)
    start = [p.detach().clone() for p in (*actor_params, *critic_params)]
    target_start = loss_module.target_value_network_params.detach().clone()

    num_updates = int(FRAMES_PER_BATCH * UTD_RATIO)
    collected_frames, q_losses, actor_losses, actions = 0, [], [], []
    for tensordict in collector:
        exploration_policy[1].step(tensordict.numel())
        collector.update_policy_weights_()
        tensordict = tensordict.reshape(-1)
        replay_buffer.extend(tensordict.cpu())
        collected_frames += tensordict.numel()
        if collected_frames > INIT_RANDOM_FRAMES:
            actions.append(tensordict["action"])
        if collected_frames >= INIT_RANDOM_FRAMES:
            for _ in range(num_updates):
                sampled_tensordict = replay_buffer.sample().clone()
                q_loss, *_ = loss_module.loss_value(sampled_tensordict)
                optimizer_critic.zero_grad()
                q_loss.backward()
                optimizer_critic.step()
                actor_loss, *_ = loss_module.loss_actor(sampled_tensordict)
                optimizer_actor.zero_grad()
                actor_loss.backward()
                optimizer_actor.step()
                q_losses.append(q_loss.item())
                actor_losses.append(actor_loss.item())
                target_net_updater.step()
    collector.shutdown()

    # The script's evaluation: the exploration policy, deterministic.
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        rollout = train_env.rollout(50, exploration_policy, break_when_any_done=True)
        deterministic = model[0](rollout.select("observation").clone())["action"]
    train_env.close()
    # The optimisers also hold the TanhModule's bound buffers, which never change.
    moved = [
        not torch.equal(a, b)
        for a, b in zip(start, (*actor_params, *critic_params), strict=True)
        if b.requires_grad
    ]
    return {
        "loss": loss_module,
        "policy": exploration_policy,
        "q_losses": q_losses,
        "actor_losses": actor_losses,
        "actions": torch.cat(actions),
        "all_moved": all(moved),
        "target_moved": _target_moved(loss_module, target_start),
        # Up to float rounding: one state per step there, the whole rollout at once here.
        "eval_is_actor": torch.allclose(rollout["action"], deterministic, rtol=0, atol=1e-6),
    }


# The fast tier keeps the paper's swap (the target networks explore); the published script and
# the online variant run in the full suite (each ~5-9 s of HalfCheetah steps and updates).
@pytest.mark.parametrize(
    "swap",
    [
        pytest.param("ddpg", marks=pytest.mark.slow),
        pytest.param("online", marks=pytest.mark.slow),
        "target",
    ],
)
def test_sota_ddpg_script_trains_with_only_the_two_swaps(swap: str) -> None:
    out = run_ddpg_script(swap)
    expected_updates = (TOTAL_FRAMES - INIT_RANDOM_FRAMES) // FRAMES_PER_BATCH + 1
    assert len(out["q_losses"]) == expected_updates * int(FRAMES_PER_BATCH * UTD_RATIO)
    assert all(math.isfinite(v) for v in out["q_losses"] + out["actor_losses"])
    assert out["all_moved"], "every actor and critic parameter must have been updated"
    assert out["target_moved"], "SoftUpdate must have moved the target critic"
    assert out["eval_is_actor"], "evaluation must return the actor's own action"
    actions = out["actions"]
    assert (actions >= -1).all() and (actions <= 1).all()
    if swap != "ddpg":
        loss, policy = out["loss"], out["policy"]
        # The actor carries no spec: the bounds are the TanhModule's, [-1, 1].
        assert getattr(loss.actor_network, "spec", None) is None
        assert loss.action_low.unique().tolist() == [-1.0]
        assert loss.action_high.unique().tolist() == [1.0]
        assert isinstance(policy, BoltzmannSamplingActor)
        # Both swap-2 variants clamp their candidates to the same [-1, 1].
        assert policy[1].low.unique().tolist() == [-1.0]
        assert policy[1].high.unique().tolist() == [1.0]
    if swap == "online":
        # The exploring actor is the loss's online actor: it explores with the trained weights.
        explored = dict(policy[0].named_parameters()) | dict(policy[0].named_buffers())
        for key, value in loss.actor_network_params.flatten_keys(".").items():
            assert torch.equal(explored[key], value)
