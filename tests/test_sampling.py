"""The Monte Carlo action set (Algorithm 1) and the batched critic call."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.modules import MLP, Actor, TanhModule, ValueOperator

from torchrl_cdpp.sampling import (
    action_bounds,
    critic_on_candidates,
    monte_carlo_actions,
    resolve_action_spec,
)

from builders import make_critic


def test_candidate_zero_is_the_centre_and_shapes_broadcast():
    centre = torch.rand(2, 5, 3) - 0.5
    a = monte_carlo_actions(centre, 30, 0.1, -torch.ones(3), torch.ones(3))
    assert a.shape == (2, 5, 31, 3)
    assert torch.equal(a[..., 0, :], centre)


def test_candidates_are_clamped_to_bounds():
    low, high = torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 0.5])
    a = monte_carlo_actions(torch.tensor([[0.99, 0.49]]), 1000, 1.0, low, high)
    assert (a >= low).all() and (a <= high).all()
    # With std 1 around a point near the upper bound, many candidates hit the bound exactly.
    assert (a[..., 0] == 1.0).any() and (a[..., 1] == 0.5).any()


def test_noise_is_independent_per_dimension_with_the_given_std():
    a = monte_carlo_actions(
        torch.zeros(1, 2), 200_000, 0.1, -10 * torch.ones(2), 10 * torch.ones(2)
    )
    noise = a[0, 1:]
    assert abs(noise.std(0) - 0.1).max() < 2e-3
    corr = torch.corrcoef(noise.T)[0, 1]
    assert abs(corr) < 0.01  # the lab's code shared one scalar across dimensions


def test_explicit_noise_is_used():
    noise = torch.randn(4, 7, 2)
    a = monte_carlo_actions(
        torch.zeros(4, 2), 7, 0.5, -10 * torch.ones(2), 10 * torch.ones(2), noise=noise
    )
    torch.testing.assert_close(a[:, 1:], 0.5 * noise)


def test_zero_noise_repeats_the_centre():
    centre = torch.rand(6, 2)
    a = monte_carlo_actions(centre, 9, 0.0, -torch.ones(2), torch.ones(2))
    assert torch.equal(a, centre.unsqueeze(-2).expand(6, 10, 2))


def test_critic_on_candidates_fast_and_generic_paths_agree():
    critic = make_critic()
    # The same critic wrapped in a TensorDictSequential takes the generic TensorDict path.
    generic = TensorDictSequential(critic)
    states = {"observation": torch.randn(2, 4, 3)}
    cands = torch.rand(2, 4, 11, 2)
    fast = critic_on_candidates(critic, states, cands)
    slow = critic_on_candidates(generic, TensorDict(states, [2, 4]), cands)
    assert fast.shape == (2, 4, 11)
    torch.testing.assert_close(fast, slow)
    # And it equals a per-candidate evaluation.
    obs = states["observation"][:, :, None].expand(2, 4, 11, 3)
    per_row = critic.module(obs.reshape(-1, 3), cands.reshape(-1, 2)).reshape(2, 4, 11)
    torch.testing.assert_close(fast, per_row)


def test_critic_with_keys_in_another_order():
    net = make_critic().module
    critic = TensorDictModule(
        lambda a, o: net(o, a), in_keys=["action", "observation"], out_keys=["state_action_value"]
    )
    states = {"observation": torch.randn(4, 3)}
    cands = torch.rand(4, 5, 2)
    ref = net(states["observation"][:, None].expand(4, 5, 3), cands).squeeze(-1)
    torch.testing.assert_close(critic_on_candidates(critic, states, cands), ref)


def test_action_bounds_from_bounded_and_composite():
    spec = Bounded(-2 * torch.ones(3), torch.ones(3), (3,))
    low, high = action_bounds(spec)
    assert torch.equal(low, -2 * torch.ones(3)) and torch.equal(high, torch.ones(3))
    low2, _ = action_bounds(Composite(action=spec))
    assert torch.equal(low2, low)
    low3, _ = action_bounds(Composite(agent=Composite(act=spec)), ("agent", "act"))
    assert torch.equal(low3, low)


@pytest.mark.parametrize(
    "spec, match",
    [
        (None, "action_spec is required"),
        (Unbounded((3,)), "must be bounded"),
        (Composite(obs=Bounded(-1, 1, (3,))), "without the action key"),
    ],
)
def test_action_bounds_errors(spec, match):
    with pytest.raises(ValueError, match=match):
        action_bounds(spec)


def ddpg_style_actor(**tanh_kwargs) -> TensorDictSequential:
    """TorchRL's DDPG actor: an MLP writing "param", then a TanhModule writing "action"."""
    return TensorDictSequential(
        TensorDictModule(MLP(out_features=2, num_cells=[8]), ["observation"], ["param"]),
        TanhModule(in_keys=["param"], out_keys=["action"], **tanh_kwargs),
    )


