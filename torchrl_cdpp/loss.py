"""CDPPLoss: the actor-critic losses of Continuous Dynamic Policy Programming (Algorithm 3)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import TensorSpec
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import _cache_values, dispatch_value_estimator, distance_loss

from torchrl_cdpp._checks import check_choice, check_flag
from torchrl_cdpp.operators import check_operator
from torchrl_cdpp.sampling import action_bounds
from torchrl_cdpp.temperature import ETA_TARGET_ENTROPY, PAPER_ETA

__all__ = ["LOSS_FUNCTIONS", "CDPPLoss"]

#: The critic losses (TorchRL's ``distance_loss``): ``"l2"``, squared error, is the paper's.
LOSS_FUNCTIONS = ("l1", "l2", "smooth_l1")
_REDUCTIONS = ("none", "mean", "sum")


class _EstimatorAttribute:
    """A loss attribute read from its value estimator, the one home of the target's settings."""

    def __init__(self, name: str, doc: str) -> None:
        self.name = name
        self.__doc__ = f"{doc} (read from the value estimator)."

    def __get__(self, loss, owner=None):
        if loss is None:
            return self
        estimator = loss._value_estimator
        if estimator is None:  # hasattr(loss, "gamma") is False until one is built
            raise AttributeError(f"{self.name}: the loss has no value estimator yet")
        return getattr(estimator, self.name)

    def __set__(self, loss, value) -> None:
        raise AttributeError(
            f"{self.name} is a setting of the loss's value estimator: "
            f"use loss.make_value_estimator({self.name}=...)"
        )


