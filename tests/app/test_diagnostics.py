"""The paper's diagnostics (torchrl_cdpp/app/diagnostics.py) on policies with known answers."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_cdpp import BoltzmannSamplingActor
from torchrl_cdpp.app.diagnostics import policy_shift

from conftest import make_critic, make_spec


def linear_actor(weight: torch.Tensor) -> TensorDictModule:
    layer = torch.nn.Linear(3, 2, bias=False)
    with torch.no_grad():
        layer.weight.copy_(weight)
    return TensorDictModule(layer, in_keys=["observation"], out_keys=["action"])


def test_policy_shift_is_the_mean_distance_between_the_two_policies_actions():
    probe = TensorDict({"observation": torch.randn(64, 3)}, [64])
    weight = torch.randn(2, 3)
    delta = torch.randn(2, 3)
    first, actions = policy_shift(linear_actor(weight), probe, None)
    assert math.isnan(first)  # nothing to compare with yet
    shift, moved = policy_shift(linear_actor(weight + delta), probe, actions)
    # mu'(s) - mu(s) = delta s: the reference in float64, row by row.
    obs = probe["observation"].double()
    expected = sum(float((delta.double() @ obs[i]).norm()) for i in range(64)) / 64
    assert expected > 0.1
    assert math.isclose(shift, expected, rel_tol=1e-5)
    torch.testing.assert_close(
        moved.double(), obs @ (weight + delta).double().T, rtol=1e-5, atol=1e-5
    )


def test_an_unchanged_exploring_policy_has_no_shift():
    # Evaluated deterministically: the Boltzmann sampling (random) is not what is compared.
    actor = linear_actor(torch.randn(2, 3))
    policy = BoltzmannSamplingActor(actor, make_critic(), action_spec=make_spec(), noise_std=1.0)
    probe = TensorDict({"observation": torch.randn(32, 3)}, [32])
    _, actions = policy_shift(policy, probe, None)
    assert policy_shift(policy, probe, actions)[0] == 0.0
    assert not torch.equal(policy(probe.clone())["action"], actions)  # exploring, it does move
