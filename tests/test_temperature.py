"""CDPP's mechanism diagnostics and the automatic temperatures (eta="auto", beta="auto")."""

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.modules import MLP, Actor, ValueOperator
from torchrl.objectives import SoftUpdate

from torchrl_cdpp import BoltzmannSamplingActor, CDPPLoss, MellowmaxEstimator
from torchrl_cdpp.temperature import AutoTemperature, normalized_entropy

from builders import N_ACT, N_OBS, make_actor, make_batch, make_critic, make_spec


class ScaledCritic(nn.Module):
    """A fixed synthetic critic Psi(s, a) = scale * MLP(s, a): one shape, any reward scale."""

    def __init__(self, scale: float, seed: int = 3):
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        self.mlp = MLP(in_features=N_OBS + N_ACT, out_features=1, num_cells=[32])
        with torch.no_grad():
            for p in self.mlp.parameters():
                p.copy_(torch.randn(p.shape, generator=gen))
        self.scale = scale

    def forward(self, observation, action):
        return self.scale * self.mlp(torch.cat([observation, action], -1))


def scaled_critic(scale: float) -> ValueOperator:
    return ValueOperator(ScaledCritic(scale), in_keys=["observation", "action"])


def constant_critic(value: float = 5.0) -> ValueOperator:
    class Constant(nn.Module):
        def forward(self, observation, action):
            return torch.full((*action.shape[:-1], 1), value)

    return ValueOperator(Constant(), in_keys=["observation", "action"])


def state_only_critic() -> ValueOperator:
    class StateOnly(nn.Module):
        def forward(self, observation, action):
            return 10.0 * observation.sum(-1, keepdim=True) + 0 * action[..., :1]

    return ValueOperator(StateOnly(), in_keys=["observation", "action"])


def reference_entropy(logits: torch.Tensor) -> torch.Tensor:
    p = torch.softmax(logits.double(), -1)
    return -(p * p.log()).sum(-1) / math.log(logits.shape[-1])


# -- normalised entropies --------------------------------------------------------------------


def test_normalized_entropy_matches_float64_reference_at_any_scale():
    for scale in (1e-3, 1.0, 30.0):
        logits = scale * torch.randn(64, 31)
        torch.testing.assert_close(
            normalized_entropy(logits).double(), reference_entropy(logits), atol=1e-5, rtol=0
        )
    assert normalized_entropy(torch.tensor([0.0, 1e30, -1e30])).item() == pytest.approx(0, abs=1e-6)


def test_loss_diagnostics_match_a_float64_reference_with_the_same_noise():
    actor, critic = make_actor(), make_critic()
    estimator = MellowmaxEstimator(
        gamma=0.99, actor_network=actor, value_network=critic, action_spec=make_spec(), eta=3.0
    )
    data = make_batch()
    noise = torch.randn(2, 8, 30, N_ACT)
    _, diag = estimator.target_and_diagnostics(data, noise=noise)

    # The reference, in float64: the next-state set around mu(s'), clamped, scored by the critic.
    next_obs = data["next", "observation"].double()
    mu = actor.module.double()(next_obs)
    cands = torch.cat([mu.unsqueeze(1), mu.unsqueeze(1) + 0.1 * noise[1].double()], 1).clamp(-1, 1)
    net = critic.module.double()
    psi = net(next_obs.unsqueeze(1).expand(-1, 31, -1), cands).squeeze(-1)
    torch.testing.assert_close(diag["mellowmax_entropy"].double(), reference_entropy(3.0 * psi))
    torch.testing.assert_close(diag["psi_spread"].double(), psi.std(-1, correction=0))
    obs, act = data["observation"].double(), data["action"].double()
    cur = torch.cat([act.unsqueeze(1), act.unsqueeze(1) + 0.1 * noise[0].double()], 1).clamp(-1, 1)
    psi_cur = net(obs.unsqueeze(1).expand(-1, 31, -1), cur).squeeze(-1)
    mellow = (torch.logsumexp(3.0 * psi_cur, -1) - math.log(31)) / 3.0
    torch.testing.assert_close(diag["kl_term"].double(), psi_cur[:, 0] - mellow)


