"""CDPPLoss: the TorchRL LossModule contract and the CDPP-specific behaviour."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.modules import TanhModule
from torchrl.objectives import DDPGLoss, HardUpdate, SoftUpdate

from torchrl_cdpp import BoltzmannEstimator, CDPPLoss, MellowmaxEstimator

from conftest import make_actor, make_batch, make_critic, make_spec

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


def test_output_keys_and_finite_values(batch):
    out = make_loss()(batch)
    assert sorted(out.keys()) == sorted(OUT_KEYS)
    assert all(torch.isfinite(v).all() for v in out.values())
    assert out["loss_actor"].shape == () and out["loss_value"].shape == ()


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
    data.rename_key_("observation", "obs")
    data.rename_key_(("next", "observation"), ("next", "obs"))
    data.rename_key_("action", "act")
    out = loss(data)
    assert torch.isfinite(out["loss_value"])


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


def test_td_error_written_for_priorities(batch):
    loss = make_loss()
    loss(batch)
    assert batch["td_error"].shape == (8,) and (batch["td_error"] >= 0).all()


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


def test_batch_shapes(batch):
    loss = make_loss()
    out = loss(make_batch((3, 5)))
    assert torch.isfinite(out["loss_value"])
    assert loss(make_batch((1,)))["loss_value"].shape == ()


def _update_step(loss, optim, updater, data):
    out = loss(data)
    (out["loss_actor"] + out["loss_value"]).backward()
    optim.step()
    optim.zero_grad(set_to_none=True)
    updater.step()
    return out.detach()


def test_torch_compile_of_a_whole_update_step():
    torch._dynamo.reset()
    loss = make_loss()
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    updater = SoftUpdate(loss, tau=0.01)
    eager_loss = make_loss()
    eager_loss.load_state_dict(loss.state_dict())
    step = torch.compile(_update_step)
    data = make_batch((16,))
    for _ in range(3):
        out = step(loss, optim, updater, data.clone())
    assert all(torch.isfinite(v).all() for v in out.values())
    # The compiled update moved the parameters and the targets.
    assert not (loss.value_network_params == eager_loss.value_network_params).all()
    assert not (loss.target_value_network_params == eager_loss.target_value_network_params).all()


def test_compiled_loss_matches_eager_with_zero_noise():
    torch._dynamo.reset()
    loss = make_loss(noise_std=0.0)
    data = make_batch((16,))
    eager = loss(data.clone())
    compiled = torch.compile(loss)(data.clone())
    for k in OUT_KEYS:
        torch.testing.assert_close(compiled[k], eager[k], rtol=1e-5, atol=1e-5)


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
    # The estimator clamps its Monte Carlo actions to those bounds.
    assert torch.equal(loss.value_estimator.high, loss.action_high)
    out = loss(batch)
    assert torch.isfinite(out["loss_value"]) and torch.isfinite(out["loss_actor"])
    # An explicit action_spec still wins over the TanhModule.
    explicit = CDPPLoss(actor, make_critic(), action_spec=make_spec(low=-0.5, high=0.5))
    assert torch.equal(explicit.action_high, torch.full((2,), 0.5))