class CDPPLoss(LossModule):
    """The CDPP loss: a relative-entropy-regularised critic target and DDPG's actor loss.

    A drop-in replacement for :class:`~torchrl.objectives.DDPGLoss`, with the same inputs.

    * Critic (eq. 19): ``loss_value = l(Psi(s, a), y)`` with the Monte Carlo soft target ``y``
      computed by :class:`~torchrl_cdpp.MellowmaxEstimator` (the default value estimator) from the
      *target* actor and critic, no gradient through ``y``.
    * Actor (Algorithm 3): the deterministic policy gradient ``loss_actor = -Psi(s, mu(s))`` with
      the critic's parameters detached, so it only reaches the actor.

    The output also says whether CDPP's target does anything at this reward scale (detached,
    reduced like ``pred_value``): ``kl_term``, the relative-entropy term
    ``Psi^-(s, a) - M_eta[Psi^-(s, A_MC(s, a))]`` before ``alpha``; ``mellowmax_entropy``, the
    entropy of ``softmax(eta * Psi^-)`` over the next-state set divided by ``log(m + 1)`` (1: the
    soft maximum is the mean, 0: it is the max); ``psi_spread``, the population standard
    deviation of Psi^- over that set; and ``eta``, the inverse temperature used.

    Both losses use the prioritized-replay weights (``priority_weight``) when present, and the
    squared TD error is written to the input under ``td_error`` for priority updates. A batch of
    n-step transitions (``steps_to_next_obs``, written by TorchRL's multi-step transforms) gets
    the ``gamma ** n`` discount on the next state's soft value, as ``DDPGLoss`` does.

    Args:
        actor_network: the deterministic actor mu, writing ``action``.
        value_network: the critic Psi, reading the state entries and ``action`` and writing
            ``state_action_value``.

    Keyword Args:
        action_spec: the bounded action spec (or a Composite holding ``action``). If omitted
            and the actor has no ``spec`` (TorchRL's DDPG actor, ``TensorDictSequential(MLP
            actor, TanhModule)``), the bounds are those of the ``TanhModule`` writing ``action``
            (see :func:`~torchrl_cdpp.sampling.resolve_action_spec`); otherwise
            it is taken from the actor's ``spec``; an unbounded spec is an error.
        eta: inverse temperature of the KL regularisation: a number > 0 (paper: 0.05), or
            ``"auto"``, adapted in every forward call in training mode so that the normalised
            entropy of ``softmax(eta * Psi^-)`` over the next-state set tracks
            ``eta_target_entropy`` (:class:`~torchrl_cdpp.temperature.AutoTemperature`;
            reward-scale invariant; its state is in ``state_dict`` under ``eta_tuner``).
        eta_target_entropy: the target of ``eta="auto"``, in ``(0, 1)``.
        num_samples: Monte Carlo samples ``m`` per set for the critic target (>= 1). Paper: 30.
        noise_std: standard deviation of the target's sampling noise (>= 0). Paper: 0.1.
        alpha: coefficient of the relative-entropy term (>= 0; 0 removes it). Paper: 1.
        kl_center: where the current-state Monte Carlo set of the relative-entropy term is
            centred: ``"action"`` (the paper's Algorithm 3, the replayed action) or
            ``"policy"`` (an extension: the target actor's action ``mu^-(s)``, which makes the
            term an advantage; with ``alpha = 1`` action gaps then grow without bound, see
            :class:`~torchrl_cdpp.MellowmaxEstimator`).
        operator: the soft maximum of eq. 19, by the name of its estimator: ``"mellowmax"``
            (CDPP, :class:`~torchrl_cdpp.MellowmaxEstimator`) or ``"boltzmann"`` (CDPP-B,
            :class:`~torchrl_cdpp.BoltzmannEstimator`). The estimator's class is the operator;
            this is the only way to choose it.
        mc_dtype: ``None`` (default: the critic's dtype, float32 for the usual networks),
            ``torch.float32``, ``torch.bfloat16`` or ``torch.float16``: the dtype of the
            hidden-to-hidden matmuls of the target critic on the Monte Carlo sets (the
            target's cost), computed about each set's centre so that the error is relative to
            the spread of Psi within the set. Everything else (the first and output layers,
            Mellowmax, the target, the diagnostics, both losses and the exploration policy)
            stays in the critic's dtype. bfloat16 errs by about 1% of the spread (3-4% at
            worst) on Psi minus its set mean; docs/PERFORMANCE.md has the measured bounds.
            See :class:`~torchrl_cdpp.MellowmaxEstimator`.
        delay_actor, delay_value: keep target copies of the actor / critic (the paper uses both).
        separate_losses: ``False`` (default) or ``True``, as in ``DDPGLoss``: with ``True``, the
            parameters the critic shares with the actor (a shared trunk) are trained by the
            actor's loss only; ``loss_value`` then reaches the critic's own parameters alone.
            Either way ``loss_actor`` never reaches the critic's parameters.
        loss_function: ``"l2"`` (paper), ``"l1"`` or ``"smooth_l1"``.
        reduction: ``"mean"``, ``"sum"`` or ``"none"`` (per-sample losses).
        use_prioritized_weights: ``"auto"`` (use ``priority_weight`` when the batch has it),
            ``True`` or ``False``.

    The critic target's hyperparameters (``eta``, ``eta_target_entropy``, ``num_samples``,
    ``noise_std``, ``alpha``, ``kl_center``, ``mc_dtype``, and the discount ``gamma``, 0.99 by default) live on
    the value estimator, built here; the loss's attributes of those names read them from it.
    ``loss.make_value_estimator(gamma=0.9)`` builds a new estimator with that change and the
    other values kept; ``loss.make_value_estimator("boltzmann")`` changes the operator.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import MLP, Actor, ValueOperator
        >>> from torchrl.objectives import SoftUpdate
        >>> from torchrl_cdpp import CDPPLoss
        >>> _ = torch.manual_seed(0)
        >>> n_obs, n_act = 3, 2
        >>> spec = Bounded(-torch.ones(n_act), torch.ones(n_act), (n_act,))
        >>> actor = Actor(MLP(in_features=n_obs, out_features=n_act, num_cells=[32]), spec=spec)
        >>> critic = ValueOperator(
        ...     MLP(in_features=n_obs + n_act, out_features=1, num_cells=[32]),
        ...     in_keys=["observation", "action"],
        ... )
        >>> loss = CDPPLoss(actor, critic)  # bounds taken from the actor's spec
        >>> loss.make_value_estimator(gamma=0.99)
        >>> updater = SoftUpdate(loss, tau=5e-3)
        >>> data = TensorDict({
        ...     "observation": torch.randn(4, n_obs), "action": spec.rand((4,)),
        ...     ("next", "observation"): torch.randn(4, n_obs), ("next", "reward"): torch.randn(4, 1),
        ...     ("next", "done"): torch.zeros(4, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(4, 1, dtype=torch.bool),
        ... }, [4])
        >>> out = loss(data)
        >>> sorted(out.keys())  # doctest: +NORMALIZE_WHITESPACE
        ['eta', 'kl_term', 'loss_actor', 'loss_value', 'mellowmax_entropy', 'pred_value',
         'pred_value_max', 'psi_spread', 'target_value', 'target_value_max']
        >>> (out["loss_actor"] + out["loss_value"]).backward()
        >>> data["td_error"].shape
        torch.Size([4])

        Without TensorDicts, keyword arguments in, a tuple in ``out_keys`` order out:

        >>> loss_actor, loss_value, *_ = loss(
        ...     observation=torch.randn(n_obs), action=spec.rand(),
        ...     next_observation=torch.randn(n_obs), next_reward=torch.randn(1),
        ...     next_done=torch.zeros(1, dtype=torch.bool),
        ...     next_terminated=torch.zeros(1, dtype=torch.bool))
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys of the loss, renamed with :meth:`set_keys`.

        Attributes:
            state_action_value: the critic's output Psi(s, a). Defaults to
                ``"state_action_value"``.
            action: the actor's output and the critic's action input. Defaults to ``"action"``.
            priority: where the squared TD error is written. Defaults to ``"td_error"``.
            reward, done, terminated: the transition entries under ``"next"``.
            priority_weight: importance weights of a prioritized replay buffer.
            steps_to_next_obs: the steps ``n`` of an n-step transition, as TorchRL's
                multi-step transforms write it; optional (without it ``n = 1``), forwarded to
                the value estimator. Defaults to ``"steps_to_next_obs"``.
        """

        state_action_value: NestedKey = "state_action_value"
        action: NestedKey = "action"
        priority: NestedKey = "td_error"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        priority_weight: NestedKey = "priority_weight"
        steps_to_next_obs: NestedKey = "steps_to_next_obs"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = "mellowmax"
    SUPPORTED_VALUE_ESTIMATORS = ("mellowmax", "boltzmann")
    out_keys = [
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

    actor_network: TensorDictModule
    value_network: TensorDictModule
    actor_network_params: TensorDictParams
    value_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModule,
        value_network: TensorDictModule,
        *,
        action_spec: TensorSpec | None = None,
        eta: float | str = PAPER_ETA,
        eta_target_entropy: float = ETA_TARGET_ENTROPY,
        num_samples: int = 30,
        noise_std: float = 0.1,
        alpha: float = 1.0,
        kl_center: str = "action",
        operator: str = "mellowmax",
        mc_dtype: torch.dtype | None = None,
        delay_actor: bool = True,
        delay_value: bool = True,
        separate_losses: bool = False,
        loss_function: str = "l2",
        reduction: str = "mean",
        use_prioritized_weights: str | bool = "auto",
    ) -> None:
        # Validate the loss's own arguments before touching the networks; the target's
        # hyperparameters are validated by the estimator, which keeps them.
        check_operator(operator)
        check_choice(loss_function, "loss_function", LOSS_FUNCTIONS)
        check_choice(reduction, "reduction", _REDUCTIONS)
        check_choice(use_prioritized_weights, "use_prioritized_weights", (True, False, "auto"))
        check_flag(separate_losses, "separate_losses")
        low, high = action_bounds(action_spec, actor=actor_network)

        self._in_keys = None
        super().__init__()
        # The operator names the estimator class this loss builds by default (TorchRL's
        # default_value_estimator): "mellowmax" (MellowmaxEstimator) or "boltzmann".
        self.default_value_estimator = operator
        self.loss_function = loss_function
        self.reduction = reduction
        self.use_prioritized_weights = use_prioritized_weights
        self.delay_actor = delay_actor
        self.delay_value = delay_value
        self.separate_losses = separate_losses
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        # eta="auto": the tuner shared with the estimator, owned (and checkpointed) here. The
        # slot is registered now so that state_dict keeps its key order.
        self.register_module("eta_tuner", None)

        self.convert_to_functional(actor_network, "actor_network", create_target_params=delay_actor)
        # separate_losses, as DDPGLoss: the critic's copy of a parameter it shares with the
        # actor is detached, so only the actor's loss trains a shared trunk.
        shared = list(actor_network.parameters()) if separate_losses else None
        self.convert_to_functional(
            value_network,
            "value_network",
            create_target_params=delay_value,
            compare_against=shared,
        )
        self.actor_in_keys = list(actor_network.in_keys)
        self.value_exclusive_keys = set(self.value_network.in_keys) - (
            set(self.actor_in_keys) | set(self.actor_network.out_keys)
        )
        self.make_value_estimator(
            operator,
            eta=eta,
            eta_target_entropy=eta_target_entropy,
            num_samples=num_samples,
            noise_std=noise_std,
            alpha=alpha,
            kl_center=kl_center,
            mc_dtype=mc_dtype,
            device=self._default_device,
        )

    # -- value estimator ---------------------------------------------------------------------

    # The target's hyperparameters are the estimator's; the loss reads them from it.
    gamma = _EstimatorAttribute("gamma", "the discount factor (0.99 unless given)")
    eta = _EstimatorAttribute("eta", "the inverse temperature: a number or ``'auto'``")
    eta_target_entropy = _EstimatorAttribute("eta_target_entropy", "the target of eta='auto'")
    num_samples = _EstimatorAttribute("num_samples", "``m``, Monte Carlo samples per set")
    noise_std = _EstimatorAttribute("noise_std", "the target's sampling noise")
    alpha = _EstimatorAttribute("alpha", "the coefficient of the relative-entropy term")
    kl_center = _EstimatorAttribute(
        "kl_center", "``'action'`` or ``'policy'``: the current set's centre"
    )
    operator = _EstimatorAttribute("operator", "``'mellowmax'`` or ``'boltzmann'``")
    mc_dtype = _EstimatorAttribute("mc_dtype", "the dtype of the target's hidden matmuls")

    def make_value_estimator(self, value_type=None, **hyperparams) -> None:
        """Builds the critic-target estimator, which keeps the target's hyperparameters.

        TorchRL's plumbing does the work (:meth:`LossModule._prepare_value_estimator_kwargs`,
        then the registry's ``MellowmaxEstimator.for_loss``): a hyperparameter not given keeps
        its current value, so ``make_value_estimator(gamma=0.9)`` changes the discount only.

        Args:
            value_type: ``"mellowmax"`` or ``"boltzmann"`` (the estimators registered in
                TorchRL's value-estimator registry; the name is the operator), an estimator
                class or instance (used as TorchRL's :class:`LossModule` does: an instance with
                ``eta="auto"`` keeps its own tuner). Defaults to the current estimator's
                operator (at construction: ``operator``).
            **hyperparams: ``gamma`` and the estimator's keyword arguments (``eta``,
                ``eta_target_entropy``, ``num_samples``, ``noise_std``, ``alpha``,
                ``kl_center``, ``mc_dtype``, ``differentiable``).
        """
        if value_type is None:
            current = self._value_estimator
            value_type = getattr(current, "operator", None) or self.default_value_estimator
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is not None:  # otherwise an estimator class or instance, now in place
            dispatch_value_estimator(
                self, value_type, supported=self.SUPPORTED_VALUE_ESTIMATORS, **hp
            )
        # The loss checkpoints the tuner it shares with its estimator (none for a fixed eta).
        estimator = self._value_estimator
        tuner = getattr(estimator, "eta_tuner", None)
        owned_by_estimator = any(module is tuner for module in estimator.children())
        self.eta_tuner = None if owned_by_estimator else tuner
        self._forward_value_estimator_keys()

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        estimator = self._value_estimator
        if estimator is not None:
            keys = self.tensor_keys
            wanted = {
                "value": keys.state_action_value,
                "action": keys.action,
                "reward": keys.reward,
                "done": keys.done,
                "terminated": keys.terminated,
                "steps_to_next_obs": keys.steps_to_next_obs,
            }
            # Only the renamed ones: the estimator checks a new value key against the critic's
            # out_keys, and the loss's keys may be renamed one call at a time.
            current = estimator.tensor_keys
            changed = {
                name: key
                for name, key in wanted.items()
                if unravel_key(getattr(current, name, key)) != unravel_key(key)
                or not hasattr(current, name)
            }
            if changed:
                estimator.set_keys(**changed)
        self._set_in_keys()

    def _set_in_keys(self) -> None:
        keys = self.tensor_keys
        state_keys = {*self.actor_in_keys, *self.value_network.in_keys} - {unravel_key(keys.action)}
        in_keys = {
            unravel_key(("next", keys.reward)),
            unravel_key(("next", keys.done)),
            unravel_key(("next", keys.terminated)),
            unravel_key(keys.action),
            *self.actor_in_keys,
            *self.value_network.in_keys,
            *[unravel_key(("next", key)) for key in state_keys],
        }
        if self.use_prioritized_weights is True:
            in_keys.add(unravel_key(keys.priority_weight))
        self._in_keys = sorted(in_keys, key=str)

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    # -- losses ------------------------------------------------------------------------------

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Computes the CDPP losses on a batch of transitions.

        Writes the squared TD error under ``tensor_keys.priority`` in ``tensordict``.

        Returns:
            a TensorDict with ``loss_actor``, ``loss_value`` and the diagnostics
            ``pred_value``, ``target_value`` (reduced like the losses) and their maxima.
        """
        self._check_in_keys(tensordict)
        loss_value, metadata = self.loss_value(tensordict)
        loss_actor, _ = self.loss_actor(tensordict)
        return TensorDict({"loss_actor": loss_actor, "loss_value": loss_value, **metadata}, [])

    def _check_in_keys(self, tensordict: TensorDictBase) -> None:
        if torch.compiler.is_compiling():
            return
        present = set(tensordict.keys(True, True))
        for key in self.in_keys:
            if key == unravel_key(self.tensor_keys.priority_weight):
                continue
            if key not in present:
                raise KeyError(
                    f"CDPPLoss: the input has no entry {key!r}. Required entries: {self.in_keys}."
                )

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``-Psi(s, mu(s))`` with the critic's parameters detached (DDPG's policy gradient)."""
        td = tensordict.select(*self.actor_in_keys, *self.value_exclusive_keys, strict=False)
        td = td.detach()
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            td = self.actor_network(td)
        with self._cached_detached_value_params.to_module(
            self.value_network, preserve_module_state=False
        ):
            td = self.value_network(td)
        loss = -td.get(self.tensor_keys.state_action_value).squeeze(-1)
        weights = self._maybe_get_priority_weight(tensordict)
        return self._reduce_loss(loss, tensordict=tensordict, weights=weights), {}

    def loss_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``l(Psi(s, a), y)`` with the eq. 19 target ``y`` from the target networks."""
        td = tensordict.select(*self.value_network.in_keys, strict=False).detach()
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            td = self.value_network(td)
        pred = td.get(self.tensor_keys.state_action_value).squeeze(-1)
        estimator = self.value_estimator
        if hasattr(estimator, "target_and_diagnostics"):
            target, diagnostics = estimator.target_and_diagnostics(
                tensordict, target_params=self._cached_target_params
            )
        else:  # a user's own estimator: the target only
            target = estimator.value_estimate(tensordict, target_params=self._cached_target_params)
            diagnostics = {}
        target = target.squeeze(-1)
        loss = distance_loss(pred, target, loss_function=self.loss_function)

        td_error = (pred - target).pow(2).detach()
        if tensordict.device is not None:
            td_error = td_error.to(tensordict.device)
        tensordict.set(self.tensor_keys.priority, td_error, inplace=True)

        weights = self._maybe_get_priority_weight(tensordict)
        loss = self._reduce_loss(loss, tensordict=tensordict, weights=weights)
        pred, target = pred.detach(), target.detach()
        metadata = {
            "pred_value": self._reduce_loss(pred, reduction=self._diag_reduction),
            "target_value": self._reduce_loss(target, reduction=self._diag_reduction),
            "pred_value_max": pred.max(),
            "target_value_max": target.max(),
        }
        for name, value in diagnostics.items():
            metadata[name] = (
                value
                if value.ndim == 0
                else self._reduce_loss(value, reduction=self._diag_reduction)
            )
        return loss, metadata

    @property
    def _diag_reduction(self) -> str:
        # "sum" of values is meaningless as a diagnostic: report their mean instead.
        return "none" if self.reduction == "none" else "mean"

    @property
    @_cache_values
    def _cached_target_params(self) -> TensorDict:
        return TensorDict(
            {"actor": self.target_actor_network_params, "value": self.target_value_network_params},
            batch_size=[],
        )

    @property
    @_cache_values
    def _cached_detached_value_params(self):
        return self.value_network_params.detach()
