"""TD3: TorchRL's :class:`~torchrl.objectives.TD3Loss` with its usual settings."""

from __future__ import annotations

from dataclasses import dataclass

from torchrl.objectives import LossModule, TD3Loss

from torchrl_cdpp.app.algorithms.ddpg import DDPG, MAX_NOISE_STD, DDPGConfig
from torchrl_cdpp.app.settings import setting

__all__ = ["TD3", "TD3Config"]


@dataclass
class TD3Config(DDPGConfig):
    """TD3 baseline (TorchRL TD3Loss) with its usual settings."""

    name: str = "td3"
    tau: float = 5e-3
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    policy_noise: float = setting(
        0.2,
        ge=0,
        le=MAX_NOISE_STD,
        doc="std of the target policy smoothing noise, in action units; at most 100, beyond "
        "which every target action is clipped to a bound",
    )
    noise_clip: float = setting(
        0.5,
        ge=0,
        le=MAX_NOISE_STD,
        doc="clip of the smoothing noise, in action units; at most 100",
    )
    policy_delay: int = setting(
        2,
        ge=1,
        le=1000,
        doc="critic updates per actor (and target) update; at most 1000, beyond which the "
        "actor hardly trains",
    )


class TD3(DDPG):
    """TD3: two Q-networks, target policy smoothing, a delayed actor; DDPG's exploration noise."""

    name = "td3"
    config = TD3Config
    critic_loss_key = "loss_qvalue"
    critic_params_key = "qvalue_network_params"
    num_critics = 2
    # Runs saved before algo.loss_function existed trained on TorchRL's default, Huber.
    unrecorded = {"loss_function": "smooth_l1"}

    def make_loss(self, algo, actor, critic, action_spec) -> LossModule:
        return TD3Loss(
            actor,
            critic,
            action_spec=action_spec,
            num_qvalue_nets=self.num_critics,
            policy_noise=algo.policy_noise,
            noise_clip=algo.noise_clip,
            loss_function=algo.loss_function,
        )

    def policy_delay(self, algo) -> int:
        return int(algo.policy_delay)

    def critic_terms(self, loss, batch):
        """TD3Loss.value_loss; the priority is the larger Q-network's squared error, as forward's."""
        loss_qvalue, metadata = loss.value_loss(batch)
        batch.set(loss.tensor_keys.priority, metadata.pop("td_error").detach().max(0)[0])
        return {"loss_qvalue": loss_qvalue, **metadata}

    def actor_terms(self, loss, batch):
        """TD3Loss.actor_loss: ``-Q_1(s, mu(s))`` with the Q-networks detached."""
        loss_actor, metadata = loss.actor_loss(batch)
        return {"loss_actor": loss_actor, **metadata}
