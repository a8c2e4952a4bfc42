"""CDPPLoss: the TorchRL LossModule contract and the CDPP-specific behaviour."""

import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.modules import Actor, TanhModule, ValueOperator
from torchrl.objectives import DDPGLoss, HardUpdate, SoftUpdate

from torchrl_cdpp import BoltzmannEstimator, CDPPLoss, MellowmaxEstimator

from builders import make_actor, make_batch, make_critic, make_spec

OUT_KEYS = [
    "loss_actor",
    "loss_value",
    "pred_value",
    "target_value",
    "pred_value_max",
    "target_value_max",
    "kl_term",
    "mellowmax_entropy",
    "psi_spread",
    "eta",
]


def make_loss(**kwargs):
    loss = CDPPLoss(make_actor(), make_critic(), **kwargs)
    loss.make_value_estimator(gamma=0.99)
    return loss


def float64_loss(**kwargs) -> CDPPLoss:
    """A float64 loss whose online networks differ from their target copies."""
    loss = CDPPLoss(
        make_actor(dtype=torch.float64), make_critic(dtype=torch.float64), noise_std=0.0, **kwargs
    )
    loss.make_value_estimator(gamma=0.9)
    SoftUpdate(loss, tau=0.5)
    with torch.no_grad():
        for params in (loss.actor_network_params, loss.value_network_params):
            for p in params.values(True, True):
                p.add_(0.3 * torch.randn_like(p))
    return loss


def reference_values(loss: CDPPLoss, data: TensorDict) -> tuple[torch.Tensor, ...]:
    """``Psi(s, a)``, the target ``y`` and ``Psi(s, mu(s))`` at zero sampling noise, step by step.

    With every Monte Carlo candidate equal to its centre, M_eta of a set is Psi at the centre:
    the target of eq. 19 is DDPG's, from the target networks.
    """

    def run(module, params, td):
        with params.to_module(module):
            return module(td.clone())["state_action_value" if module is critic else "action"]

    critic = loss.value_network
    obs, nxt = data.select("observation"), data["next"].select("observation")
    with torch.no_grad():
        q = run(critic, loss.value_network_params, data.select("observation", "action"))
        mu_next = run(loss.actor_network, loss.target_actor_network_params, nxt)
        q_next = run(critic, loss.target_value_network_params, nxt.set("action", mu_next))
        mu = run(loss.actor_network, loss.actor_network_params, obs)
        q_mu = run(critic, loss.value_network_params, obs.set("action", mu))
    live = (~data["next", "terminated"]).double()
    y = data["next", "reward"] + loss.gamma * live * q_next
    return q.squeeze(-1), y.squeeze(-1), q_mu.squeeze(-1)


def reference_losses(loss: CDPPLoss, data: TensorDict) -> dict[str, torch.Tensor]:
    """The losses of eq. 19 and Algorithm 3 and the diagnostics, at zero sampling noise."""
    q, y, q_mu = reference_values(loss, data)
    zero = torch.zeros((), dtype=torch.float64)
    return {
        "loss_value": ((q - y) ** 2).mean(),
        "loss_actor": -q_mu.mean(),
        "pred_value": q.mean(),
        "target_value": y.mean(),
        "pred_value_max": q.max(),
        "target_value_max": y.max(),
        "kl_term": zero,  # Psi^-(s, a) minus M_eta of a set of copies of a
        "mellowmax_entropy": zero + 1,  # a softmax over equal values is uniform
        "psi_spread": zero,
        "eta": zero + loss.eta,
    }


def test_outputs_match_a_float64_reference():
    loss = float64_loss(eta=0.2)
    data = make_batch((8,), dtype=torch.float64)
    data["next", "terminated"][:3] = True
    out = loss(data)
    assert sorted(out.keys()) == sorted(OUT_KEYS)
    assert out["loss_actor"].shape == () and out["loss_value"].shape == ()
    expected = reference_losses(loss, data)
    assert expected["loss_value"] > 0.01  # the online and target critics differ
    for key in OUT_KEYS:
        torch.testing.assert_close(out[key], expected[key], rtol=1e-10, atol=1e-10, msg=key)