def test_loss_outputs_the_diagnostics_reduced_like_pred_value():
    loss = CDPPLoss(make_actor(), make_critic(), eta=2.0)
    out = loss(make_batch())
    for key in ("kl_term", "mellowmax_entropy", "psi_spread"):
        assert out[key].shape == () and not out[key].requires_grad
    assert 0 < out["mellowmax_entropy"].item() < 1 and out["psi_spread"].item() > 0
    assert out["eta"].item() == 2.0
    per_sample = CDPPLoss(make_actor(), make_critic(), reduction="none")(make_batch())
    assert per_sample["kl_term"].shape == (8,) and per_sample["mellowmax_entropy"].shape == (8,)


def test_kl_term_is_zero_and_entropy_one_for_an_action_independent_critic():
    loss = CDPPLoss(make_actor(), state_only_critic(), action_spec=make_spec(), eta=5.0)
    out = loss(make_batch())
    assert out["kl_term"].abs().item() < 1e-5
    assert out["psi_spread"].item() < 1e-5
    assert out["mellowmax_entropy"].item() == pytest.approx(1.0, abs=1e-6)


def _obs(n: int = 32) -> TensorDict:
    return TensorDict({"observation": torch.randn(n, N_OBS) * 0.1}, [n])


def test_sampling_entropy_is_written_per_row_and_kept_in_a_buffer():
    policy = BoltzmannSamplingActor(make_actor(), make_critic(), action_spec=make_spec(), beta=50.0)
    out = policy(_obs(32))
    entropy = out["sampling_entropy"]
    assert entropy.shape == (32, 1) and ((entropy > 0) & (entropy < 1)).all()
    # The batch mean of the last call, in a registered buffer updated in place.
    buffer = policy[1].sampling_entropy
    assert "sampling_entropy" in dict(policy[1].named_buffers())
    torch.testing.assert_close(buffer, entropy.mean())
    assert policy.sampling_entropy is buffer
    policy(_obs(32))
    assert policy[1].sampling_entropy is buffer and not torch.equal(buffer, entropy.mean())


def test_sampling_entropy_is_one_for_a_constant_critic_and_falls_to_zero_as_beta_grows():
    spec = make_spec(low=-5.0, high=5.0)  # centres well inside the bounds: no clamped ties
    flat = BoltzmannSamplingActor(make_actor(), constant_critic(), action_spec=spec, beta=10.0)
    torch.testing.assert_close(flat(_obs())["sampling_entropy"], torch.ones(32, 1))
    actor, critic = make_actor(), scaled_critic(1.0)
    entropies = []
    for beta in (0.0, 1.0, 10.0, 100.0, 1e4):
        policy = BoltzmannSamplingActor(actor, critic, action_spec=spec, beta=beta)
        torch.manual_seed(0)
        entropies.append(policy(_obs())["sampling_entropy"].mean().item())
    assert entropies[0] == pytest.approx(1.0)
    assert all(a > b for a, b in zip(entropies, entropies[1:], strict=False))
    assert entropies[-1] < 0.05


def test_sampling_entropy_matches_a_float64_reference(monkeypatch):
    policy = BoltzmannSamplingActor(make_actor(), make_critic(), action_spec=make_spec(), beta=20.0)
    sampler = policy[1]
    psi = 0.1 * torch.randn(16, 51, dtype=torch.float64)
    cands = torch.zeros(16, 51, N_ACT)
    # The module's own forward, on scores we know: what it writes is what eq. 22 gives.
    monkeypatch.setattr(sampler, "_scored_candidates", lambda td: (cands, psi.float()))
    out = policy(_obs(16))
    torch.testing.assert_close(
        out["sampling_entropy"].squeeze(-1).double(),
        reference_entropy(20.0 * psi),
        atol=1e-5,
        rtol=0,
    )


# -- automatic temperatures ------------------------------------------------------------------


def _auto_loss(scale: float, **kwargs) -> CDPPLoss:
    torch.manual_seed(0)
    loss = CDPPLoss(make_actor(), scaled_critic(scale), eta="auto", **kwargs)
    loss.make_value_estimator(gamma=0.99)
    return loss


