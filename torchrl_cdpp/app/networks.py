"""The app's networks: the deterministic actor, the stochastic actor and the critic.

Shared by every algorithm (:mod:`torchrl_cdpp.app.algorithms`); each algorithm picks its actor.
"""

from __future__ import annotations

from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, Actor, ProbabilisticActor, TanhModule, TanhNormal, ValueOperator

__all__ = ["ACTIVATIONS", "make_actor", "make_critic", "make_stochastic_actor"]

#: ``network.activation``: the activation classes by name.
ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}


def _mlp(
    in_features: int, out_features: int, hidden_sizes: list[int], activation: str, device=None
) -> MLP:
    """The MLP every network here is built on: ``hidden_sizes`` cells of ``network.activation``.

    ``device``: where its parameters are made (``"meta"``: shapes only, to count them).
    """
    return MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=list(hidden_sizes),
        activation_class=ACTIVATIONS[activation],
        device=device,
    )


def make_actor(
    n_obs: int,
    action_spec: Bounded,
    hidden_sizes: list[int],
    activation: str = "relu",
    device=None,
) -> TensorDictSequential:
    """The deterministic actor mu: an MLP whose tanh output is scaled to the action bounds."""
    n_act = action_spec.shape[-1]
    mlp = _mlp(n_obs, n_act, hidden_sizes, activation, device)
    return TensorDictSequential(
        Actor(mlp, in_keys=["observation"], out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=["action"], spec=action_spec),
    )


def make_critic(
    n_obs: int, n_act: int, hidden_sizes: list[int], activation: str = "relu", device=None
) -> ValueOperator:
    """The critic Psi(s, a) (a Q-network for DDPG): an MLP on the concatenated state and action."""
    mlp = _mlp(n_obs + n_act, 1, hidden_sizes, activation, device)
    return ValueOperator(mlp, in_keys=["observation", "action"])


def make_stochastic_actor(
    n_obs: int,
    action_spec: Bounded,
    hidden_sizes: list[int],
    activation: str = "relu",
    device=None,
) -> ProbabilisticActor:
    """A tanh-squashed Gaussian actor within the action bounds; its mode at evaluation."""
    n_act = action_spec.shape[-1]
    mlp = _mlp(n_obs, 2 * n_act, hidden_sizes, activation, device)
    module = TensorDictModule(
        nn.Sequential(mlp, NormalParamExtractor()),
        in_keys=["observation"],
        out_keys=["loc", "scale"],
    )
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=False,
    )