def test_default_estimator_is_mellowmax_and_make_value_estimator_sets_gamma():
    loss = CDPPLoss(make_actor(), make_critic())
    assert isinstance(loss.value_estimator, MellowmaxEstimator)
    assert loss.value_estimator.gamma == 0.99
    loss.make_value_estimator("mellowmax", gamma=0.9)
    assert loss.value_estimator.gamma == 0.9 and loss.gamma == 0.9
    loss.make_value_estimator("boltzmann")
    assert isinstance(loss.value_estimator, BoltzmannEstimator)
    assert loss.operator == "boltzmann" and loss.value_estimator.gamma == 0.9
    assert isinstance(
        CDPPLoss(make_actor(), make_critic(), operator="boltzmann").value_estimator,
        BoltzmannEstimator,
    )
    with pytest.raises(NotImplementedError, match="td0|TD0"):
        loss.make_value_estimator("td0")


def test_the_estimator_holds_the_targets_hyperparameters():
    loss = CDPPLoss(make_actor(), make_critic(), eta=0.2, num_samples=7, noise_std=0.3, alpha=0.5)
    est = loss.value_estimator
    expected = {"eta": 0.2, "num_samples": 7, "noise_std": 0.3, "alpha": 0.5, "gamma": 0.99}
    assert {k: getattr(loss, k) for k in expected} == expected
    assert {k: est.hyperparameters()[k] for k in expected} == expected
    # A new estimator keeps what it is not told to change: the discount, then the operator.
    loss.make_value_estimator(gamma=0.9)
    assert loss.value_estimator is not est and loss.gamma == 0.9
    assert {k: getattr(loss.value_estimator, k) for k in expected} == {**expected, "gamma": 0.9}
    loss.make_value_estimator("boltzmann", num_samples=3)
    assert loss.operator == "boltzmann" and (loss.num_samples, loss.eta) == (3, 0.2)
    loss.make_value_estimator(noise_std=0.0)
    assert isinstance(loss.value_estimator, BoltzmannEstimator) and loss.num_samples == 3
    # The loss keeps no copy that could drift from the estimator.
    with pytest.raises(AttributeError, match=r"make_value_estimator\(noise_std=...\)"):
        loss.noise_std = 0.5
    assert not {"eta", "num_samples", "noise_std", "alpha", "gamma"} & set(vars(loss))


def test_the_loss_operator_picks_the_estimator_class():
    for operator, cls in (("mellowmax", MellowmaxEstimator), ("boltzmann", BoltzmannEstimator)):
        loss = CDPPLoss(make_actor(), make_critic(), operator=operator)
        assert type(loss.value_estimator) is cls and loss.operator == operator
        loss.make_value_estimator(gamma=0.5)  # the operator stays
        assert type(loss.value_estimator) is cls


def test_zero_noise_target_equals_torchrl_ddpg_target(batch):
    actor, critic = make_actor(), make_critic()
    cdpp = CDPPLoss(actor, critic, noise_std=0.0)
    ddpg = DDPGLoss(actor, critic, delay_actor=True)
    cdpp.make_value_estimator(gamma=0.97)
    ddpg.make_value_estimator(gamma=0.97)
    batch["next", "terminated"][:3] = True
    out_c, out_d = cdpp(batch.clone()), ddpg(batch.clone())
    torch.testing.assert_close(
        out_c["target_value"], out_d["target_value"].mean(), rtol=1e-5, atol=1e-6
    )
    torch.testing.assert_close(out_c["loss_value"], out_d["loss_value"], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out_c["loss_actor"], out_d["loss_actor"])


def _grads(module):
    return [p.grad for p in module.parameters()]


def test_gradient_routing(batch):
    loss = make_loss()
    out = loss(batch)
    out["loss_actor"].backward()
    assert all(g is not None and g.abs().sum() > 0 for g in _grads(loss.actor_network_params))
    assert all(g is None for g in _grads(loss.value_network_params))
    loss.zero_grad(set_to_none=True)
    loss(batch)["loss_value"].backward()
    assert all(g is not None for g in _grads(loss.value_network_params))
    assert all(g is None for g in _grads(loss.actor_network_params))


def test_targets_move_only_with_the_updater(batch):
    loss = make_loss()
    updater = SoftUpdate(loss, tau=0.5)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    target_before = loss.target_value_network_params.clone()
    actor_target_before = loss.target_actor_network_params.clone()
    out = loss(batch)
    (out["loss_actor"] + out["loss_value"]).backward()
    optim.step()
    assert (loss.target_value_network_params == target_before).all()
    assert (loss.target_actor_network_params == actor_target_before).all()
    assert not (loss.value_network_params == target_before).all()
    updater.step()
    assert not (loss.target_value_network_params == target_before).all()
    assert not (loss.target_actor_network_params == actor_target_before).all()
    HardUpdate(loss, value_network_update_interval=1).step()
    assert (loss.target_value_network_params == loss.value_network_params.data).all()