def _run_loss(loss: CDPPLoss, steps: int) -> TensorDict:
    torch.manual_seed(1)
    data = make_batch((64,))
    for _ in range(steps):
        out = loss(data)
    return out


def test_auto_eta_is_exactly_reward_scale_invariant():
    # The tuner has no warm-up beyond its first step: 60 updates show the invariance as well as
    # 200 did, once log_t has moved away from where it started.
    small, large = _auto_loss(0.01), _auto_loss(100.0)
    start = small.eta_tuner.log_t.clone()
    out_small, out_large = _run_loss(small, 60), _run_loss(large, 60)
    assert (small.eta_tuner.log_t - start).abs().item() > 0.05  # 60 steps: 0.089
    # The temperatures differ by the scale factor, the entropies agree.
    torch.testing.assert_close(out_small["eta"] * 0.01, out_large["eta"] * 100, rtol=1e-4, atol=0)
    torch.testing.assert_close(
        out_small["mellowmax_entropy"], out_large["mellowmax_entropy"], rtol=0, atol=1e-4
    )
    torch.testing.assert_close(small.eta_tuner.log_t, large.eta_tuner.log_t, rtol=0, atol=1e-4)


# 1000 loss updates each (~10-20 s, so in the full suite only): one target per case, the scales
# six decades apart. The other two pairings would add nothing: the test above shows the tuner
# exactly invariant to the scale.
@pytest.mark.slow
@pytest.mark.parametrize(("target", "scale"), [(0.5, 1e3), (0.9, 1e-3)])
def test_auto_eta_reaches_its_target_within_1000_updates_from_any_scale(target, scale):
    loss = _auto_loss(scale, eta_target_entropy=target)
    out = _run_loss(loss, 1000)
    assert out["mellowmax_entropy"].item() == pytest.approx(target, abs=0.02)


def test_auto_eta_is_bounded_for_a_flat_critic_and_recovers():
    tuner = AutoTemperature(0.5)
    flat = torch.full((64, 31), 7.0)
    for _ in range(500):
        tuner.step(flat)
    assert tuner.log_t.item() == pytest.approx(math.log(100.0))  # clamped, not wound up
    psi = torch.randn(64, 31)
    for _ in range(400):
        tuner.step(psi)
    entropy = normalized_entropy(tuner.temperature() * psi).mean().item()
    assert entropy == pytest.approx(0.5, abs=0.02)


def test_auto_eta_adapts_only_in_training_mode_and_is_in_the_state_dict():
    loss = _auto_loss(1.0)
    loss.eval()
    _run_loss(loss, 5)
    assert loss.eta_tuner.num_steps.item() == 0
    loss.train()
    _run_loss(loss, 5)
    assert loss.eta_tuner.num_steps.item() == 5
    state = loss.state_dict()
    assert {"eta_tuner.log_t", "eta_tuner.spread", "eta_tuner.num_steps"} <= set(state)
    other = _auto_loss(1.0)
    other.load_state_dict(state)
    torch.testing.assert_close(other.eta_tuner.log_t, loss.eta_tuner.log_t)
    # The estimator reads the loss's tuner by reference: one state, not two.
    assert other.value_estimator.eta_tuner is other.eta_tuner


def test_a_fixed_eta_loss_has_no_new_state_and_loads_an_older_state_dict():
    loss = CDPPLoss(make_actor(), make_critic())
    assert not any("tuner" in k for k in loss.state_dict())
    # What a loss saved before the diagnostics existed looked like: the same keys.
    old = {k: v.clone() for k, v in loss.state_dict().items()}
    CDPPLoss(make_actor(), make_critic()).load_state_dict(old)


def _auto_policy(scale: float, **kwargs) -> BoltzmannSamplingActor:
    torch.manual_seed(0)
    return BoltzmannSamplingActor(
        make_actor(), scaled_critic(scale), action_spec=make_spec(), beta="auto", **kwargs
    )