def bounds_of(actor, **kwargs):
    return action_bounds(resolve_action_spec(actor, **kwargs), kwargs.get("action_key", "action"))


def test_resolve_prefers_the_explicit_spec_then_the_actors_spec_then_the_tanh_module():
    spec2, spec3 = (Bounded(-v * torch.ones(2), v * torch.ones(2), (2,)) for v in (2.0, 3.0))
    tanh_actor = ddpg_style_actor(low=-0.5, high=0.5)
    # The TanhModule alone, then an Actor with a spec around the same sequence, then explicit.
    assert [b.tolist() for b in bounds_of(tanh_actor)] == [-0.5, 0.5]
    with_spec = Actor(tanh_actor, in_keys=["observation"], spec=spec3)
    assert torch.equal(bounds_of(with_spec)[0], -3 * torch.ones(2))
    assert torch.equal(bounds_of(with_spec, action_spec=spec2)[1], 2 * torch.ones(2))


def test_tanh_module_default_bounds_and_its_spec():
    low, high = bounds_of(ddpg_style_actor())
    assert low.item() == -1.0 and high.item() == 1.0  # TanhModule's default: [-1, 1]
    spec = Bounded(torch.tensor([-2.0, 0.0]), torch.tensor([2.0, 1.0]), (2,))
    low, high = bounds_of(ddpg_style_actor(spec=spec))
    assert low.tolist() == [-2.0, 0.0] and high.tolist() == [2.0, 1.0]


def test_tanh_module_found_in_a_nested_sequence_under_a_nested_key():
    inner = TensorDictSequential(
        TensorDictModule(MLP(out_features=2, num_cells=[8]), ["observation"], ["param"]),
        TanhModule(in_keys=["param"], out_keys=[("agent", "action")], low=-2, high=3),
    )
    actor = TensorDictSequential(inner)
    low, high = bounds_of(actor, action_key=("agent", "action"))
    # Integer bounds become floats, as the actions they clamp.
    assert low.dtype == torch.float32 and (low.item(), high.item()) == (-2.0, 3.0)


def test_tanh_module_writing_another_key_is_ignored():
    actor = TensorDictSequential(
        TensorDictModule(MLP(out_features=2, num_cells=[8]), ["observation"], ["param"]),
        TanhModule(in_keys=["param"], out_keys=["squashed"], low=-5.0, high=5.0),
        TensorDictModule(lambda x: x / 5, in_keys=["squashed"], out_keys=["action"]),
    )
    with pytest.raises(ValueError, match="TanhModule writing 'action'"):
        resolve_action_spec(actor)


def test_without_bounds_anywhere_the_error_names_all_three_options():
    # An Actor without a spec has spec Composite(action=None): no bounds there either.
    for actor in (
        TensorDictModule(MLP(out_features=2, num_cells=[8]), ["observation"], ["action"]),
        Actor(MLP(out_features=2, num_cells=[8])),
    ):
        with pytest.raises(ValueError) as info:
            resolve_action_spec(actor)
        message = str(info.value)
        assert "action_spec=" in message and "Actor(..., spec=" in message
        assert "TanhModule" in message


def test_an_unbounded_spec_on_the_actor_is_an_error_not_skipped():
    actor = Actor(ddpg_style_actor(), in_keys=["observation"], spec=Unbounded((2,)))
    with pytest.raises(ValueError, match="must be bounded"):
        bounds_of(actor)


@pytest.mark.parametrize("activation", [torch.nn.ReLU, torch.nn.Tanh, torch.nn.ELU])
def test_fast_path_gradients_equal_the_generic_path(activation):
    # With autograd on, the fast path runs out of place; its gradients are the plain call's.
    net = MLP(in_features=5, out_features=1, num_cells=[16, 16], activation_class=activation)
    critic = ValueOperator(net, in_keys=["observation", "action"])
    generic = TensorDictSequential(critic)
    states = {"observation": torch.randn(3, 4, 3)}
    cands = torch.rand(3, 4, 7, 2)
    grads = []
    for module in (critic, generic):
        net.zero_grad()
        psi = critic_on_candidates(module, TensorDict(states, [3, 4]), cands)
        (psi**2).sum().backward()
        grads.append([p.grad.clone() for p in net.parameters()])
    for fast, slow in zip(*grads, strict=True):
        torch.testing.assert_close(fast, slow)


