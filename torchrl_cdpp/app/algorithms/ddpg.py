"""DDPG: the paper's baseline, on TorchRL's :class:`~torchrl.objectives.DDPGLoss`."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import DDPGLoss, LossModule

from torchrl_cdpp.app.algorithms.base import AlgoConfig, Algorithm
from torchrl_cdpp.app.settings import setting

__all__ = ["DDPG", "DDPGConfig", "MAX_NOISE_STD"]

#: The ceiling of the noise stds (in action units): samples are clipped to the action bounds, so
#: a larger std only yields bound values (Pendulum's widest bound is 2).
MAX_NOISE_STD = 100.0


@dataclass
class DDPGConfig(AlgoConfig):
    """DDPG baseline."""

    name: str = "ddpg"
    tau: float = 1e-3
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    exploration_noise_std: float = setting(
        0.1,
        ge=0,
        le=MAX_NOISE_STD,
        doc="std of the Gaussian exploration noise, in action units; at most 100, beyond which "
        "every action is clipped to a bound",
    )


class DDPG(Algorithm):
    """DDPG with target copies of both networks and Gaussian exploration noise."""

    name = "ddpg"
    config = DDPGConfig

    def make_loss(self, algo, actor, critic, action_spec) -> LossModule:
        # The paper's DDPG baseline keeps target copies of both networks.
        return DDPGLoss(
            actor,
            critic,
            delay_actor=True,
            delay_value=True,
            loss_function=algo.loss_function,
        )

    def make_policy(self, algo, loss, actor, action_spec) -> TensorDictModuleBase:
        """The actor followed by constant Gaussian noise of std ``algo.exploration_noise_std``."""
        noise = AdditiveGaussianModule(
            spec=action_spec,
            sigma_init=float(algo.exploration_noise_std),
            sigma_end=float(algo.exploration_noise_std),
            annealing_num_steps=1,
        )
        return TensorDictSequential(actor, noise)