def test_auto_beta_adapts_on_replay_states_scale_invariantly():
    small, large = _auto_policy(0.01), _auto_policy(100.0)
    replay = _obs(64)
    for policy in (small, large):
        torch.manual_seed(2)
        for _ in range(300):
            seen = policy.adapt_temperature(replay)
    beta_small, beta_large = small[1].current_beta(), large[1].current_beta()
    torch.testing.assert_close(beta_small * 0.01, beta_large * 100, rtol=1e-4, atol=0)
    assert seen.item() == pytest.approx(0.8, abs=0.03)  # the default target
    torch.manual_seed(3)
    e_small = small(_obs(256))["sampling_entropy"].mean()
    torch.manual_seed(3)
    e_large = large(_obs(256))["sampling_entropy"].mean()
    torch.testing.assert_close(e_small, e_large, atol=1e-4, rtol=0)
    assert {"beta_tuner.log_t", "beta_tuner.spread"} <= set(small[1].state_dict())


def test_auto_beta_does_not_adapt_while_collecting():
    policy = _auto_policy(1.0)
    for _ in range(5):
        policy(_obs())
    assert policy[1].beta_tuner.num_steps.item() == 0


def test_from_loss_passes_auto_beta_and_adapts_with_the_exploring_networks():
    loss = CDPPLoss(make_actor(), make_critic(), eta="auto")
    SoftUpdate(loss, tau=0.1)
    replay = _obs(16)

    def adapted_entropy(use_target: bool) -> float:
        policy = BoltzmannSamplingActor.from_loss(
            loss, use_target=use_target, beta="auto", beta_target_entropy=0.6
        )
        assert policy[1].beta_tuner.target_entropy == 0.6
        torch.manual_seed(0)
        entropy = policy.adapt_temperature(replay)
        assert policy[1].beta_tuner.num_steps.item() == 1
        return entropy.item()

    before = {flag: adapted_entropy(flag) for flag in (True, False)}
    with torch.no_grad():  # the online critic moves; the target copy does not
        for p in loss.value_network_params.values(True, True):
            p.mul_(3.0).add_(0.5)
    assert adapted_entropy(True) == before[True]
    assert adapted_entropy(False) != before[False]


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: CDPPLoss(make_actor(), make_critic(), eta="fast"), "eta"),
        (
            lambda: CDPPLoss(make_actor(), make_critic(), eta="auto", eta_target_entropy=1.0),
            "eta_target_entropy",
        ),
        (
            lambda: CDPPLoss(make_actor(), make_critic(), eta="auto", eta_target_entropy=0.0),
            "eta_target_entropy",
        ),
        (
            lambda: BoltzmannSamplingActor(
                make_actor(), make_critic(), action_spec=make_spec(), beta="fast"
            ),
            "beta",
        ),
        (
            lambda: BoltzmannSamplingActor(
                make_actor(),
                make_critic(),
                action_spec=make_spec(),
                beta="auto",
                beta_target_entropy=1.5,
            ),
            "beta_target_entropy",
        ),
        (
            lambda: MellowmaxEstimator(
                gamma=0.9,
                actor_network=make_actor(),
                value_network=make_critic(),
                action_spec=make_spec(),
                eta="auto",
                eta_target_entropy=-0.1,
            ),
            "eta_target_entropy",
        ),
    ],
)
def test_bad_temperatures_are_value_errors_naming_the_parameter(make, match):
    with pytest.raises(ValueError, match=match):
        make()