def test_target_value_uses_the_target_networks(batch):
    loss = CDPPLoss(make_actor(), make_critic(), noise_std=0.0)
    y0 = loss(batch.clone())["target_value"]
    with torch.no_grad():
        for p in loss.value_network_params.values(True, True):
            p.add_(1.0)  # online critic changes, targets do not
    torch.testing.assert_close(loss(batch.clone())["target_value"], y0)


def test_set_keys_unknown_raises_and_renamed_keys_are_honoured(batch):
    loss = make_loss(noise_std=0.0)
    ref = loss(batch.clone())
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(rewardz="r")
    renamed = batch.clone()
    renamed.rename_key_(("next", "reward"), ("next", "r"))
    renamed.rename_key_(("next", "terminated"), ("next", "term"))
    loss.set_keys(reward="r", terminated="term", priority="prio")
    assert ("next", "r") in loss.in_keys
    out = loss(renamed)
    torch.testing.assert_close(out["loss_value"], ref["loss_value"])
    assert "prio" in renamed.keys()


def test_renamed_action_and_value_keys():
    spec = make_spec()
    net_a, net_c = make_actor().module, make_critic().module
    actor = TensorDictModule(net_a, in_keys=["obs"], out_keys=["act"])
    critic = TensorDictModule(net_c, in_keys=["obs", "act"], out_keys=["q"])
    loss = CDPPLoss(actor, critic, action_spec=spec)
    loss.set_keys(action="act", state_action_value="q")
    data = make_batch()
    plain = CDPPLoss(
        Actor(net_a, spec=spec), ValueOperator(net_c, in_keys=["observation", "action"])
    )
    torch.manual_seed(3)
    expected = plain(data.clone())
    data.rename_key_("observation", "obs")
    data.rename_key_(("next", "observation"), ("next", "obs"))
    data.rename_key_("action", "act")
    torch.manual_seed(3)
    out = loss(data)
    for key in OUT_KEYS:  # the same networks and noise, only the keys renamed
        torch.testing.assert_close(out[key], expected[key], rtol=0, atol=0, msg=key)


def test_keyword_call_returns_tuple_in_out_keys_order(batch):
    loss = make_loss(noise_std=0.0)
    ref = loss(batch.clone())
    values = loss(**{"_".join(k) if isinstance(k, tuple) else k: batch[k] for k in loss.in_keys})
    assert isinstance(values, tuple) and len(values) == len(loss.out_keys)
    for name, v in zip(loss.out_keys, values, strict=True):
        torch.testing.assert_close(v, ref[name])


def test_reduction_none_gives_per_sample_losses(batch):
    loss = make_loss(reduction="none", noise_std=0.0)
    out = loss(batch.clone())
    assert out["loss_value"].shape == (8,) and out["loss_actor"].shape == (8,)
    mean = make_loss(noise_std=0.0)
    mean.load_state_dict(loss.state_dict())
    torch.testing.assert_close(out["loss_value"].mean(), mean(batch.clone())["loss_value"])
    loss_sum = make_loss(reduction="sum", noise_std=0.0)
    loss_sum.load_state_dict(loss.state_dict())
    torch.testing.assert_close(out["loss_actor"].sum(), loss_sum(batch.clone())["loss_actor"])


def test_priority_weights_scale_the_losses(batch):
    loss = make_loss(reduction="none", noise_std=0.0)
    plain = loss(batch.clone())
    weighted = batch.clone()
    weighted["priority_weight"] = torch.linspace(0.0, 2.0, 8)
    out = loss(weighted)
    torch.testing.assert_close(out["loss_value"], plain["loss_value"] * weighted["priority_weight"])
    torch.testing.assert_close(out["loss_actor"], plain["loss_actor"] * weighted["priority_weight"])


def test_td_error_written_for_priorities():
    loss = float64_loss()
    data = make_batch((8,), dtype=torch.float64)
    loss(data)
    q, y, _ = reference_values(loss, data)
    assert data["td_error"].shape == (8,) and ((q - y).abs() > 1e-3).all()
    torch.testing.assert_close(data["td_error"], (q - y) ** 2, rtol=1e-10, atol=1e-12)


