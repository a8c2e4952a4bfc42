"""SAC: TorchRL's :class:`~torchrl.objectives.SACLoss` with automatic entropy tuning."""

from __future__ import annotations

from dataclasses import dataclass

from torchrl.objectives import LossModule, SACLoss

from torchrl_cdpp.app.algorithms.base import AlgoConfig, Algorithm, ParamGroup
from torchrl_cdpp.app.networks import make_stochastic_actor
from torchrl_cdpp.app.settings import setting

__all__ = ["SAC", "SACConfig"]


@dataclass
class SACConfig(AlgoConfig):
    """SAC baseline (TorchRL SACLoss) with automatic entropy tuning."""

    name: str = "sac"
    tau: float = 5e-3
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = setting(
        3e-4, gt=0, le=1, doc="the temperature's Adam learning rate; at most 1, as for the networks"
    )
    alpha_init: float = setting(
        1.0,
        gt=0,
        le=1e4,
        doc="the entropy temperature's start value; at most 1e4, where the entropy bonus "
        "swamps any task's rewards",
    )


# What SACLoss.forward clears for torch.compile after its terms (TensorDict weak references).
_SAC_PARAMS = (
    "actor_network_params",
    "qvalue_network_params",
    "target_actor_network_params",
    "target_qvalue_network_params",
)


class SAC(Algorithm):
    """SAC (version 2: no state-value network): a stochastic actor that explores by sampling.

    Its temperature is a third parameter group, ``"alpha"``, stepped with the actor.
    """

    name = "sac"
    config = SACConfig
    critic_loss_key = "loss_qvalue"
    critic_params_key = "qvalue_network_params"
    num_critics = 2
    # Runs saved before algo.loss_function existed trained on TorchRL's default, Huber.
    unrecorded = {"loss_function": "smooth_l1"}

    def make_actor(self, n_obs, action_spec, network, device=None):
        return make_stochastic_actor(
            n_obs, action_spec, network.hidden_sizes, network.activation, device
        )

    def make_loss(self, algo, actor, critic, action_spec) -> LossModule:
        loss = SACLoss(
            actor,
            critic,
            num_qvalue_nets=self.num_critics,
            action_spec=action_spec,
            alpha_init=algo.alpha_init,
            target_entropy="auto",
            loss_function=algo.loss_function,
        )
        # SACLoss makes its target-entropy buffer on first access, which is inside the first
        # actor step: under torch.compile that changed the loss mid-run and Dynamo traced the
        # actor's terms a second time. Made here, before anything is compiled.
        loss.target_entropy  # noqa: B018
        return loss

    # make_policy: the actor itself (ExplorationType.RANDOM samples it), the base's default.

    def param_groups(self, algo, loss) -> dict[str, ParamGroup]:
        groups = super().param_groups(algo, loss)
        groups["alpha"] = ParamGroup([loss.log_alpha], algo.alpha_lr, "loss_alpha", fused=None)
        return groups

    def critic_terms(self, loss, batch):
        """SACLoss's Q-loss (``qvalue_v2_loss``); forward's ``td_error``."""
        loss_qvalue, metadata = loss.qvalue_v2_loss(batch)
        batch.set(loss.tensor_keys.priority, metadata["td_error"])
        loss._clear_weakrefs(batch, *_SAC_PARAMS)
        return {"loss_qvalue": loss_qvalue}

    def actor_terms(self, loss, batch):
        """SAC's actor and temperature losses, reduced and reported as ``SACLoss.forward`` does."""
        loss_actor, metadata = loss.actor_loss(batch)
        log_prob = metadata["log_prob"]
        weights = loss._maybe_get_priority_weight(batch)
        loss_alpha = loss._reduce_loss(loss.alpha_loss(log_prob), tensordict=batch, weights=weights)
        loss._clear_weakrefs(batch, *_SAC_PARAMS)
        return {
            "loss_actor": loss_actor,
            "loss_alpha": loss_alpha,
            "alpha": loss._alpha,
            "entropy": -log_prob.mean(),
        }

    def update_metrics(self, means, policy):
        """The entropy temperature."""
        return {"alpha": means["alpha"]} if "alpha" in means.keys() else {}