@pytest.mark.slow  # compiles; tests/app/test_update.py keeps one compiled update in the fast tier
def test_auto_temperatures_under_torch_compile_match_eager():
    # Both tuners' updates trace as one graph (fullgraph: no graph break, no host sync) and give
    # eager's results. Traced with aot_eager (a cold Inductor compile here cost about 40 s): eta's
    # tuner, inside the loss, is compiled with Inductor and compared with eager in
    # tests/app/test_update.py. beta's adaptation runs eagerly in the app (Agent.actor_step), and
    # no CPU test compiles it with Inductor any more.
    def build():
        torch.manual_seed(0)
        actor = Actor(MLP(in_features=N_OBS, out_features=N_ACT, num_cells=[16]), spec=make_spec())
        loss = CDPPLoss(actor, make_critic(), eta="auto")
        loss.make_value_estimator(gamma=0.99)
        SoftUpdate(loss, tau=0.05)
        policy = BoltzmannSamplingActor.from_loss(loss, beta="auto")
        return loss, policy

    def update(loss, policy, data):
        out = loss(data)
        policy.adapt_temperature(data)
        return out["mellowmax_entropy"]

    data = make_batch((32,))
    eager_loss, eager_policy = build()
    compiled_loss, compiled_policy = build()
    compiled = torch.compile(update, fullgraph=True, backend="aot_eager")
    for step in range(6):
        torch.manual_seed(step)
        e_eager = update(eager_loss, eager_policy, data)
        torch.manual_seed(step)
        e_compiled = compiled(compiled_loss, compiled_policy, data)
    assert compiled_loss.eta_tuner.num_steps.item() == 6
    assert compiled_policy[1].beta_tuner.num_steps.item() == 6
    torch.testing.assert_close(e_compiled, e_eager, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(
        compiled_loss.eta_tuner.log_t, eager_loss.eta_tuner.log_t, atol=1e-5, rtol=1e-5
    )
    torch.testing.assert_close(
        compiled_policy[1].beta_tuner.log_t, eager_policy[1].beta_tuner.log_t, atol=1e-5, rtol=1e-5
    )


def test_make_value_estimator_replaces_or_drops_the_loss_tuner():
    loss = CDPPLoss(make_actor(), make_critic(), eta="auto")
    loss.make_value_estimator(eta=0.1)
    assert loss.eta == 0.1 and loss.eta_tuner is None
    assert not any("tuner" in k for k in loss.state_dict())
    loss.make_value_estimator(eta="auto", eta_target_entropy=0.7)
    assert loss.eta == "auto" and loss.eta_tuner.target_entropy == 0.7
    assert loss.value_estimator.eta_tuner is loss.eta_tuner
    assert "eta_tuner.log_t" in loss.state_dict()


def test_the_state_dict_keys_of_a_loss_with_auto_eta_are_those_of_earlier_versions():
    # Checkpoints of runs with eta="auto" hold exactly these keys, in this order (the tuner is
    # the loss's; the estimator keeps no state of its own).
    loss = CDPPLoss(make_actor(), make_critic(), eta="auto")
    loss.make_value_estimator(gamma=0.99)
    params = [f"module.0.{i}.{p}" for i in (0, 2) for p in ("weight", "bias")]
    critic = [f"module.{i}.{p}" for i in (0, 2) for p in ("weight", "bias")]
    assert list(loss.state_dict()) == [
        "action_low",
        "action_high",
        "eta_tuner.log_t",
        "eta_tuner.spread",
        "eta_tuner.num_steps",
        *[f"actor_network_params.{k}" for k in params],
        *[f"target_actor_network_params.{k}" for k in params],
        *[f"value_network_params.{k}" for k in critic],
        *[f"target_value_network_params.{k}" for k in critic],
    ]


def test_an_estimator_instance_keeps_its_own_tuner():
    loss = CDPPLoss(make_actor(), make_critic(), eta="auto")
    own = MellowmaxEstimator(
        gamma=0.9,
        actor_network=loss.actor_network,
        value_network=loss.value_network,
        action_spec=make_spec(),
        eta="auto",
    )
    loss.make_value_estimator(own)
    assert loss.value_estimator is own and loss.eta_tuner is None and loss.eta == "auto"
    keys = set(loss.state_dict())
    assert "_value_estimator.eta_tuner.log_t" in keys and "eta_tuner.log_t" not in keys


def test_target_entropies_are_validated_even_for_fixed_temperatures():
    with pytest.raises(ValueError, match="eta_target_entropy"):
        CDPPLoss(make_actor(), make_critic(), eta=0.05, eta_target_entropy=5)
    with pytest.raises(ValueError, match="beta_target_entropy"):
        BoltzmannSamplingActor(
            make_actor(), make_critic(), action_spec=make_spec(), beta=1.0, beta_target_entropy=7
        )