@pytest.mark.parametrize("activation", [torch.nn.ReLU, torch.nn.Tanh, torch.nn.ELU])
def test_in_place_fast_path_without_grad_equals_the_plain_call(activation):
    net = MLP(in_features=5, out_features=1, num_cells=[16, 16], activation_class=activation)
    critic = ValueOperator(net, in_keys=["observation", "action"])
    states = {"observation": torch.randn(4, 3)}
    cands = torch.rand(4, 9, 2)
    with torch.no_grad():
        fast = critic_on_candidates(critic, states, cands)
        plain = net(states["observation"][:, None].expand(4, 9, 3), cands).squeeze(-1)
    torch.testing.assert_close(fast, plain)


@pytest.mark.parametrize("mc_dtype", [None, torch.bfloat16])
def test_cpu_blocks_of_whole_sets_equal_one_call(monkeypatch, mc_dtype):
    import torchrl_cdpp.sampling as sampling

    net = MLP(in_features=5, out_features=1, num_cells=[32, 32])
    critic = ValueOperator(net, in_keys=["observation", "action"])
    states = {"observation": torch.randn(3, 5, 3)}
    cands = torch.rand(3, 5, 7, 2)
    with torch.no_grad():
        whole = critic_on_candidates(critic, states, cands, mc_dtype=mc_dtype)
        # 7 x 32 x 4 bytes per set: blocks of 2 sets, the last one with 1 (15 sets).
        threads = torch.get_num_threads()  # the block size is per intra-op thread
        monkeypatch.setattr(sampling, "CPU_BLOCK_BYTES", 2 * 7 * 32 * 4 // threads)
        blocked = critic_on_candidates(critic, states, cands, mc_dtype=mc_dtype)
        # States broadcast over a batch dimension are expanded per block.
        shared = critic_on_candidates(critic, {"observation": states["observation"][:1]}, cands)
    assert blocked.shape == whole.shape == (3, 5, 7)
    torch.testing.assert_close(blocked, whole, rtol=1e-6, atol=1e-6)
    ref = critic_on_candidates(
        critic, {"observation": states["observation"][:1].expand(3, 5, 3)}, cands
    )
    torch.testing.assert_close(shared, ref.detach())


@pytest.mark.parametrize("mc_dtype", [None, torch.bfloat16])
def test_cpu_blocks_broadcast_states_with_a_larger_batch_than_the_candidates(monkeypatch, mc_dtype):
    # Found by review: the blocks took the sets' batch shape from the candidates alone, so
    # [3, 4, S] states against [3, 1, n, A] candidates failed once the sets ran in blocks.
    import torchrl_cdpp.sampling as sampling

    net = MLP(in_features=5, out_features=1, num_cells=[32, 32])
    critic = ValueOperator(net, in_keys=["observation", "action"])
    states, cands = {"observation": torch.randn(3, 4, 3)}, torch.rand(3, 1, 7, 2)
    with torch.no_grad():
        whole = critic_on_candidates(critic, states, cands, mc_dtype=mc_dtype)
        threads = torch.get_num_threads()  # blocks of 2 sets (the block size is per thread)
        monkeypatch.setattr(sampling, "CPU_BLOCK_BYTES", 2 * 7 * 32 * 4 // threads)
        blocked = critic_on_candidates(critic, states, cands, mc_dtype=mc_dtype)
    assert blocked.shape == whole.shape == (3, 4, 7)
    torch.testing.assert_close(blocked, whole, rtol=1e-6, atol=1e-6)


def test_states_with_a_larger_batch_than_the_candidates_broadcast_without_grad():
    # Found by review: the in-place state-part addition needs the candidates' buffer to have
    # the broadcast shape; a [1, n, A] candidate set against [4, S] states must still broadcast.
    critic = ValueOperator(
        MLP(in_features=5, out_features=1, num_cells=[16, 16]), in_keys=["observation", "action"]
    )
    states, cands = {"observation": torch.randn(4, 3)}, torch.randn(1, 7, 2)
    with_grad = critic_on_candidates(critic, states, cands)
    with torch.no_grad():
        without = critic_on_candidates(critic, states, cands)
    assert without.shape == (4, 7)
    torch.testing.assert_close(without, with_grad.detach())
