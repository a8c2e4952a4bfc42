"""The Monte Carlo soft value and the CDPP critic target as a TorchRL value estimator.

For a transition ``(s, a, r, s', terminated)`` the CDPP critic target is eq. 19 of the paper,
with the soft maximum ``M_eta`` taken over the Monte Carlo action set of Algorithm 1::

    y = r + gamma * (1 - terminated) * M_eta[Psi^-(s', A_MC(s', mu^-(s')))]
          + alpha * (Psi^-(s, a) - M_eta[Psi^-(s, A_MC(s, a))])

The next-state set is centred on the target actor's action, the current-state set on the
replayed action (``kl_center="action"``, the paper's), and the target critic Psi^- is used
throughout. ``kl_center="policy"`` (an extension, off by default) centres the current-state set on
the target actor's action ``mu^-(s)`` instead, so that the relative-entropy term becomes an
advantage of ``a`` against the policy's soft value at ``s``, as in DPP and advantage learning. (Algorithm 3 in the paper swaps
``s_j`` and ``s_{j+1}`` in this line; that is a typo, eq. 16 and eq. 19 are followed here.)
Truncation is not termination: only ``terminated`` stops the bootstrap.

With n-step returns (TorchRL's :class:`~torchrl.data.postprocs.MultiStep` or
:class:`~torchrl.envs.transforms.MultiStepTransform`, which sum the window's rewards into ``r``
and write ``steps_to_next_obs``), the next state's soft value is discounted by ``gamma ** n``, as
TorchRL's TD(0) estimator does; the relative-entropy term stays on the sampled state ``s``::

    y = r_{t:t+n} + gamma^n * (1 - terminated) * M_eta[Psi^-(s_{t+n}, A_MC(s_{t+n}, mu^-(s_{t+n})))]
          + alpha * (Psi^-(s, a) - M_eta[Psi^-(s, A_MC(s, a))])
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import TensorSpec
from torchrl.objectives.utils import register_value_estimator
from torchrl.objectives.value import ValueEstimatorBase

from torchrl_cdpp._checks import (
    AUTO,
    check_choice,
    check_count,
    check_mc_dtype,
    check_non_negative,
    check_target_entropy,
    check_temperature,
    check_unit_interval,
)
from torchrl_cdpp.operators import OPERATORS
from torchrl_cdpp.sampling import (
    action_bounds,
    critic_on_candidates,
    monte_carlo_actions,
    takes_mlp_fast_path,
    with_params,
)
from torchrl_cdpp.temperature import (
    ETA_TARGET_ENTROPY,
    PAPER_ETA,
    AutoTemperature,
    normalized_entropy,
    population_spread,
)

__all__ = ["KL_CENTERS", "BoltzmannEstimator", "MellowmaxEstimator"]

#: Where the current-state Monte Carlo set of eq. 19 is centred (``kl_center``): ``"action"``,
#: the replayed action ``a`` (the paper's Algorithm 3, ``CalMm(s_j, a_j)``), or ``"policy"``,
#: the target actor's action ``mu^-(s)`` (an extension).
KL_CENTERS = ("action", "policy")

_DEFAULTS = {"gamma": 0.99}


@register_value_estimator("mellowmax", default_kwargs=_DEFAULTS)
class MellowmaxEstimator(ValueEstimatorBase):
    """Monte Carlo Mellowmax soft value and the TD(0) critic target of eq. 19.

    ``value_estimate`` returns the target ``y`` above; ``forward`` also writes the advantage
    ``y - Psi(s, a)`` of the online critic, like TorchRL's other estimators.

    The critic is evaluated once on a batch of ``2 x B x (m + 1)`` state-action rows that holds
    both Monte Carlo sets (``s`` and ``s'``), so the whole target costs one critic call and one
    actor call.

    The soft maximum ``M_eta`` is Mellowmax (eq. 13); :class:`BoltzmannEstimator` is the same
    target with the Boltzmann softmax operator. The class is the operator (its :attr:`operator`,
    also its name in TorchRL's value-estimator registry), so there is no ``operator`` argument.
    The estimator is the one home of the target's hyperparameters (:meth:`hyperparameters`);
    :class:`~torchrl_cdpp.CDPPLoss` reads them from it.

    Keyword Args:
        gamma: discount factor, in ``(0, 1]``.
        actor_network: the deterministic actor mu (centres the next-state set on mu^-(s')).
        value_network: the critic Psi, reading the state entries and ``action`` and writing
            ``state_action_value``.
        action_spec: bounded action spec (or a Composite holding it); alternatively give
            ``low`` and ``high``.
        low, high: the action bounds, if no spec is given.
        eta: inverse temperature of the KL regularisation: a number > 0 (paper: 0.05),
            ``"auto"`` (adapted so that the normalised entropy of ``softmax(eta * Psi^-)`` over
            the next-state set tracks ``eta_target_entropy``, see
            :class:`~torchrl_cdpp.temperature.AutoTemperature`), or an
            :class:`~torchrl_cdpp.temperature.AutoTemperature` to share (a loss passes its own).
        eta_target_entropy: the target of ``eta="auto"``, in ``(0, 1)``.
        num_samples: ``m``, Monte Carlo samples per set (the set has ``m + 1`` actions). Paper: 30.
        noise_std: standard deviation of the sampling noise. Paper: 0.1.
        alpha: coefficient of the relative-entropy term ``Psi(s,a) - M(s)``; 0 removes it.
        kl_center: where the current-state set ``A_MC(s, c)`` of the relative-entropy term is
            centred: ``"action"`` (default, the paper's Algorithm 3: ``c = a``, the replayed
            action) or ``"policy"`` (an extension: ``c = mu^-(s)``, the target actor's action).
            With ``"policy"`` the term ``Psi^-(s, a) - M_eta[Psi^-(s, A_MC(s, mu^-(s)))]`` is an
            advantage of ``a`` against the policy's soft value at ``s``, DPP's own reading; as
            ``noise_std -> 0`` it is ``alpha * (Psi^-(s, a) - Psi^-(s, mu^-(s)))``, advantage
            learning's term. Risk: with ``alpha = 1`` the target then has no fixed point
            (``y - Psi^-(s, a)`` does not depend on ``Psi^-(s, a)``), so action gaps grow by one
            advantage per effective target iteration, as in DPP; ``alpha < 1`` bounds them at
            ``1 / (1 - alpha)`` advantages. The target actor then runs once on the stacked
            ``[s; s']`` states, and ``Psi^-(s, a)`` takes its own critic call on ``B`` rows.
        differentiable: if ``False`` (default) the target is computed under ``torch.no_grad``.
        mc_dtype: ``None`` (default: the critic's dtype) or ``torch.float32``,
            ``torch.bfloat16`` or ``torch.float16``: the dtype of the hidden-to-hidden matmuls
            of the critic on the Monte Carlo sets (an MLP critic; see
            :func:`~torchrl_cdpp.sampling.critic_on_candidates`). The deviation of each
            candidate from its set's centre is computed in ``mc_dtype``, the centre row, the
            first and output layers, Mellowmax, the target and the diagnostics stay in the
            critic's dtype. A reduced ``mc_dtype`` needs ``differentiable=False``; a critic
            other than TorchRL's ``MLP`` runs in its own dtype (with a warning).

    Target parameters are passed to :meth:`value_estimate` as a TensorDict with optional
    entries ``"actor"`` and ``"value"`` (parameters of the actor and the critic); missing
    entries mean the networks' own parameters.

    A batch with ``steps_to_next_obs`` (n-step returns from TorchRL's multi-step transforms)
    gets ``gamma ** n`` on the next state's soft value, as TorchRL's TD(0) estimator; the
    relative-entropy term is the sampled state's either way. The key is
    ``tensor_keys.steps_to_next_obs`` (``set_keys`` renames it).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import MLP, Actor, ValueOperator
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> actor = Actor(MLP(in_features=3, out_features=2, num_cells=[16]), spec=spec)
        >>> critic = ValueOperator(MLP(in_features=5, out_features=1, num_cells=[16]), in_keys=["observation", "action"])
        >>> estimator = MellowmaxEstimator(
        ...     gamma=0.99, actor_network=actor, value_network=critic, action_spec=spec
        ... )
        >>> data = TensorDict({
        ...     "observation": torch.randn(8, 3), "action": spec.rand((8,)),
        ...     ("next", "observation"): torch.randn(8, 3), ("next", "reward"): torch.randn(8, 1),
        ...     ("next", "done"): torch.zeros(8, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(8, 1, dtype=torch.bool),
        ... }, [8])
        >>> estimator.value_estimate(data).shape
        torch.Size([8, 1])
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys of the estimator.

        Attributes:
            advantage: where :meth:`forward` writes ``y - Psi(s, a)``.
            value_target: where :meth:`forward` writes the target ``y``.
            value: the critic's output Psi(s, a). Defaults to ``"state_action_value"``.
            action: the critic's action input and the actor's output. Defaults to ``"action"``.
            reward, done, terminated: the transition entries, read under ``"next"``.
            steps_to_next_obs: the steps ``n`` from ``s`` to the ``("next", ...)`` state, as
                TorchRL's multi-step transforms write it (optional: without it ``n = 1``).
                Defaults to ``"steps_to_next_obs"``.
        """

        advantage: NestedKey = "advantage"
        value_target: NestedKey = "value_target"
        value: NestedKey = "state_action_value"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        steps_to_next_obs: NestedKey = "steps_to_next_obs"

    default_keys = _AcceptedKeys

    #: The soft maximum of eq. 19, a key of :data:`~torchrl_cdpp.operators.OPERATORS`; also
    #: the name the class is registered under in TorchRL's value-estimator registry. The class
    #: decides it: :class:`BoltzmannEstimator` is the Boltzmann one.
    operator = "mellowmax"

    def __init__(
        self,
        *,
        gamma: float,
        actor_network: TensorDictModuleBase,
        value_network: TensorDictModuleBase,
        action_spec: TensorSpec | None = None,
        low: torch.Tensor | None = None,
        high: torch.Tensor | None = None,
        eta: float | str | AutoTemperature = PAPER_ETA,
        eta_target_entropy: float = ETA_TARGET_ENTROPY,
        num_samples: int = 30,
        noise_std: float = 0.1,
        alpha: float = 1.0,
        kl_center: str = "action",
        differentiable: bool = False,
        mc_dtype: torch.dtype | None = None,
        device: torch.device | None = None,
        **kwargs,
    ) -> None:
        if "operator" in kwargs:
            raise TypeError(
                f"{type(self).__name__} takes no operator (got operator={kwargs['operator']!r}): "
                "the estimator's class is its operator, MellowmaxEstimator for Mellowmax and "
                "BoltzmannEstimator for the Boltzmann softmax (CDPPLoss(operator=...) picks one)."
            )
        gamma = check_unit_interval(gamma, "gamma")
        shared_tuner = eta if isinstance(eta, AutoTemperature) else None
        eta = AUTO if shared_tuner is not None else check_temperature(eta, "eta")
        eta_target_entropy = check_target_entropy(eta_target_entropy, "eta_target_entropy")
        own_tuner = None
        if eta == AUTO and shared_tuner is None:
            own_tuner = AutoTemperature(eta_target_entropy, "eta_target_entropy")
        num_samples = check_count(num_samples)
        noise_std = check_non_negative(noise_std, "noise_std")
        alpha = check_non_negative(alpha, "alpha")
        kl_center = check_choice(kl_center, "kl_center", KL_CENTERS)
        mc_dtype = check_mc_dtype(mc_dtype)
        _check_reduced_precision(mc_dtype, value_network, differentiable)
        if low is None or high is None:
            low, high = action_bounds(action_spec)
        super().__init__(
            value_network=value_network, differentiable=differentiable, device=device, **kwargs
        )
        # The target's hyperparameters: this estimator is their one home (a CDPPLoss reads them
        # from here, and make_value_estimator carries them over to the next estimator).
        self.gamma = gamma
        self.eta = eta
        self.eta_target_entropy = (
            shared_tuner.target_entropy if shared_tuner is not None else eta_target_entropy
        )
        self.num_samples = num_samples
        self.noise_std = noise_std
        self.alpha = alpha
        self.kl_center = kl_center
        self.mc_dtype = mc_dtype
        # Stored outside the module tree: the loss owns (and checkpoints) the networks.
        self.__dict__["actor_network"] = actor_network
        # A shared tuner belongs to (and is checkpointed by) the loss; an own one is a submodule.
        if own_tuner is not None:
            self.eta_tuner = own_tuner
        else:
            self.__dict__["eta_tuner"] = shared_tuner
        # Non-persistent buffers: they follow .to(device) but stay out of the loss's state_dict.
        self.register_buffer("low", torch.as_tensor(low, device=device), persistent=False)
        self.register_buffer("high", torch.as_tensor(high, device=device), persistent=False)

    def hyperparameters(self) -> dict:
        """The target's hyperparameters, as keyword arguments of the constructor.

        With ``eta="auto"`` this says ``"auto"`` and the tuner's target entropy; the tuner
        itself (its state) is not a hyperparameter.

        Example:
            >>> import torch
            >>> from torchrl.data import Bounded
            >>> from torchrl.modules import MLP, Actor, ValueOperator
            >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
            >>> actor = Actor(MLP(in_features=3, out_features=2, num_cells=[16]), spec=spec)
            >>> critic = ValueOperator(MLP(in_features=5, out_features=1, num_cells=[16]), in_keys=["observation", "action"])
            >>> est = MellowmaxEstimator(gamma=0.9, actor_network=actor, value_network=critic, action_spec=spec, eta="auto")
            >>> est.hyperparameters()  # doctest: +NORMALIZE_WHITESPACE
            {'gamma': 0.9, 'eta': 'auto', 'eta_target_entropy': 0.9, 'num_samples': 30,
             'noise_std': 0.1, 'alpha': 1.0, 'kl_center': 'action', 'mc_dtype': None,
             'differentiable': False}
        """
        return {
            "gamma": self.gamma,
            "eta": self.eta,
            "eta_target_entropy": self.eta_target_entropy,
            "num_samples": self.num_samples,
            "noise_std": self.noise_std,
            "alpha": self.alpha,
            "kl_center": self.kl_center,
            "mc_dtype": self.mc_dtype,
            "differentiable": self.differentiable,
        }

    @classmethod
    def for_loss(cls, loss_module, **hyperparams) -> MellowmaxEstimator:
        """Builds the estimator of a :class:`~torchrl_cdpp.CDPPLoss` (TorchRL's registry hook).

        ``loss.make_value_estimator(...)`` reaches this through TorchRL's
        :func:`~torchrl.objectives.utils.build_value_estimator`. The networks and the action
        bounds are the loss's. A hyperparameter not given keeps the value of the loss's current
        estimator (if it has one), so ``make_value_estimator(gamma=0.9)`` changes ``gamma``
        only, and ``make_value_estimator("boltzmann")`` changes the operator only.

        With ``eta="auto"`` the estimator shares the loss's tuner (``loss.eta_tuner``, in the
        loss's ``state_dict``): the same one while the target entropy is unchanged, a new one
        otherwise.
        """
        current = getattr(loss_module, "_value_estimator", None)
        if isinstance(current, MellowmaxEstimator):
            for name, value in current.hyperparameters().items():
                hyperparams.setdefault(name, value)
        hyperparams.setdefault("actor_network", loss_module.actor_network)
        hyperparams.setdefault("value_network", loss_module.value_network)
        hyperparams.setdefault("low", loss_module.action_low)
        hyperparams.setdefault("high", loss_module.action_high)
        eta = hyperparams.get("eta", PAPER_ETA)
        if isinstance(eta, str) and eta == AUTO:
            target = check_target_entropy(
                hyperparams.get("eta_target_entropy", ETA_TARGET_ENTROPY), "eta_target_entropy"
            )
            tuner = getattr(loss_module, "eta_tuner", None)
            if tuner is None or tuner.target_entropy != target:
                tuner = AutoTemperature(target, "eta_target_entropy")
            hyperparams["eta"] = tuner
        return cls(**hyperparams)

    @property
    def in_keys(self):
        keys = self.tensor_keys
        actor_keys = list(self.actor_network.in_keys)
        critic_keys = list(self.value_network.in_keys)
        state_keys = [k for k in critic_keys if unravel_key(k) != unravel_key(keys.action)]
        return [
            *critic_keys,
            *[unravel_key(("next", k)) for k in {*actor_keys, *state_keys}],
            unravel_key(("next", keys.reward)),
            unravel_key(("next", keys.done)),
            unravel_key(("next", keys.terminated)),
        ]

    def _state_keys(self) -> list[NestedKey]:
        action = unravel_key(self.tensor_keys.action)
        return [k for k in self.value_network.in_keys if unravel_key(k) != action]

    def value_estimate(
        self,
        tensordict: TensorDictBase,
        target_params: TensorDictBase | None = None,
        next_value: torch.Tensor | None = None,
        *,
        noise: torch.Tensor | None = None,
        **kwargs,
    ) -> torch.Tensor:
        """Computes the critic target ``y`` of eq. 19, shape ``[*B, 1]``.

        Args:
            tensordict: the transitions (state entries, ``action`` and the ``"next"`` entries).
            target_params: parameters for the target networks: a TensorDict with optional
                entries ``"actor"`` and ``"value"``.
            next_value: not supported (the soft value is computed from the Monte Carlo set).
            noise: optional standard-normal draws of shape ``[2, *B, m, action_dim]``
                (index 0: current-state set, 1: next-state set).
        """
        if next_value is not None:
            raise ValueError(
                "next_value is not supported by MellowmaxEstimator: the soft value of s' is "
                "computed from the Monte Carlo action set."
            )
        return self.target_and_diagnostics(tensordict, target_params, noise=noise)[0]

    def target_and_diagnostics(
        self,
        tensordict: TensorDictBase,
        target_params: TensorDictBase | None = None,
        *,
        noise: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The target ``y`` of eq. 19 (``[*B, 1]``) and what says whether CDPP's target acts.

        With ``eta="auto"`` and the estimator in training mode, this also adapts ``eta`` (one
        :meth:`~torchrl_cdpp.temperature.AutoTemperature.step` on the next-state sets).

        Returns:
            ``(y, diagnostics)``; the diagnostics are detached, one value per transition
            (``[*B]``) except ``eta`` (0-dim):

            * ``kl_term``: ``Psi^-(s, a) - M_eta[Psi^-(s, A_MC(s, c))]``, the relative-entropy
              term before ``alpha`` (``c = a``, or ``mu^-(s)`` with ``kl_center="policy"``);
              logged whatever ``alpha`` is, so with ``alpha = 0`` it measures the term that
              was switched off;
            * ``mellowmax_entropy``: the entropy of ``softmax(eta * Psi^-)`` over the next-state
              set divided by ``log(m + 1)``: 1 when the soft maximum is the mean, 0 when it is
              the max;
            * ``psi_spread``: the population standard deviation of Psi^- over that set;
            * ``eta``: the inverse temperature used.
        """
        with torch.set_grad_enabled(self.differentiable and torch.is_grad_enabled()):
            return self._target(tensordict, target_params, noise)

    def _target(self, tensordict, target_params, noise):
        keys = self.tensor_keys
        actor, critic = self.actor_network, self.value_network
        actor_params = value_params = None
        if target_params is not None:
            actor_params = target_params.get("actor", None)
            value_params = target_params.get("value", None)
        next_td = tensordict.get("next")
        state_keys = self._state_keys()

        states = {key: torch.stack([tensordict.get(key), next_td.get(key)]) for key in state_keys}
        if self.kl_center == "action":
            # Centre of the next-state set: the target actor's action mu^-(s').
            centre_next = _call(actor, actor_params, next_td.select(*actor.in_keys))
            centres = torch.stack([tensordict.get(keys.action), centre_next.get(keys.action)])
        else:
            # Both sets centred on the target actor: one actor call on the stacked [s; s'].
            actor_in = torch.stack(
                [tensordict.select(*actor.in_keys), next_td.select(*actor.in_keys)]
            )
            centres = _call(actor, actor_params, actor_in).get(keys.action)
        # One Monte Carlo set per row: [2, *B, m + 1, action_dim].
        candidates = monte_carlo_actions(
            centres, self.num_samples, self.noise_std, self.low, self.high, noise=noise
        )
        with with_params(critic, value_params):
            psi = critic_on_candidates(
                critic,
                states,
                candidates,
                action_key=keys.action,
                value_key=keys.value,
                mc_dtype=self.mc_dtype,
            )
            if self.kl_center == "policy":
                # Psi^-(s, a) is no candidate of the policy-centred set: its own B rows.
                replayed = tensordict.get(keys.action).unsqueeze(-2)
                psi_sa = critic_on_candidates(
                    critic,
                    {key: states[key][0] for key in state_keys},
                    replayed,
                    action_key=keys.action,
                    value_key=keys.value,
                )[..., 0]
        tuner = self.eta_tuner
        psi_next = psi[1].detach()
        eta = self.eta if tuner is None else tuner.temperature(psi_next)
        soft = OPERATORS[self.operator](psi, eta, dim=-1)
        soft_s, soft_next = soft[0], soft[1]
        if self.kl_center == "action":
            # Candidate 0 of the current-state set is the replayed action: Psi^-(s, a) for free.
            psi_sa = psi[0, ..., 0]

        reward = tensordict.get(("next", keys.reward))
        terminated = tensordict.get(("next", keys.terminated))
        not_terminated = (~terminated).to(reward.dtype)
        kl_term = psi_sa - soft_s
        target = (
            reward
            + self._discount(tensordict, reward) * not_terminated * soft_next.unsqueeze(-1)
            + self.alpha * kl_term.unsqueeze(-1)
        )
        diagnostics = {
            "kl_term": kl_term.detach(),
            "mellowmax_entropy": normalized_entropy(psi_next * eta),
            "psi_spread": population_spread(psi_next),
            "eta": torch.as_tensor(eta, dtype=psi.dtype, device=psi.device).detach(),
        }
        if tuner is not None and self.training:
            tuner.step(psi_next)
        return target, diagnostics

    def _discount(self, tensordict: TensorDictBase, reward: torch.Tensor) -> float | torch.Tensor:
        """``gamma ** n`` per transition with ``steps_to_next_obs``, else ``gamma`` itself.

        Without the entry the discount is the Python float, so a one-step batch gets the
        target it always had, bit for bit. With it, the power is taken in the reward's dtype
        (a float64 batch keeps float64's ``gamma``), shaped like the reward.
        """
        key = self.tensor_keys.steps_to_next_obs
        steps = tensordict.get(key, None)
        if steps is None:
            return self.gamma
        if steps.shape not in (reward.shape, reward.shape[:-1]):
            raise ValueError(
                f"{type(self).__name__}: the entry {key!r} (steps_to_next_obs) has shape "
                f"{tuple(steps.shape)}; it must have the batch shape {tuple(reward.shape[:-1])} "
                f"or the reward's shape {tuple(reward.shape)}."
            )
        gamma = torch.as_tensor(self.gamma, dtype=reward.dtype, device=reward.device)
        return gamma ** steps.reshape(reward.shape).to(reward.dtype)

    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        params: TensorDictBase | None = None,
        target_params: TensorDictBase | None = None,
    ) -> TensorDictBase:
        """Writes ``value_target`` (eq. 19) and ``advantage`` (``y - Psi(s, a)``) in place.

        ``params`` are the online critic's parameters (a TensorDict of the critic's own
        parameter structure), ``target_params`` as in :meth:`value_estimate`.
        """
        keys = self.tensor_keys
        target = self.value_estimate(tensordict, target_params=target_params)
        td = tensordict.select(*self.value_network.in_keys, strict=False)
        with with_params(self.value_network, params):
            psi = self.value_network(td).get(keys.value)
        tensordict.set(keys.value_target, target)
        tensordict.set(keys.advantage, target - psi.detach())
        return tensordict


@register_value_estimator("boltzmann", default_kwargs=_DEFAULTS)
class BoltzmannEstimator(MellowmaxEstimator):
    """:class:`MellowmaxEstimator` with the Boltzmann softmax operator (the CDPP-B ablation).

    Example:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import MLP, Actor, ValueOperator
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> actor = Actor(MLP(in_features=3, out_features=2, num_cells=[16]), spec=spec)
        >>> critic = ValueOperator(MLP(in_features=5, out_features=1, num_cells=[16]), in_keys=["observation", "action"])
        >>> BoltzmannEstimator(gamma=0.99, actor_network=actor, value_network=critic, action_spec=spec).operator
        'boltzmann'
    """

    operator = "boltzmann"


def _check_reduced_precision(mc_dtype, critic, differentiable: bool) -> None:
    """Errors and warnings of a reduced ``mc_dtype``, at construction rather than per call."""
    if mc_dtype is None:
        return
    own = next((p.dtype for p in critic.parameters()), None)
    if own is None or own == mc_dtype:
        return
    if differentiable:
        raise ValueError(
            f"mc_dtype={mc_dtype} needs differentiable=False: the reduced-precision critic on "
            "the Monte Carlo sets runs under torch.no_grad() only."
        )
    if not takes_mlp_fast_path(critic):
        warnings.warn(
            f"mc_dtype={mc_dtype} applies to TorchRL MLP critics in a plain TensorDictModule "
            f"(ValueOperator); this critic ({type(critic).__name__}) runs the Monte Carlo sets "
            f"in its own dtype ({own}).",
            UserWarning,
            stacklevel=3,
        )


def _call(module, params, td: TensorDictBase) -> TensorDictBase:
    with with_params(module, params):
        return module(td)
