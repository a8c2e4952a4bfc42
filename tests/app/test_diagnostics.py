"""The paper's diagnostics (torchrl_cdpp/app/diagnostics.py) on policies with known answers."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_cdpp import BoltzmannSamplingActor
from torchrl_cdpp.app.diagnostics import policy_shift

from builders import make_critic, make_spec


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


# -- the landscape probe: diag/action_grad_norm and diag/local_curvature ------------------------


class _QuadraticPsi(torch.nn.Module):
    """Psi(s, a) = -k ||a - c||^2: gradient -2k (a - c), and a known mean over noisy actions."""

    def __init__(self, k: float, centre: torch.Tensor) -> None:
        super().__init__()
        self.k, self.centre = k, centre

    def forward(self, obs, action):
        return -self.k * (action - self.centre).pow(2).sum(-1, keepdim=True)


def test_landscape_of_a_quadratic_critic_has_its_gradient_and_curvature():
    from torchrl_cdpp.app.diagnostics import LANDSCAPE_NOISE_STD, action_landscape, landscape_noise

    centre = torch.tensor([0.2, -0.1])
    critic = TensorDictModule(
        _QuadraticPsi(3.0, centre),
        in_keys=["observation", "action"],
        out_keys=["state_action_value"],
    )
    probe = TensorDict({"observation": torch.randn(4000, 3)}, [4000])
    actions = torch.rand(4000, 2) * 0.6 - 0.3  # far from the bounds: no clamping
    noise = landscape_noise(4000, 2, seed=1)
    low, high = -torch.ones(2), torch.ones(2)
    value = lambda td: critic(td)["state_action_value"].squeeze(-1)  # noqa: E731
    grad_norm, curvature = action_landscape(value, probe, actions, noise, low, high)
    expected_grad = float((2 * 3.0 * (actions - centre)).norm(dim=-1).mean())
    assert math.isclose(grad_norm, expected_grad, rel_tol=1e-5)
    # E[-k||a + e - c||^2] = -k||a - c||^2 - k * d * sigma^2, so the curvature is k * d * sigma^2.
    assert math.isclose(curvature, 3.0 * 2 * LANDSCAPE_NOISE_STD**2, rel_tol=0.05)
    # value_scale divides both.
    halved = action_landscape(value, probe, actions, noise, low, high, value_scale=2.0)
    assert math.isclose(halved[0], grad_norm / 2, rel_tol=1e-6)
    assert math.isclose(halved[1], curvature / 2, rel_tol=1e-6)


def test_every_algorithm_gives_the_landscape_probe_its_online_critic():
    # The probe is the same for every arm of a suite: each registered algorithm's agent answers it,
    # and no parameter's .grad is written by it.
    from omegaconf import OmegaConf
    from torchrl.data import Bounded

    from torchrl_cdpp.app.agents import make_agent
    from torchrl_cdpp.app.algorithms import names
    from torchrl_cdpp.app.config import structured_config
    from torchrl_cdpp.app.diagnostics import action_landscape, landscape_noise

    spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
    probe = TensorDict({"observation": torch.randn(32, 3)}, [32])
    for name in names():
        cfg = structured_config(OmegaConf.create({"algo": {"name": name}}))
        cfg.network.hidden_sizes = [16]
        agent = make_agent(cfg, 3, spec, torch.device("cpu"))
        _, actions = policy_shift(agent.eval_policy, probe, None)
        result = action_landscape(
            agent.critic_value,
            probe,
            actions,
            landscape_noise(32, 2, seed=0),
            spec.space.low,
            spec.space.high,
        )
        assert all(math.isfinite(v) for v in result) and result[0] > 0, name
        assert all(p.grad is None for p in agent.loss.parameters()), name
