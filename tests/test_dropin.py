"""CDPPLoss where TorchRL users put DDPGLoss: n-step replay, shared trunks, renamed keys.

Each test runs the same data through TorchRL's ``DDPGLoss`` and ``CDPPLoss`` with CDPP's target
reduced to DDPG's (``noise_std=0``: every Monte Carlo set is its centre; ``alpha=0``: no
relative-entropy term), so that any difference is a difference in what the two losses honour.
"""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.envs import GymEnv, MultiStepTransform, StepCounter, TransformedEnv
from torchrl.modules import TanhModule
from torchrl.objectives import DDPGLoss

from torchrl_cdpp import CDPPLoss

from builders import make_actor, make_batch, make_critic, make_spec

GAMMA = 0.9


def ddpg_and_cdpp(actor, critic, **kwargs) -> tuple[DDPGLoss, CDPPLoss]:
    """The two losses on the same networks, CDPP's target reduced to DDPG's, per-sample outputs."""
    ddpg = DDPGLoss(actor, critic, delay_actor=True, delay_value=True, reduction="none", **kwargs)
    cdpp = CDPPLoss(actor, critic, noise_std=0.0, alpha=0.0, reduction="none", **kwargs)
    for loss in (ddpg, cdpp):
        loss.make_value_estimator(gamma=GAMMA)
    return ddpg, cdpp


def perturb_online(*modules: nn.Module) -> None:
    """Moves the online networks away from the targets both losses copied at construction."""
    with torch.no_grad():
        for module in modules:
            for param in module.parameters():
                param.add_(0.3 * torch.randn_like(param))


def targets(loss, data) -> torch.Tensor:
    return loss.loss_value(data.clone())[1]["target_value"]


# -- n-step returns through TorchRL's MultiStep on a replay buffer ----------------------------


def n_step_replay(n_steps: int):
    """Pendulum transitions, episodes cut at 12 steps, from TorchRL's n-step replay buffer."""
    env = TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=12))
    env.set_seed(0)
    rollout = env.rollout(40, break_when_any_done=False)  # random actions, 3 truncations
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100),
        sampler=SamplerWithoutReplacement(),
        transform=MultiStepTransform(n_steps, gamma=GAMMA),
        batch_size=32,
    )
    buffer.extend(rollout)
    return buffer.sample()


def test_n_step_targets_agree_with_ddpg_loss_on_torchrl_multistep_replay():
    data = n_step_replay(3)
    steps = data["steps_to_next_obs"]
    # Three-step windows, and the shorter ones that end at an episode's truncation.
    assert set(steps.tolist()) == {1, 2, 3} and (steps == 3).float().mean() > 0.6
    spec = make_spec(1, -2.0, 2.0)
    actor, critic = make_actor(spec), make_critic(n_act=1)
    ddpg, cdpp = ddpg_and_cdpp(actor, critic)
    perturb_online(actor, critic)  # the targets are the copies: both losses must use them
    expected = targets(ddpg, data)
    torch.testing.assert_close(targets(cdpp, data), expected, rtol=1e-6, atol=1e-6)
    # The entry is what both honour: without it both are back to the one-step discount.
    one_step = data.exclude("steps_to_next_obs")
    torch.testing.assert_close(targets(cdpp, one_step), targets(ddpg, one_step))
    moved = (targets(cdpp, one_step) - expected).abs() > 1e-3
    assert moved.tolist() == (steps > 1).tolist()


def test_the_loss_forwards_a_renamed_steps_to_next_obs_to_its_estimator():
    data = n_step_replay(3)
    data.rename_key_("steps_to_next_obs", "horizon")
    spec = make_spec(1, -2.0, 2.0)
    ddpg, cdpp = ddpg_and_cdpp(make_actor(spec), make_critic(n_act=1))
    cdpp.set_keys(steps_to_next_obs="horizon")
    assert cdpp.value_estimator.tensor_keys.steps_to_next_obs == "horizon"
    reference = data.clone().set("steps_to_next_obs", data["horizon"])
    torch.testing.assert_close(targets(cdpp, data), targets(ddpg, reference), rtol=1e-6, atol=1e-6)


def test_a_batch_without_steps_to_next_obs_is_a_one_step_batch_in_both():
    ddpg, cdpp = ddpg_and_cdpp(make_actor(), make_critic())
    data = make_batch((8,))
    data["next", "terminated"][:2] = True
    torch.testing.assert_close(targets(cdpp, data), targets(ddpg, data), rtol=1e-6, atol=1e-6)


# -- separate_losses: an actor and a critic that share a trunk --------------------------------


class QHead(nn.Module):
    def __init__(self, hidden: int, n_act: int) -> None:
        super().__init__()
        self.linear = nn.Linear(hidden + n_act, 1)

    def forward(self, hidden: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.linear(torch.cat([hidden, action], -1))


def shared_trunk_networks():
    """A DDPG actor and critic that read the observation through one trunk module."""
    trunk = nn.Sequential(nn.Linear(3, 16), nn.Tanh())
    actor_head, q_head = nn.Linear(16, 2), QHead(16, 2)
    encode = TensorDictModule(trunk, in_keys=["observation"], out_keys=["hidden"])
    actor = TensorDictSequential(
        encode,
        TensorDictModule(actor_head, in_keys=["hidden"], out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=["action"]),
    )
    critic = TensorDictSequential(
        encode,
        TensorDictModule(q_head, in_keys=["hidden", "action"], out_keys=["state_action_value"]),
    )
    return actor, critic, {"trunk": trunk, "actor_head": actor_head, "q_head": q_head}


def gradients(loss, term: str, data, parts: dict) -> dict[str, list]:
    """Each part's parameter gradients from ``loss``'s ``term`` alone (None: not reached)."""
    for part in parts.values():
        part.zero_grad(set_to_none=True)
    out = loss(data.clone())
    out[term].mean().backward()
    return {name: [p.grad for p in part.parameters()] for name, part in parts.items()}


@pytest.mark.parametrize("separate_losses", [False, True])
def test_separate_losses_routes_a_shared_trunk_as_ddpg_loss_does(separate_losses):
    actor, critic, parts = shared_trunk_networks()
    ddpg, cdpp = ddpg_and_cdpp(actor, critic, separate_losses=separate_losses)
    assert cdpp.separate_losses is separate_losses
    perturb_online(*parts.values())
    data = make_batch((16,))
    reached = {}
    for term in ("loss_value", "loss_actor"):
        ours, theirs = gradients(cdpp, term, data, parts), gradients(ddpg, term, data, parts)
        for name in parts:
            for mine, ref in zip(ours[name], theirs[name], strict=True):
                assert (mine is None) == (ref is None), (term, name)
                if mine is not None:
                    torch.testing.assert_close(mine, ref, rtol=1e-5, atol=1e-6)
        reached[term] = {name for name, grads in ours.items() if grads[0] is not None}
    # The actor's loss never moves the critic's own head; the critic's loss never the actor's.
    assert reached["loss_actor"] == {"trunk", "actor_head"}
    # With separate_losses the trunk is the actor's alone: the critic's loss leaves it.
    expected = {"q_head"} if separate_losses else {"trunk", "q_head"}
    assert reached["loss_value"] == expected


def test_separate_losses_is_a_switch():
    with pytest.raises(ValueError, match="separate_losses must be True or False, got 1"):
        CDPPLoss(make_actor(), make_critic(), separate_losses=1)
