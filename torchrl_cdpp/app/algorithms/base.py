"""What an algorithm of the app is: :class:`Algorithm`, its :class:`AlgoConfig` schema.

An :class:`Algorithm` owns everything that differs between algorithms: its config schema, its
loss, its exploration policy, its parameter groups (one Adam optimiser each), its policy delay,
the value its diagnostics read, the two halves of its loss for the split update, and the
defaults it resolves from the rest of the config. Shared code asks it through its hooks, never
by the algorithm's own names: the metrics it logs from an update's outputs
(:meth:`~Algorithm.update_metrics`), what its exploration policy writes that is a diagnostic
rather than replay data (:meth:`~Algorithm.policy_diagnostics`), the policy's own state that a
checkpoint keeps (:meth:`~Algorithm.policy_state`), what runs after the actor step
(:meth:`~Algorithm.after_actor_step`), its terms of the run's cost estimate
(:meth:`~Algorithm.cost`) and a check of its first updates (:meth:`~Algorithm.update_check`).
The networks, the update and the trainer are shared (:mod:`torchrl_cdpp.app.agents`). The
registry, :mod:`torchrl_cdpp.app.algorithms`, maps ``algo.name`` to an :class:`Algorithm`.

This module imports no specific algorithm and not the registry (which imports it): the names
``algo.name`` allows are the registry's, and :mod:`torchrl_cdpp.app.config`, which imports the
registry, checks them (:data:`~torchrl_cdpp.app.config.ALGO_NAME_RULE`) before it picks the
schema of an ``algo`` node by that name.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded
from torchrl.objectives import LossModule

from torchrl_cdpp.app.networks import make_actor, make_critic
from torchrl_cdpp.loss import LOSS_FUNCTIONS
from torchrl_cdpp.app.settings import MISSING, setting

__all__ = [
    "FLOAT_BYTES",
    "FORWARD_FLOP",
    "AlgoConfig",
    "Algorithm",
    "Cost",
    "ParamGroup",
    "UpdateCheck",
]

#: Bytes of a float32, and the FLOP of a forward pass per weight and row: what every cost
#: estimate counts with (:mod:`torchrl_cdpp.app.budget` and :meth:`Algorithm.cost`).
FLOAT_BYTES = 4
FORWARD_FLOP = 2


@dataclass
class AlgoConfig:
    """Settings shared by every algorithm; subclasses fill in the defaults."""

    # Its allowed values are the registry's: the config checks them (ALGO_NAME_RULE).
    name: str = setting(
        MISSING,
        doc="the algorithm; it must be the one the algo= group chose (a preset's own name)",
    )
    gamma: float = setting(0.99, gt=0, le=1, doc="discount factor, in (0, 1]")
    tau: float = setting(
        MISSING, gt=0, le=1, doc="target networks' Polyak step per update, in (0, 1]"
    )
    actor_lr: float = setting(
        MISSING,
        gt=0,
        le=1,
        doc="the actor's Adam learning rate; at most 1, as Adam's steps scale with it",
    )
    critic_lr: float = setting(
        MISSING,
        gt=0,
        le=1,
        doc="the critic's Adam learning rate; at most 1, as Adam's steps scale with it",
    )
    # Squared error for every algorithm, as in the DDPG, TD3, SAC and CDPP papers. TorchRL's
    # TD3Loss and SACLoss default to smooth_l1 (Huber), whose gradient stops growing at a TD
    # error of 1: on tasks whose values reach the hundreds (Hopper) the critic then learns
    # its scale slowly.
    loss_function: str = setting(
        "l2",
        choices=LOSS_FUNCTIONS,
        doc="the critic's loss: l2 (squared error, the papers'), l1 or smooth_l1 (Huber)",
    )


@dataclass
class ParamGroup:
    """Parameters that one Adam optimiser steps, on the loss term named ``loss_key``.

    ``fused``: Adam's own argument (True: one kernel for the whole list; None: Adam's default).
    """

    params: Iterable[torch.Tensor]
    lr: float
    loss_key: str
    fused: bool | None = True


@dataclass(frozen=True)
class Cost:
    """An algorithm's own terms of a run's cost estimate, beyond its networks and the buffer.

    Attributes:
        update_bytes: the memory one update needs beyond the networks (e.g. sets of sampled
            actions), in bytes; ``memory`` says what it holds, for the messages.
        update_flop: the FLOP one update costs beyond the networks' forward and backward passes.
        step_flop: the FLOP of one exploration step (every environment of a collector).
        update_key: the ``algo`` key the update terms grow with, named when they are too large.
        update_ratio: that key's value over its default (how far the config pushed it).
        step_key: the ``algo`` key the step cost grows with.
    """

    update_bytes: int = 0
    update_flop: float = 0.0
    step_flop: float = 0.0
    memory: str = ""
    update_key: str = ""
    update_ratio: float = 1.0
    step_key: str = ""


class UpdateCheck:
    """A check of a run's first updates that may say one line (:meth:`Algorithm.update_check`).

    The loop calls :meth:`observe` after each batch's updates with the batch's ``train/`` log,
    :meth:`finish` at the end of the run; ``done`` is saved with the checkpoint, so that a
    resumed run does not say it again.
    """

    done: bool = False

    def observe(self, updates: int, train_log: Mapping[str, Any]) -> str | None:
        """Adds a batch of ``updates`` updates; returns the line to say, if one is due."""
        return None

    def finish(self) -> str | None:
        """The line due at the end of a run shorter than the check, if any."""
        return None


class Algorithm:
    """One algorithm of the app: its schema and how it builds its loss, policy and optimisers.

    A subclass sets :attr:`name` and :attr:`config` and overrides :meth:`make_loss`; the other
    methods have the defaults of a DDPG-like algorithm (a deterministic actor, a critic under
    ``value_network``, an actor and a critic optimiser, no policy delay). One class may serve
    several names (CDPP and CDPP-B): ``Algorithm(name)`` overrides the class's name.

    Attributes:
        name: the ``algo.name`` it is registered under (and its ``conf/algo/<name>.yaml``).
        config: its schema, a subclass of :class:`AlgoConfig`.
        schema_name: the schema's entry in Hydra's ConfigStore (group ``algo``), which the
            YAML files of the algorithm name in their defaults; ``<name>_schema`` by default.
        critic_loss_key: the critic's loss term, as :meth:`critic_terms` returns it.
        critic_params_key: the loss's attribute holding the critic's parameters.
        num_critics: the critics (Q-networks) the loss trains, each with a target copy.
        unrecorded: for a key added to the schema after runs were saved, the value a saved
            ``config.yaml`` without it stands for, where that is not the key's default: what
            the code did before the key existed (:func:`~torchrl_cdpp.app.rundir.load_run_config`).
    """

    name: ClassVar[str] = ""
    config: ClassVar[type[AlgoConfig]] = AlgoConfig
    schema_name: str | None = None
    critic_loss_key: ClassVar[str] = "loss_value"
    critic_params_key: ClassVar[str] = "value_network_params"
    num_critics: ClassVar[int] = 1
    unrecorded: ClassVar[Mapping[str, Any]] = {}

    def __init__(self, name: str | None = None, config: type[AlgoConfig] | None = None):
        if name is not None:
            self.name = name
        if config is not None:
            self.config = config
        if not self.name:
            raise ValueError(f"{type(self).__name__} needs a name")
        if self.schema_name is None:
            self.schema_name = f"{self.name}_schema"

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, config={self.config.__name__})"

    # -- building the agent ---------------------------------------------------------------

    def make_actor(
        self, n_obs: int, action_spec: Bounded, network: Any, device=None
    ) -> TensorDictModuleBase:
        """The actor (``network``: the config's ``network`` node); deterministic by default.

        ``device``: where its parameters are made (``"meta"``: the budget counts them).
        """
        return make_actor(n_obs, action_spec, network.hidden_sizes, network.activation, device)

    def make_critic(
        self, n_obs: int, n_act: int, network: Any, device=None
    ) -> TensorDictModuleBase:
        """The critic Psi(s, a) / Q(s, a) the loss copies (as many times as it needs)."""
        return make_critic(n_obs, n_act, network.hidden_sizes, network.activation, device)

    def make_loss(self, algo: Any, actor, critic, action_spec: Bounded) -> LossModule:
        """The loss (``algo``: the config's ``algo`` node).

        :func:`~torchrl_cdpp.app.agents.make_agent` then makes its value estimator with
        ``algo.gamma``, the same for every algorithm.
        """
        raise NotImplementedError(f"{type(self).__name__}.make_loss")

    def make_policy(
        self, algo: Any, loss: LossModule, actor, action_spec: Bounded
    ) -> TensorDictModuleBase:
        """The exploration policy; by default the actor itself (SAC samples its own)."""
        return actor

    def critic_parameters(self, loss: LossModule) -> TensorDictBase:
        """The critic's parameters in the loss (several Q-networks stacked for TD3 and SAC)."""
        return getattr(loss, self.critic_params_key)

    def param_groups(self, algo: Any, loss: LossModule) -> dict[str, ParamGroup]:
        """One entry per optimiser, by name: ``"actor"`` and ``"critic"`` (and e.g. SAC's alpha).

        The update steps ``"critic"`` on its own and every other group in the actor's step.
        """
        return {
            "actor": ParamGroup(
                loss.actor_network_params.values(True, True), algo.actor_lr, "loss_actor"
            ),
            "critic": ParamGroup(
                self.critic_parameters(loss).values(True, True),
                algo.critic_lr,
                self.critic_loss_key,
            ),
        }

    def policy_delay(self, algo: Any) -> int:
        """Critic updates per actor (and target) update."""
        return 1

    def resolve_defaults(self, cfg: Any) -> None:
        """Fills, in place, the ``algo`` values whose default depends on the rest of ``cfg``.

        Runs when a run is prepared (so that its ``config.yaml`` records the values used) and
        again in :func:`~torchrl_cdpp.app.agents.make_agent`, where it is then a no-op.
        """

    # -- the split update's halves: (loss, batch) -> {name: tensor} -------------------------
    # Each pair replaces one ``loss(batch)`` call by its two halves, with the loss's own
    # per-term methods: the critic's terms (which write the batch's ``td_error``, as ``forward``
    # does) and the actor's. They return plain dicts of tensors; the Agent detaches them.

    def critic_terms(self, loss: LossModule, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """The critic's loss under :attr:`critic_loss_key`, and its diagnostics (DDPGLoss's)."""
        loss_value, metadata = loss.loss_value(batch)
        return {"loss_value": loss_value, **metadata}

    def actor_terms(self, loss: LossModule, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """The actor's loss ``loss_actor`` (and every other group's), with its diagnostics."""
        loss_actor, metadata = loss.loss_actor(batch)
        return {"loss_actor": loss_actor, **metadata}

    # -- diagnostics ----------------------------------------------------------------------

    def predict_value(self, loss: LossModule, td: TensorDictBase) -> torch.Tensor:
        """The online critic's value of ``td``'s state-actions (no gradient is needed).

        With several critics (:attr:`num_critics` > 1: TorchRL's losses stack them as
        ``qvalue_network_params``), the first Q-network's value.
        """
        if self.num_critics == 1:
            return loss.value_network(td)["state_action_value"].squeeze(-1)
        with loss.qvalue_network_params[0].to_module(loss.qvalue_network):
            return loss.qvalue_network(td)["state_action_value"].squeeze(-1)

    # -- the loop's hooks: what shared code asks of the algorithm ---------------------------

    def policy_diagnostics(self, policy: TensorDictModuleBase) -> dict[str, NestedKey]:
        """Entries the exploration policy writes that are diagnostics, not replay data.

        By the name they are logged under (``train/<name>``, their mean over a batch's policy
        steps); they are taken out of each batch before it is stored. None by default.
        """
        return {}

    def policy_state(self, policy: TensorDictModuleBase) -> dict[str, nn.Module]:
        """The exploration policy's own modules whose state a checkpoint keeps, by name.

        Its networks are the loss's (saved with it); this is any state of its own, such as an
        adapted temperature. None by default.
        """
        return {}

    def after_actor_step(self, policy: TensorDictModuleBase, batch: TensorDictBase) -> None:
        """Runs at the end of each actor step, after the targets moved (nothing by default)."""

    def update_metrics(
        self, means: TensorDictBase, policy: TensorDictModuleBase
    ) -> dict[str, torch.Tensor]:
        """What it logs of a batch's updates beyond the losses and values every algorithm logs.

        ``means``: each output's mean over the batch's updates that returned it. By the name
        logged (``train/<name>``), in the critic's units. None by default.
        """
        return {}

    def cost(self, cfg: Any, n_obs: int, n_act: int, critic_parameters: int) -> Cost:
        """Its own terms of the run's cost estimate (``critic_parameters``: one critic's)."""
        return Cost()

    def update_check(self, algo: Any) -> UpdateCheck:
        """The check of the run's first updates (one that never says anything by default)."""
        return UpdateCheck()

    def reference_note(self) -> str:
        """A paragraph of the config reference (docs/APP.md) after the table of ``algo`` keys:
        what their one-line docs cannot say (none by default)."""
        return ""