def test_state_dict_round_trip(batch):
    loss = make_loss(noise_std=0.0)
    SoftUpdate(loss, tau=0.3)
    with torch.no_grad():
        for p in loss.value_network_params.values(True, True):
            p.mul_(1.5)
    other = make_loss(noise_std=0.0)
    other.load_state_dict(loss.state_dict())
    for k in ("loss_actor", "loss_value", "target_value"):
        torch.testing.assert_close(other(batch.clone())[k], loss(batch.clone())[k])
    assert any("target_value_network_params" in k for k in loss.state_dict())


def test_action_spec_from_the_actor_and_errors():
    loss = CDPPLoss(make_actor(make_spec(low=-2.0, high=0.5)), make_critic())
    assert torch.equal(loss.action_low, torch.full((2,), -2.0))
    bare = TensorDictModule(make_actor().module, in_keys=["observation"], out_keys=["action"])
    with pytest.raises(ValueError, match="action_spec") as info:
        CDPPLoss(bare, make_critic())
    # The three places the bounds may come from are all named.
    assert all(part in str(info.value) for part in ("action_spec=", "spec=", "TanhModule"))
    from torchrl.data import Unbounded

    with pytest.raises(ValueError, match="bounded"):
        CDPPLoss(bare, make_critic(), action_spec=Unbounded((2,)))


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"eta": 0.0}, "eta"),
        ({"eta": -0.05}, "eta"),
        ({"num_samples": 0}, "num_samples"),
        ({"num_samples": 2.5}, "num_samples"),
        ({"noise_std": -1.0}, "noise_std"),
        ({"alpha": -1.0}, "alpha"),
        ({"operator": "softmax"}, "operator"),
        ({"loss_function": "huber"}, "loss_function"),
        ({"reduction": "avg"}, "reduction"),
    ],
)
def test_invalid_hyperparameters_raise_value_error(kwargs, name):
    with pytest.raises(ValueError, match=name):
        CDPPLoss(make_actor(), make_critic(), **kwargs)


def test_missing_key_raises_key_error_naming_it(batch):
    loss = make_loss()
    del batch["next", "terminated"]
    with pytest.raises(KeyError, match="terminated"):
        loss(batch)


def test_batch_shapes():
    # Any batch shape: the same transitions in a [3, 5] batch or flattened give the same loss.
    loss = make_loss()
    data = make_batch((3, 5))
    shaped_data, flat_data = data.clone(), data.reshape(-1)
    torch.manual_seed(1)
    shaped = loss(shaped_data)
    torch.manual_seed(1)
    flat = loss(flat_data)
    assert shaped_data["td_error"].shape == (3, 5) and flat_data["td_error"].shape == (15,)
    torch.testing.assert_close(shaped_data["td_error"].reshape(-1), flat_data["td_error"])
    for key in OUT_KEYS:
        torch.testing.assert_close(shaped[key], flat[key], rtol=1e-6, atol=1e-6, msg=key)
    assert loss(make_batch((1,)))["loss_value"].shape == ()


def _update_step(loss, optim, updater, data, forward=None):
    out = (loss if forward is None else forward)(data)
    (out["loss_actor"] + out["loss_value"]).backward()
    optim.step()
    optim.zero_grad(set_to_none=True)
    updater.step()
    return out.detach()


