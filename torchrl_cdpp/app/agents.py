"""Agents of the training app: networks, loss, exploration policy, optimisers and the update.

One small builder per algorithm says how to make its loss and its exploration policy; the
networks, the optimisers and the update step are shared (BenchMARL's layout). Adding an
algorithm is a builder, a config dataclass and a YAML file.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, Actor, AdditiveGaussianModule, TanhModule, ValueOperator
from torchrl.objectives import DDPGLoss, LossModule, SoftUpdate

from torchrl_cdpp import BoltzmannSamplingActor, CDPPLoss

__all__ = ["ALGORITHMS", "Agent", "AlgorithmSpec", "make_actor", "make_agent", "make_critic"]

_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}


def make_actor(
    n_obs: int, action_spec: Bounded, hidden_sizes: list[int], activation: str = "relu"
) -> TensorDictSequential:
    """The deterministic actor mu: an MLP whose tanh output is scaled to the action bounds."""
    n_act = action_spec.shape[-1]
    mlp = MLP(
        in_features=n_obs,
        out_features=n_act,
        num_cells=list(hidden_sizes),
        activation_class=_ACTIVATIONS[activation],
    )
    return TensorDictSequential(
        Actor(mlp, in_keys=["observation"], out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=["action"], spec=action_spec),
    )


def make_critic(
    n_obs: int, n_act: int, hidden_sizes: list[int], activation: str = "relu"
) -> ValueOperator:
    """The critic Psi(s, a) (a Q-network for DDPG): an MLP on the concatenated state and action."""
    mlp = MLP(
        in_features=n_obs + n_act,
        out_features=1,
        num_cells=list(hidden_sizes),
        activation_class=_ACTIVATIONS[activation],
    )
    return ValueOperator(mlp, in_keys=["observation", "action"])


def _cdpp_loss(algo, actor, critic, action_spec) -> LossModule:
    loss = CDPPLoss(
        actor,
        critic,
        action_spec=action_spec,
        eta=algo.eta,
        num_samples=algo.num_samples,
        noise_std=algo.noise_std,
        alpha=algo.alpha,
        operator=algo.operator,
    )
    loss.make_value_estimator(gamma=algo.gamma)
    return loss


def _cdpp_policy(algo, loss, actor, action_spec) -> TensorDictModuleBase:
    # Algorithm 2: Boltzmann sampling around the target actor, scored by the target critic.
    return BoltzmannSamplingActor.from_loss(
        loss,
        use_target=algo.policy_use_target,
        num_samples=algo.policy_num_samples,
        noise_std=algo.policy_noise_std,
        beta=algo.beta,
    )


def _ddpg_loss(algo, actor, critic, action_spec) -> LossModule:
    # The paper's DDPG baseline keeps target copies of both networks.
    loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
    loss.make_value_estimator(gamma=algo.gamma)
    return loss


def _ddpg_policy(algo, loss, actor, action_spec) -> TensorDictModuleBase:
    noise = AdditiveGaussianModule(
        spec=action_spec,
        sigma_init=float(algo.exploration_noise_std),
        sigma_end=float(algo.exploration_noise_std),
        annealing_num_steps=1,
    )
    return TensorDictSequential(actor, noise)


@dataclass(frozen=True)
class AlgorithmSpec:
    """How an algorithm builds its loss and its exploration policy."""

    make_loss: Callable  # (algo_cfg, actor, critic, action_spec) -> LossModule
    make_policy: Callable  # (algo_cfg, loss, actor, action_spec) -> exploration policy


#: The algorithms of the app, by ``algo.name``.
ALGORITHMS: dict[str, AlgorithmSpec] = {
    "cdpp": AlgorithmSpec(_cdpp_loss, _cdpp_policy),
    "cdpp_b": AlgorithmSpec(_cdpp_loss, _cdpp_policy),
    "ddpg": AlgorithmSpec(_ddpg_loss, _ddpg_policy),
}


@dataclass
class Agent:
    """Everything that learns: the loss (networks and targets), optimisers and target updater."""

    loss: LossModule
    updater: SoftUpdate
    exploration_policy: TensorDictModuleBase
    eval_policy: TensorDictModuleBase
    optim_actor: torch.optim.Optimizer
    optim_critic: torch.optim.Optimizer
    max_grad_norm: float | None = None

    def __post_init__(self) -> None:
        self._update = self._update_eager

    def compile(self, *, cudagraphs: bool = False) -> None:
        """Compiles the whole update (loss, backward, Adam steps, target update), as LeanRL."""
        update = torch.compile(self._update_eager)
        if cudagraphs:
            from tensordict.nn import CudaGraphModule

            update = CudaGraphModule(update, in_keys=[], out_keys=[], warmup=5)
        self._update = update

    def _update_eager(self, batch: TensorDictBase) -> TensorDict:
        out = self.loss(batch)
        # loss_actor reaches only the actor, loss_value only the critic: one backward suffices.
        (out["loss_actor"] + out["loss_value"]).backward()
        if self.max_grad_norm is not None:
            for name, params in (
                ("actor", self.loss.actor_network_params),
                ("critic", self.loss.value_network_params),
            ):
                norm = nn.utils.clip_grad_norm_(list(params.values(True, True)), self.max_grad_norm)
                out[f"grad_norm_{name}"] = norm
        self.optim_actor.step()
        self.optim_critic.step()
        self.optim_actor.zero_grad(set_to_none=True)
        self.optim_critic.zero_grad(set_to_none=True)
        self.updater.step()
        return out.detach()

    def update(self, batch: TensorDictBase) -> TensorDict:
        """One gradient step on actor and critic and one soft target update."""
        return self._update(batch)

    def state_dict(self) -> dict:
        return {
            "loss": self.loss.state_dict(),
            "optim_actor": self.optim_actor.state_dict(),
            "optim_critic": self.optim_critic.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optim_actor.load_state_dict(state["optim_actor"])
        self.optim_critic.load_state_dict(state["optim_critic"])


def make_agent(cfg, n_obs: int, action_spec: Bounded, device: torch.device) -> Agent:
    """Builds the agent named by ``cfg.algo.name`` for a task's observation size and actions."""
    algo, net = cfg.algo, cfg.network
    action_spec = action_spec.to(device)
    actor = make_actor(n_obs, action_spec, net.hidden_sizes, net.activation).to(device)
    critic = make_critic(n_obs, action_spec.shape[-1], net.hidden_sizes, net.activation)
    critic = critic.to(device)
    spec = ALGORITHMS[algo.name]
    loss = spec.make_loss(algo, actor, critic, action_spec)
    # The updater first: a loss warns when its target parameters are read without one.
    updater = SoftUpdate(loss, tau=algo.tau)
    policy = spec.make_policy(algo, loss, actor, action_spec)
    # fused=True: one kernel for the whole parameter list instead of a loop of small ops.
    actor_params = loss.actor_network_params.values(True, True)
    critic_params = loss.value_network_params.values(True, True)
    optim_actor = torch.optim.Adam(actor_params, lr=algo.actor_lr, fused=True)
    optim_critic = torch.optim.Adam(critic_params, lr=algo.critic_lr, fused=True)
    return Agent(
        loss=loss,
        updater=updater,
        exploration_policy=policy,
        eval_policy=actor,
        optim_actor=optim_actor,
        optim_critic=optim_critic,
        max_grad_norm=cfg.optim.max_grad_norm,
    )
