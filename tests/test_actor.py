"""BoltzmannSamplingActor: Algorithm 2 / eq. 22 exploration and deterministic evaluation."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TanhModule

from torchrl_cdpp import BoltzmannSamplingActor, BoltzmannSamplingModule, CDPPLoss
from torchrl_cdpp.actor import boltzmann_sample

from builders import make_actor, make_critic, make_spec

TARGET = torch.tensor([0.5, -0.3])


class QuadraticCritic(torch.nn.Module):
    """Psi(s, a) = -scale * ||a - a*||^2: better actions are closer to a* = TARGET."""

    def __init__(self, scale=50.0):
        super().__init__()
        self.scale = scale

    def forward(self, obs, action):
        return -self.scale * (action - TARGET).pow(2).sum(-1, keepdim=True)


def quadratic_critic(scale=50.0):
    return TensorDictModule(
        QuadraticCritic(scale), in_keys=["observation", "action"], out_keys=["state_action_value"]
    )


class ConstantActor(torch.nn.Module):
    def forward(self, obs):
        return torch.zeros(*obs.shape[:-1], 2)


def constant_actor():
    return TensorDictModule(ConstantActor(), in_keys=["observation"], out_keys=["action"])


def obs(*batch):
    return TensorDict({"observation": torch.randn(*batch, 3)}, list(batch))


def test_shaped_like_torchrl_exploration_policies(spec):
    policy = BoltzmannSamplingActor(make_actor(spec), make_critic(), action_spec=spec)
    assert isinstance(policy, TensorDictSequential) and len(policy) == 2
    assert isinstance(policy[1], BoltzmannSamplingModule)
    policy[1].step(10)  # the annealing hook of TorchRL's exploration modules


@pytest.mark.parametrize("batch", [(), (1,), (7,), (2, 3)])
def test_any_batch_shape_within_bounds_and_without_graph(batch):
    spec = make_spec(low=-0.2, high=0.4)
    policy = BoltzmannSamplingActor(
        make_actor(spec), make_critic(), action_spec=spec, noise_std=1.0
    )
    action = policy(obs(*batch))["action"]
    assert action.shape == (*batch, 2)
    assert (action >= -0.2).all() and (action <= 0.4).all()
    assert not action.requires_grad


def test_deterministic_at_evaluation_is_exactly_the_actor(spec):
    actor = make_actor(spec)
    policy = BoltzmannSamplingActor(actor, make_critic(), action_spec=spec)
    td = obs(16)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a1 = policy(td.clone())["action"]
        a2 = policy(td.clone())["action"]
    expected = actor(td.clone())["action"]
    assert torch.equal(a1, expected) and torch.equal(a2, expected)


def test_random_exploration_differs_from_the_actor(spec):
    actor = make_actor(spec)
    policy = BoltzmannSamplingActor(actor, make_critic(), action_spec=spec)
    td = obs(64)
    with set_exploration_type(ExplorationType.RANDOM):
        explored = policy(td.clone())["action"]
    assert not torch.allclose(explored, actor(td.clone())["action"])


def _mean_distance(beta, n=4000):
    spec = make_spec()
    policy = BoltzmannSamplingActor(
        constant_actor(),
        quadratic_critic(),
        action_spec=spec,
        num_samples=50,
        noise_std=0.3,
        beta=beta,
    )
    action = policy(obs(n))["action"]
    return (action - TARGET).norm(dim=-1).mean().item(), action


def test_shifts_toward_better_actions_as_beta_grows():
    d0, _ = _mean_distance(0.0)
    d1, _ = _mean_distance(1.0)
    d10, _ = _mean_distance(10.0)
    d1000, _ = _mean_distance(1000.0)
    assert d0 > d1 > d10 > d1000


def test_unbiased_as_beta_goes_to_zero():
    # beta = 0 draws a candidate uniformly: the mean action is the centre (0, 0).
    _, action = _mean_distance(0.0, n=20000)
    assert action.mean(0).abs().max() < 0.01
    assert abs(action.std(0).mean() - 0.3 * (50 / 51) ** 0.5) < 0.01


def test_boltzmann_sample_frequencies_match_softmax():
    psi = torch.tensor([1.0, 2.0, 0.0, 2.5]).expand(100_000, 4)
    cands = torch.arange(4.0).view(1, 4, 1).expand(100_000, 4, 1)
    drawn = boltzmann_sample(cands, psi, beta=1.3).squeeze(-1).long()
    freq = torch.bincount(drawn, minlength=4).float() / 100_000
    torch.testing.assert_close(freq, torch.softmax(1.3 * psi[0], -1), atol=6e-3, rtol=0)


def test_large_psi_does_not_overflow():
    spec = make_spec()
    policy = BoltzmannSamplingActor(constant_actor(), quadratic_critic(scale=1e6), action_spec=spec)
    assert torch.isfinite(policy(obs(32))["action"]).all()


def test_from_loss_explores_with_target_networks_and_evaluates_with_online_actor():
    spec = make_spec()
    loss = CDPPLoss(make_actor(spec), make_critic())
    policy = BoltzmannSamplingActor.from_loss(loss, noise_std=0.0)  # use_target=True: the paper
    td = obs(8)
    with torch.no_grad():
        for p in loss.actor_network_params.values(True, True):
            p.add_(0.5)  # online actor moves away from its target copy
    online = loss.actor_network(td.clone())["action"]
    with set_exploration_type(ExplorationType.RANDOM):
        explored = policy(td.clone())["action"]
    with loss.target_actor_network_params.to_module(loss.actor_network):
        target = loss.actor_network(td.clone())["action"]
    torch.testing.assert_close(explored, target)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(policy(td.clone())["action"], online)
    # use_target=False explores around the online actor.
    online_policy = BoltzmannSamplingActor.from_loss(loss, use_target=False, noise_std=0.0)
    torch.testing.assert_close(online_policy(td.clone())["action"], online)


def test_target_updates_are_seen_by_reference():
    from torchrl.objectives import HardUpdate

    loss = CDPPLoss(make_actor(), make_critic())
    policy = BoltzmannSamplingActor.from_loss(loss, noise_std=0.0)
    td = obs(4)
    before = policy(td.clone())["action"]
    with torch.no_grad():
        for p in loss.actor_network_params.values(True, True):
            p.add_(0.5)
    HardUpdate(loss, value_network_update_interval=1).step()
    after = policy(td.clone())["action"]
    assert not torch.allclose(before, after)


def test_noise_std_annealing_schedule():
    module = annealed_module(annealing_num_steps=100)
    module.step(50)
    assert module.noise_std == pytest.approx(0.25)
    module.step(500)
    assert module.noise_std == pytest.approx(0.1)


def test_setting_noise_std_makes_it_constant_and_reaches_the_exploring_calls():
    module = annealed_module(annealing_num_steps=100)
    module.step(50)
    buffer = module.current_noise_std
    module.noise_std = 0.2
    assert module.noise_std == pytest.approx(0.2)
    assert module.current_noise_std is buffer and buffer.item() == pytest.approx(0.2)
    module.step(500)  # the schedule no longer moves it
    assert module.noise_std == pytest.approx(0.2) and buffer.item() == pytest.approx(0.2)
    with pytest.raises(ValueError, match="noise_std"):
        module.noise_std = -1.0


def annealed_module(**kwargs) -> BoltzmannSamplingModule:
    kwargs = {"noise_std": 0.4, "noise_std_end": 0.1, "annealing_num_steps": 700, **kwargs}
    return BoltzmannSamplingModule(make_critic(), action_spec=make_spec(), **kwargs)


def test_the_schedule_lives_in_buffers_updated_in_place():
    module = annealed_module()
    noise, frames = module.current_noise_std, module.annealed_frames
    total = 0
    for step in (1, 3, 100, 7, 250, 13, 500):
        module.step(step)
        total += step
        exact = 0.4 + min(total / 700, 1.0) * (0.1 - 0.4)  # the Python float of earlier versions
        assert module.noise_std == exact
        # The copy the exploring calls use: that float in the critic's dtype, to the last bit.
        assert module.current_noise_std.item() == torch.tensor(exact).item()
    assert module.current_noise_std is noise and module.annealed_frames is frames  # in place
    assert module.annealed_frames.item() == total
    assert {"current_noise_std", "annealed_frames"} <= set(module.state_dict())


def test_the_schedule_round_trips_in_the_state_dict():
    stepped = annealed_module()
    stepped.step(350)
    fresh = annealed_module()
    fresh.load_state_dict(stepped.state_dict())
    assert fresh.noise_std == stepped.noise_std == pytest.approx(0.25)
    fresh.step(350)
    assert fresh.noise_std == pytest.approx(0.1)
    # Nested in the policy, as checkpoints hold it: every entry is required, none is unknown.
    policy = BoltzmannSamplingActor(make_actor(), make_critic(), action_spec=make_spec())
    state = policy.state_dict()
    with pytest.raises(RuntimeError, match="Missing key"):
        policy.load_state_dict(
            {k: v for k, v in state.items() if not k.endswith("1.annealed_frames")}
        )
    with pytest.raises(RuntimeError, match="Unexpected key"):
        policy.load_state_dict({**state, "module.1.no_such_buffer": torch.zeros(())})


def test_a_compiled_policy_sees_the_annealing():
    from torch._dynamo.testing import CompileCounterWithBackend

    torch._dynamo.reset()
    policy = BoltzmannSamplingActor(
        make_actor(),
        make_critic(),
        action_spec=make_spec(),
        num_samples=8,
        noise_std=1.0,
        noise_std_end=0.0,
        annealing_num_steps=10,
    )
    counter = CompileCounterWithBackend("aot_eager")  # counts the graphs dynamo compiles
    compiled = torch.compile(policy, backend=counter, fullgraph=True)
    td = obs(16)
    centre = policy[0](td.clone())["action"]

    def both(seed):
        torch.manual_seed(seed)
        eager = policy(td.clone())["action"]
        torch.manual_seed(seed)
        return compiled(td.clone())["action"], eager

    start, eager_start = both(1)
    graphs = counter.frame_count
    assert graphs >= 1 and counter.op_count > 0  # dynamo compiled the policy
    torch.testing.assert_close(start, eager_start, rtol=0, atol=0)
    # Noise of std 1: the Boltzmann draw leaves the actor's action on almost every row.
    assert (start != centre).any(-1).float().mean() > 0.8
    policy[1].step(10)  # annealed to noise 0: every candidate is the actor's action
    end, eager_end = both(2)
    torch.testing.assert_close(end, eager_end, rtol=0, atol=0)
    torch.testing.assert_close(end, centre, rtol=0, atol=0)
    # The same graph saw the new value: no recompilation (a Python float would need one, and
    # a CUDA graph captured with it would never see the change).
    assert counter.frame_count == graphs


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"num_samples": 0}, "num_samples"),
        ({"noise_std": -0.1}, "noise_std"),
        ({"beta": -1.0}, "beta"),
        ({"beta": float("nan")}, "beta"),
    ],
)
def test_invalid_hyperparameters(kwargs, name):
    with pytest.raises(ValueError, match=name):
        BoltzmannSamplingActor(make_actor(), make_critic(), action_spec=make_spec(), **kwargs)


def test_unbounded_spec_is_refused():
    from torchrl.data import Unbounded

    with pytest.raises(ValueError, match="bounded"):
        BoltzmannSamplingActor(make_actor(), make_critic(), action_spec=Unbounded((2,)))


def test_missing_observation_raises_key_error():
    policy = BoltzmannSamplingActor(make_actor(), make_critic(), action_spec=make_spec())
    with pytest.raises(KeyError, match="observation"):
        policy(TensorDict({"obs": torch.randn(3, 3)}, [3]))


def test_from_loss_and_the_constructor_work_with_a_spec_less_tanh_actor():
    # TorchRL's DDPG actor carries no spec: the bounds come from its TanhModule.
    actor = TensorDictSequential(
        TensorDictModule(make_actor().module[0], in_keys=["observation"], out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=["action"], low=-0.25, high=0.25),
    )
    loss = CDPPLoss(actor, make_critic())
    for policy in (
        BoltzmannSamplingActor.from_loss(loss, noise_std=1.0),
        BoltzmannSamplingActor(actor, make_critic(), noise_std=1.0),
    ):
        assert policy[1].low.item() == -0.25 and policy[1].high.item() == 0.25
        action = policy(obs(64))["action"]
        # Noise of std 1 around actions in [-0.25, 0.25]: candidates hit the bounds.
        assert (action.abs() <= 0.25).all() and (action.abs() == 0.25).any()
    with pytest.raises(ValueError, match="TanhModule"):
        BoltzmannSamplingActor(constant_actor(), make_critic())


def test_beta_zero_draws_every_candidate_with_probability_one_over_m_plus_one():
    # The ablation's gate for cdpp_beta0: beta = 0 is a uniform choice among the 51 candidates,
    # whatever the critic says; the centre (candidate 0, the unperturbed action) has 1/51.
    spec = make_spec()
    policy = BoltzmannSamplingActor(
        constant_actor(),
        quadratic_critic(scale=50.0),
        action_spec=spec,
        num_samples=50,
        noise_std=0.3,
        beta=0.0,
    )
    n = 102_000
    centre = constant_actor()(obs(1))["action"][0]
    action = policy(obs(n))["action"]
    at_centre = (action == centre).all(-1).float().mean().item()
    assert abs(at_centre - 1 / 51) < 4 * (1 / 51 * 50 / 51 / n) ** 0.5
    assert policy[-1].sampling_entropy.item() == pytest.approx(1.0)