def _check_compiled_update(compile_whole_step: bool, backend: str):
    # The compiled update must give what the eager one gives, step after step (with Inductor,
    # only where it draws eager's random numbers: fallback_random, as tests/app/test_update.py).
    from torch._dynamo.testing import CompileCounterWithBackend

    torch._dynamo.reset()

    def build():
        torch.manual_seed(0)
        loss = make_loss()
        return loss, torch.optim.Adam(loss.parameters(), lr=1e-3), SoftUpdate(loss, tau=0.01)

    eager, compiled = build(), build()
    initial = eager[0].value_network_params.clone()
    counter = CompileCounterWithBackend(backend)
    if compile_whole_step:
        step = torch.compile(_update_step, backend=counter)
    else:  # the app's layout: the loss compiled, backward, Adam and the targets eager
        forward = torch.compile(compiled[0], backend=counter)
        step = functools.partial(_update_step, forward=forward)
    data = make_batch((16,))
    for i in range(3):
        torch.manual_seed(i)
        out_eager = _update_step(*eager, data.clone())
        torch.manual_seed(i)
        out = step(*compiled, data.clone())
        for key in OUT_KEYS:
            torch.testing.assert_close(out[key], out_eager[key], rtol=1e-5, atol=1e-5)
    assert counter.frame_count >= 1 and counter.op_count > 0  # dynamo compiled it
    for name in ("value_network_params", "target_value_network_params", "actor_network_params"):
        moved, reference = getattr(compiled[0], name), getattr(eager[0], name)
        torch.testing.assert_close(moved, reference, rtol=1e-5, atol=1e-6, msg=name)
    # ... and the update did move them: the parameters and, through SoftUpdate, the targets.
    assert not (compiled[0].value_network_params == initial).all()
    assert not (compiled[0].target_value_network_params == initial).all()


# A user's update with the loss compiled (backward, Adam and the targets eager), traced by
# Dynamo and AOTAutograd without Inductor's code generation. In the full suite: the fast tier's
# compiled update is tests/app/test_update.py's compiled agent, the same tracing of CDPPLoss.
@pytest.mark.slow
def test_torch_compile_of_the_loss_in_an_update_step():
    _check_compiled_update(compile_whole_step=False, backend="aot_eager")


@pytest.mark.slow  # a step with graph breaks (backward, Adam)
def test_torch_compile_of_a_whole_update_step():
    # The layout of a user who compiles the whole step, as LeanRL does: Dynamo's graph breaks at
    # backward and Adam, traced with aot_eager. Inductor's code for CDPPLoss's forward and
    # backward (with eager's random numbers) is checked in tests/app/test_update.py; compiling
    # it a second time here cost about 60 s of a cold CI run on a 2-core machine.
    _check_compiled_update(compile_whole_step=True, backend="aot_eager")


def test_lazy_keyword_call_with_tensordict_free_modules():
    # The out_keys filter of TorchRL losses works here too.
    loss = make_loss()
    loss.select_out_keys("loss_actor", "loss_value")
    data = make_batch()
    la, lv = loss(**{"_".join(k) if isinstance(k, tuple) else k: data[k] for k in loss.in_keys})
    assert la.shape == () and lv.shape == ()
    assert isinstance(loss(data), TensorDict)


def test_action_bounds_from_the_tanh_module_of_a_ddpg_style_actor(batch):
    # TorchRL's DDPG actor: TensorDictSequential(MLP writing "param", TanhModule), no spec.
    actor = TensorDictSequential(
        TensorDictModule(make_actor().module[0], in_keys=["observation"], out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=["action"], spec=make_spec(low=-2.0, high=2.0)),
    )
    assert getattr(actor, "spec", None) is None
    loss = CDPPLoss(actor, make_critic())
    assert torch.equal(loss.action_low, torch.full((2,), -2.0))
    assert torch.equal(loss.action_high, torch.full((2,), 2.0))
    # The estimator clamps its Monte Carlo actions to those bounds: with noise large enough to
    # reach them, the loss is that of an explicit spec with the same bounds, not of [-1, 1].
    assert torch.equal(loss.value_estimator.high, loss.action_high)
    kwargs = {"noise_std": 3.0}
    same = CDPPLoss(actor, make_critic(), action_spec=make_spec(low=-2.0, high=2.0), **kwargs)
    narrow = CDPPLoss(actor, make_critic(), action_spec=make_spec(low=-1.0, high=1.0), **kwargs)
    wide = CDPPLoss(actor, make_critic(), **kwargs)
    networks = {k: v for k, v in wide.state_dict().items() if not k.startswith("action_")}
    for other in (same, narrow):
        other.load_state_dict(networks, strict=False)  # the same networks, their own bounds
    targets = []
    for each in (wide, same, narrow):
        torch.manual_seed(5)
        targets.append(each(batch.clone())["target_value"])
    torch.testing.assert_close(targets[0], targets[1], rtol=0, atol=0)
    assert not torch.equal(targets[0], targets[2])
    # An explicit action_spec still wins over the TanhModule.
    explicit = CDPPLoss(actor, make_critic(), action_spec=make_spec(low=-0.5, high=0.5))
    assert torch.equal(explicit.action_high, torch.full((2,), 0.5))
