"""MellowmaxEstimator: the eq. 19 target against a straightforward reference, and its invariants."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.objectives.value import ValueEstimatorBase

from torchrl_cdpp import BoltzmannEstimator, MellowmaxEstimator, boltzmann_softmax, mellowmax

from builders import make_actor, make_batch, make_critic, make_spec

M = 30


def reference_target(
    actor, critic, data, noise, *, gamma, eta, noise_std, alpha, op=mellowmax, steps=None
):
    """Eq. 19 written the obvious way: a Python loop over samples and candidates.

    ``steps``: the n of each row's n-step transition (gamma ** n on the next state's value).
    """
    low, high = -1.0, 1.0
    out = []
    for i in range(data.shape[0]):
        discount = gamma if steps is None else gamma ** int(steps[i])
        s, a = data["observation"][i], data["action"][i]
        s2 = data["next", "observation"][i]
        r = data["next", "reward"][i, 0]
        term = data["next", "terminated"][i, 0].to(s.dtype)
        mu2 = actor.module(s2)

        def soft_value(state, centre, eps):
            cands = [centre] + [centre + noise_std * eps[j] for j in range(eps.shape[0])]
            psi = torch.stack([critic.module(state, c.clamp(low, high)).squeeze() for c in cands])
            return op(psi, eta)

        m_next = soft_value(s2, mu2, noise[1, i])
        m_cur = soft_value(s, a, noise[0, i])
        psi_sa = critic.module(s, a).squeeze()
        out.append(r + discount * (1 - term) * m_next + alpha * (psi_sa - m_cur))
    return torch.stack(out).unsqueeze(-1)


def make_estimator(actor, critic, cls=MellowmaxEstimator, **kwargs):
    kwargs.setdefault("gamma", 0.99)
    return cls(actor_network=actor, value_network=critic, action_spec=make_spec(), **kwargs)


@pytest.mark.parametrize(
    "cls, op", [(MellowmaxEstimator, mellowmax), (BoltzmannEstimator, boltzmann_softmax)]
)
def test_matches_reference_in_float64_with_the_same_noise(cls, op):
    actor, critic = make_actor(dtype=torch.float64), make_critic(dtype=torch.float64)
    data = make_batch((6,), dtype=torch.float64)
    data["next", "terminated"][1] = True
    est = make_estimator(actor, critic, cls, eta=0.3, num_samples=M, noise_std=0.2, alpha=0.7)
    noise = torch.randn(2, 6, M, 2, dtype=torch.float64)
    ours = est.value_estimate(data, noise=noise)
    ref = reference_target(
        actor, critic, data, noise, gamma=0.99, eta=0.3, noise_std=0.2, alpha=0.7, op=op
    )
    torch.testing.assert_close(ours, ref, rtol=1e-10, atol=1e-10)


# -- n-step transitions: steps_to_next_obs, as TorchRL's MultiStep writes it ---------------------


@pytest.mark.parametrize(
    "cls, op", [(MellowmaxEstimator, mellowmax), (BoltzmannEstimator, boltzmann_softmax)]
)
def test_n_step_target_discounts_the_next_soft_value_by_gamma_to_the_n(cls, op):
    # The relative-entropy term stays on the sampled state: only M(s') is discounted gamma^n.
    actor, critic = make_actor(dtype=torch.float64), make_critic(dtype=torch.float64)
    data = make_batch((6,), dtype=torch.float64)
    data["next", "terminated"][4] = True
    steps = torch.tensor([1, 2, 3, 3, 2, 5])
    data["steps_to_next_obs"] = steps
    est = make_estimator(
        actor, critic, cls, gamma=0.9, eta=0.3, num_samples=M, noise_std=0.2, alpha=0.7
    )
    noise = torch.randn(2, 6, M, 2, dtype=torch.float64)
    ours = est.value_estimate(data, noise=noise)
    kwargs = {"gamma": 0.9, "eta": 0.3, "noise_std": 0.2, "alpha": 0.7, "op": op}
    ref = reference_target(actor, critic, data, noise, steps=steps, **kwargs)
    torch.testing.assert_close(ours, ref, rtol=1e-10, atol=1e-10)
    one_step = reference_target(actor, critic, data, noise, **kwargs)
    # Rows with n = 1 and the terminated row are the one-step target; the others are not.
    same = torch.isclose(ours, one_step, rtol=1e-10, atol=1e-10).squeeze(-1)
    assert same.tolist() == [True, False, False, False, True, False]


def test_n_step_target_by_hand_at_zero_noise():
    # Zero noise, alpha = 0: y = R + gamma^n (1 - terminated) Psi^-(s', mu^-(s')).
    actor, critic = make_actor(dtype=torch.float64), make_critic(dtype=torch.float64)
    data = make_batch((3,), dtype=torch.float64)
    data["next", "reward"] = torch.tensor([[1.0], [2.0], [0.5]], dtype=torch.float64)
    data["steps_to_next_obs"] = torch.tensor([[3], [1], [2]])  # [B, 1] is accepted as well
    est = make_estimator(actor, critic, gamma=0.5, noise_std=0.0, alpha=0.0)
    with torch.no_grad():
        q_next = critic(actor(data["next"].clone()))["state_action_value"].squeeze(-1)
    expected = torch.stack(
        [1.0 + 0.125 * q_next[0], 2.0 + 0.5 * q_next[1], 0.5 + 0.25 * q_next[2]]
    ).unsqueeze(-1)
    torch.testing.assert_close(est.value_estimate(data), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_without_steps_to_next_obs_the_target_is_the_one_step_one_bit_for_bit(dtype):
    # The entry is optional: a batch without it is discounted by the float gamma, as always;
    # n = 1 everywhere gives the same bits (gamma ** 1 in the reward's dtype).
    actor, critic = make_actor(dtype=dtype), make_critic(dtype=dtype)
    data = make_batch((16,), dtype=dtype)
    data["next", "terminated"][::5] = True
    est = make_estimator(actor, critic, gamma=0.97, eta=0.3, num_samples=M, alpha=0.7)
    noise = torch.randn(2, 16, M, 2, dtype=dtype)
    without = est.value_estimate(data, noise=noise)
    ones = est.value_estimate(
        data.set("steps_to_next_obs", torch.ones(16, dtype=torch.long)), noise=noise
    )
    assert torch.equal(without, ones)
    twos = est.value_estimate(data.set("steps_to_next_obs", torch.full((16,), 2)), noise=noise)
    assert not torch.allclose(twos, without)


def test_steps_to_next_obs_is_a_key_that_set_keys_renames():
    actor, critic = make_actor(dtype=torch.float64), make_critic(dtype=torch.float64)
    est = make_estimator(actor, critic, noise_std=0.0)
    data = make_batch((5,), dtype=torch.float64)
    one_step = est.value_estimate(data)
    n_step = est.value_estimate(data.clone().set("steps_to_next_obs", torch.full((5,), 3)))
    assert not torch.allclose(n_step, one_step)
    est.set_keys(steps_to_next_obs="horizon")
    assert est.tensor_keys.steps_to_next_obs == "horizon"
    torch.testing.assert_close(
        est.value_estimate(data.clone().set("horizon", torch.full((5,), 3))), n_step
    )
    # Under its old name the entry is no longer read.
    old_name = data.clone().set("steps_to_next_obs", torch.full((5,), 3))
    torch.testing.assert_close(est.value_estimate(old_name), one_step)


def test_steps_to_next_obs_of_another_shape_is_refused_by_name():
    est = make_estimator(make_actor(), make_critic())
    data = make_batch((4,)).set("steps_to_next_obs", torch.ones(4, 2, dtype=torch.long))
    with pytest.raises(
        ValueError, match=r"'steps_to_next_obs' \(steps_to_next_obs\) has shape \(4, 2\)"
    ):
        est.value_estimate(data)


def test_zero_noise_gives_the_ddpg_target():
    actor, critic = make_actor(dtype=torch.float64), make_critic(dtype=torch.float64)
    data = make_batch((16,), dtype=torch.float64)
    data["next", "terminated"][::3] = True
    est = make_estimator(actor, critic, noise_std=0.0)
    y = est.value_estimate(data)
    with torch.no_grad():
        q_next = critic(actor(data["next"].clone()))["state_action_value"]
    not_term = (~data["next", "terminated"]).double()
    ddpg = data["next", "reward"] + 0.99 * not_term * q_next
    torch.testing.assert_close(y, ddpg, rtol=1e-12, atol=1e-12)


class StateOnlyCritic(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.net = torch.nn.Linear(3, 1).double()

    def forward(self, obs, action):
        return self.net(obs)


def test_action_independent_critic_gives_r_plus_gamma_v():
    critic = TensorDictModule(
        StateOnlyCritic(), in_keys=["observation", "action"], out_keys=["state_action_value"]
    )
    actor = make_actor(dtype=torch.float64)
    data = make_batch((10,), dtype=torch.float64)
    est = make_estimator(actor, critic, noise_std=0.5, eta=0.05)
    with torch.no_grad():
        v_next = critic.module.net(data["next", "observation"])
    torch.testing.assert_close(est.value_estimate(data), data["next", "reward"] + 0.99 * v_next)


def test_terminated_transitions_do_not_bootstrap_but_truncated_ones_do():
    actor, critic = make_actor(dtype=torch.float64), make_critic(dtype=torch.float64)
    data = make_batch((4,), dtype=torch.float64)
    est = make_estimator(actor, critic, alpha=0.0)
    data["next", "terminated"][0] = True
    data["next", "done"][:2] = True  # row 1 is truncated: done but not terminated
    y = est.value_estimate(data)
    torch.testing.assert_close(y[0], data["next", "reward"][0])
    assert not torch.allclose(y[1], data["next", "reward"][1])


def test_next_set_is_centred_on_the_target_actor_and_current_set_on_the_replayed_action():
    # eta large -> mellowmax ~ max; with zero noise every set is its centre only.
    actor, critic = make_actor(dtype=torch.float64), make_critic(dtype=torch.float64)
    data = make_batch((5,), dtype=torch.float64)
    est = make_estimator(actor, critic, noise_std=0.0, alpha=1.0, gamma=1.0)
    target_actor = make_actor(dtype=torch.float64)
    params = TensorDict({"actor": TensorDict.from_module(target_actor)}, [])
    y = est.value_estimate(data, target_params=params)
    with torch.no_grad():
        expected = (
            data["next", "reward"]
            + critic(target_actor(data["next"].clone()))["state_action_value"]
        )
    torch.testing.assert_close(y, expected)


def test_target_params_of_the_critic_are_used():
    actor, critic = make_actor(), make_critic()
    other = make_critic()
    data = make_batch()
    est = make_estimator(actor, critic, noise_std=0.0)
    params = TensorDict({"value": TensorDict.from_module(other)}, [])
    y_other = est.value_estimate(data, target_params=params)
    est_other = make_estimator(actor, other, noise_std=0.0)
    torch.testing.assert_close(y_other, est_other.value_estimate(data))


def test_no_gradient_through_the_target():
    actor, critic = make_actor(), make_critic()
    y = make_estimator(actor, critic).value_estimate(make_batch())
    assert not y.requires_grad


def test_forward_writes_value_target_and_advantage():
    actor, critic = make_actor(), make_critic()
    est = make_estimator(actor, critic, noise_std=0.0)
    data = make_batch()
    est(data)
    with torch.no_grad():
        psi = critic(data.select("observation", "action").clone())["state_action_value"]
    torch.testing.assert_close(data["advantage"], data["value_target"] - psi)


def test_renamed_keys_are_honoured():
    actor, critic = make_actor(), make_critic()
    est = make_estimator(actor, critic, noise_std=0.0)
    data = make_batch()
    y = est.value_estimate(data)
    data.rename_key_(("next", "reward"), ("next", "r"))
    est.set_keys(reward="r")
    torch.testing.assert_close(est.value_estimate(data), y)
    with pytest.raises(KeyError):
        est.set_keys(not_a_key="x")


def test_is_a_torchrl_value_estimator_and_boltzmann_sibling():
    est = BoltzmannEstimator(
        gamma=0.9, actor_network=make_actor(), value_network=make_critic(), action_spec=make_spec()
    )
    assert isinstance(est, ValueEstimatorBase)
    assert est.operator == "boltzmann" and est.gamma == 0.9


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"eta": 0.0}, "eta"),
        ({"eta": -1.0}, "eta"),
        ({"num_samples": 0}, "num_samples"),
        ({"noise_std": -0.1}, "noise_std"),
        ({"alpha": -1.0}, "alpha"),
        ({"gamma": 1.5}, "gamma"),
    ],
)
def test_invalid_hyperparameters(kwargs, name):
    with pytest.raises(ValueError, match=name):
        make_estimator(make_actor(), make_critic(), **kwargs)


@pytest.mark.parametrize("cls", [MellowmaxEstimator, BoltzmannEstimator])
@pytest.mark.parametrize("operator", ["boltzmann", "mellowmax", "max"])
def test_the_operator_is_the_class_not_an_argument(cls, operator):
    # One way to choose the operator: MellowmaxEstimator(operator="boltzmann") would be a
    # Mellowmax estimator by name and a Boltzmann one by behaviour.
    with pytest.raises(TypeError, match=r"takes no operator.*BoltzmannEstimator"):
        make_estimator(make_actor(), make_critic(), cls, operator=operator)
    assert make_estimator(make_actor(), make_critic(), cls).operator == cls.operator
    assert (MellowmaxEstimator.operator, BoltzmannEstimator.operator) == ("mellowmax", "boltzmann")


def test_hyperparameters_round_trip_through_the_constructor():
    actor, critic = make_actor(), make_critic()
    est = make_estimator(actor, critic, gamma=0.9, eta=0.2, num_samples=7, noise_std=0.3, alpha=0.5)
    again = make_estimator(actor, critic, **est.hyperparameters())
    assert again.hyperparameters() == est.hyperparameters()
    assert est.hyperparameters()["num_samples"] == 7 and est.hyperparameters()["eta"] == 0.2


# -- kl_center="policy": the current-state set centred on the target actor's action ---------------


def test_policy_centre_at_zero_noise_is_the_advantage_against_the_target_actor():
    # noise_std -> 0: every set is its centre, so the term is alpha * (Psi^-(s,a) - Psi^-(s, mu^-(s))).
    actor, critic = make_actor(dtype=torch.float64), make_critic(dtype=torch.float64)
    target_actor = make_actor(dtype=torch.float64)
    params = TensorDict({"actor": TensorDict.from_module(target_actor)}, [])
    data = make_batch((9,), dtype=torch.float64)
    data["next", "terminated"][::4] = True
    est = make_estimator(actor, critic, noise_std=0.0, alpha=0.7, kl_center="policy")
    y = est.value_estimate(data, target_params=params)
    with torch.no_grad():
        psi = lambda td: critic(td)["state_action_value"]  # noqa: E731
        q_next = psi(target_actor(data["next"].select("observation").clone()))
        psi_sa = psi(data.select("observation", "action").clone())
        psi_mu = psi(target_actor(data.select("observation").clone()))
    not_term = (~data["next", "terminated"]).double()
    expected = data["next", "reward"] + 0.99 * not_term * q_next + 0.7 * (psi_sa - psi_mu)
    torch.testing.assert_close(y, expected, rtol=1e-12, atol=1e-12)
    _, diagnostics = est.target_and_diagnostics(data, target_params=params)
    torch.testing.assert_close(diagnostics["kl_term"], (psi_sa - psi_mu).squeeze(-1))


def test_policy_centre_matches_the_reference_with_the_same_noise():
    # Eq. 19 with M(s) over A_MC(s, mu^-(s)) and Psi^-(s, a) evaluated on its own.
    actor, critic = make_actor(dtype=torch.float64), make_critic(dtype=torch.float64)
    data = make_batch((5,), dtype=torch.float64)
    est = make_estimator(
        actor, critic, eta=0.3, num_samples=M, noise_std=0.2, alpha=0.9, kl_center="policy"
    )
    noise = torch.randn(2, 5, M, 2, dtype=torch.float64)
    with torch.no_grad():
        centred = data.clone()
        centred["action"] = actor(data.select("observation").clone())["action"]
        # With the replayed action replaced by mu^-(s), the paper's target is the same sets.
        ref_sets = reference_target(
            actor, critic, centred, noise, gamma=0.99, eta=0.3, noise_std=0.2, alpha=0.9
        )
        psi = lambda td: critic(td)["state_action_value"]  # noqa: E731
        shift = 0.9 * (
            psi(data.select("observation", "action").clone())
            - psi(centred.select("observation", "action"))
        )
    torch.testing.assert_close(
        est.value_estimate(data, noise=noise), ref_sets + shift, rtol=1e-10, atol=1e-10
    )


def test_policy_centre_with_an_action_independent_critic_has_no_kl_term():
    critic = TensorDictModule(
        StateOnlyCritic(), in_keys=["observation", "action"], out_keys=["state_action_value"]
    )
    data = make_batch((10,), dtype=torch.float64)
    est = make_estimator(make_actor(dtype=torch.float64), critic, noise_std=0.5, kl_center="policy")
    y, diagnostics = est.target_and_diagnostics(data)
    with torch.no_grad():
        v_next = critic.module.net(data["next", "observation"])
    torch.testing.assert_close(y, data["next", "reward"] + 0.99 * v_next)
    torch.testing.assert_close(diagnostics["kl_term"], torch.zeros(10, dtype=torch.float64))


def test_kl_center_is_checked_and_kept_by_a_new_estimator():
    actor, critic = make_actor(), make_critic()
    with pytest.raises(ValueError, match=r"kl_center must be one of \('action', 'policy'\)"):
        make_estimator(actor, critic, kl_center="state")
    from torchrl_cdpp import CDPPLoss

    loss = CDPPLoss(actor, critic, kl_center="policy")
    assert (
        loss.kl_center == "policy"
        and loss.value_estimator.hyperparameters()["kl_center"] == "policy"
    )
    loss.make_value_estimator(gamma=0.5)
    assert loss.kl_center == "policy"
    # The default is the paper's: the replayed action.
    assert CDPPLoss(actor, critic).kl_center == "action"
