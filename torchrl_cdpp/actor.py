"""The Boltzmann sampling exploration policy of Algorithm 2 (eq. 22).

At every training step the agent builds the Monte Carlo set ``A_MC(s, mu^-(s))`` of
``m + 1`` actions around the (target) actor's action, scores each candidate with the (target)
critic and executes one drawn with probabilities::

    p_j = softmax_j(beta * Psi^-(s, a_j))                                   (eq. 22, beta = 1)

At evaluation (``ExplorationType.DETERMINISTIC``) it executes the actor's action ``mu(s)``.

Every exploring call also writes, per row, the normalised entropy of that distribution
(``sampling_entropy``: 1 is uniform, i.e. plain Gaussian noise around the actor; 0 is greedy), so
that it travels with the collected data from any collector.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import TensorSpec
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_cdpp._checks import (
    AUTO,
    check_count,
    check_non_negative,
    check_target_entropy,
    check_temperature,
)
from torchrl_cdpp.sampling import (
    action_bounds,
    critic_on_candidates,
    monte_carlo_actions,
    resolve_action_spec,
    with_params,
)
from torchrl_cdpp.temperature import (
    BETA_TARGET_ENTROPY,
    PAPER_BETA,
    AutoTemperature,
    normalized_entropy,
)

__all__ = ["BoltzmannSamplingActor", "BoltzmannSamplingModule", "boltzmann_sample"]


def _explores() -> bool:
    # Like TorchRL's exploration modules: explore under RANDOM and outside any context.
    mode = exploration_type()
    return mode is None or mode == ExplorationType.RANDOM


def boltzmann_sample(
    candidates: torch.Tensor, psi: torch.Tensor, beta: float | torch.Tensor
) -> torch.Tensor:
    """Draws one candidate per row with probabilities ``softmax(beta * psi)`` (eq. 22).

    Args:
        candidates: shape ``[*B, n, action_dim]``.
        psi: the candidates' scores, shape ``[*B, n]``.
        beta: inverse temperature (>= 0; a float or a 0-dim tensor).

    Returns:
        the drawn actions, shape ``[*B, action_dim]``.

    Example:
        >>> import torch
        >>> cands = torch.tensor([[[0.0], [1.0]]])
        >>> boltzmann_sample(cands, torch.tensor([[0.0, 1e4]]), beta=1.0)
        tensor([[1.]])
    """
    # Gumbel-max: argmax(beta * Psi + Gumbel noise) is a draw from softmax(beta * Psi), stable
    # for any scale of Psi, batched over any shape and free of host syncs.
    gumbel = -torch.empty_like(psi).exponential_().log()
    index = (psi * beta + gumbel).argmax(-1)
    index = index[..., None, None].expand(*index.shape, 1, candidates.shape[-1])
    return candidates.gather(-2, index).squeeze(-2)


class _WithParams(TensorDictModuleBase):
    """Runs ``module`` with other parameters (by reference) while exploring.

    Outside exploration (``ExplorationType.DETERMINISTIC``, i.e. evaluation) the module runs with
    its own parameters: CDPP explores with the target actor mu^- but is evaluated with mu.
    """

    def __init__(self, module: TensorDictModuleBase, params: TensorDictBase) -> None:
        super().__init__()
        self.in_keys = list(module.in_keys)
        self.out_keys = list(module.out_keys)
        self.module = module
        self.params = params

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not _explores():
            return self.module(tensordict)
        return self.explore(tensordict)

    def explore(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The module with the exploration parameters, whatever the exploration type."""
        with with_params(self.module, self.params):
            return self.module(tensordict)


class BoltzmannSamplingModule(TensorDictModuleBase):
    """Replaces the actor's action by a Boltzmann draw from its Monte Carlo set (eq. 22).

    The second element of :class:`BoltzmannSamplingActor`, in the place TorchRL's
    :class:`~torchrl.modules.AdditiveGaussianModule` takes in a DDPG policy.

    Args:
        critic: the critic Psi (reads the state entries and ``action_key``).

    Keyword Args:
        action_spec: bounded action spec (or a Composite holding ``action_key``).
        num_samples: ``m``, noisy candidates per state (the set has ``m + 1``). Paper: 50.
        noise_std: standard deviation of the candidates' noise (the paper's xi). Paper: 0.1.
        beta: inverse temperature of the sampling softmax: a number >= 0 (1 in eq. 22; 0
            samples uniformly from the candidates, large values pick the best-scored one), or
            ``"auto"``: adapted by :meth:`adapt` (called in the update, on replay states) so
            that the normalised entropy of eq. 22's distribution tracks
            ``beta_target_entropy`` (:class:`~torchrl_cdpp.temperature.AutoTemperature`, reward
            scale invariant; its state is in ``state_dict`` under ``beta_tuner``).
        beta_target_entropy: the target of ``beta="auto"``, in ``(0, 1)``.
        action_key: the action entry. Defaults to ``"action"``.
        value_key: the critic's output entry. Defaults to ``"state_action_value"``.
        critic_params: parameters to run the critic with (e.g. the loss's target critic);
            ``None`` uses the critic's own.
        noise_std_end, annealing_num_steps: optional linear annealing of ``noise_std`` to
            ``noise_std_end`` over ``annealing_num_steps`` frames counted by :meth:`step`. The
            schedule's state (the current standard deviation and the frames counted) is in
            0-dim buffers updated in place: a compiled or CUDA-graph policy sees every step,
            and ``state_dict`` saves it (as ``current_noise_std`` and ``annealed_frames``).
        entropy_key: where each exploring call writes the normalised entropy of every row's
            sampling distribution (``[*B, 1]``). Defaults to ``"sampling_entropy"``. The mean of
            the last call is also kept in the 0-dim buffer :attr:`sampling_entropy`.
    """

    def __init__(
        self,
        critic: TensorDictModuleBase,
        *,
        action_spec: TensorSpec,
        num_samples: int = 50,
        noise_std: float = 0.1,
        beta: float | str = PAPER_BETA,
        beta_target_entropy: float = BETA_TARGET_ENTROPY,
        action_key: NestedKey = "action",
        value_key: NestedKey = "state_action_value",
        critic_params: TensorDictBase | None = None,
        noise_std_end: float | None = None,
        annealing_num_steps: int = 1,
        entropy_key: NestedKey = "sampling_entropy",
    ) -> None:
        self.num_samples = check_count(num_samples)
        self.noise_std_init = check_non_negative(noise_std, "noise_std")
        self.noise_std_end = (
            self.noise_std_init
            if noise_std_end is None
            else check_non_negative(noise_std_end, "noise_std_end")
        )
        self.annealing_num_steps = check_count(annealing_num_steps, "annealing_num_steps")
        self.beta = check_temperature(beta, "beta", allow_zero=True)
        check_target_entropy(beta_target_entropy, "beta_target_entropy")
        tuner = (
            AutoTemperature(beta_target_entropy, "beta_target_entropy") if beta == AUTO else None
        )
        low, high = action_bounds(action_spec, action_key)
        super().__init__()
        self.action_key = unravel_key(action_key)
        self.value_key = unravel_key(value_key)
        self.critic = critic
        self.critic_params = critic_params
        self.state_keys = [k for k in critic.in_keys if unravel_key(k) != self.action_key]
        self.entropy_key = unravel_key(entropy_key)
        self.in_keys = [*self.state_keys, self.action_key]
        self.out_keys = [self.action_key, self.entropy_key]
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.beta_tuner = tuner
        # 1 until the first exploring call: nothing has been sampled yet.
        self.register_buffer("sampling_entropy", torch.ones(()))
        # The annealing schedule's state, in the critic's dtype (that of the candidates): the
        # noise is scaled by the value a Python float would be rounded to.
        dtype = next((p.dtype for p in critic.parameters()), torch.get_default_dtype())
        self.register_buffer(
            "current_noise_std",
            torch.tensor(self.noise_std_init, dtype=dtype, device=low.device),
        )
        self.register_buffer(
            "annealed_frames", torch.zeros((), dtype=torch.long, device=low.device)
        )

    @property
    def noise_std(self) -> float:
        """The schedule's standard deviation now, as a Python float (one host read).

        Exploring calls use its copy in the buffer ``current_noise_std`` (in the critic's
        dtype), which :meth:`step` keeps equal to this value rounded to that dtype.
        """
        progress = min(self.annealed_frames.item() / self.annealing_num_steps, 1.0)
        return self.noise_std_init + progress * (self.noise_std_end - self.noise_std_init)

    @noise_std.setter
    def noise_std(self, value: float) -> None:
        # A constant standard deviation from now on: the schedule's start and end both become
        # ``value`` (so a later step() keeps it), written into the buffer in place.
        value = check_non_negative(value, "noise_std")
        self.noise_std_init = self.noise_std_end = value
        with torch.no_grad():
            self.current_noise_std.fill_(value)

    @torch.no_grad()
    def step(self, frames: int = 1) -> None:
        """Advances the ``noise_std`` schedule by ``frames`` (a no-op without annealing).

        ``noise_std`` moves linearly from ``noise_std`` (the constructor's) to
        ``noise_std_end`` over ``annealing_num_steps`` frames, then stays there. In place and
        without host synchronisation.
        """
        self.annealed_frames.add_(frames)
        # In float64, the arithmetic of Python floats, then rounded to the buffer's dtype.
        progress = (self.annealed_frames.double() / self.annealing_num_steps).clamp(max=1.0)
        span = self.noise_std_end - self.noise_std_init
        self.current_noise_std.copy_(self.noise_std_init + progress * span)

    def current_beta(self, psi: torch.Tensor | None = None) -> torch.Tensor | float:
        """The inverse temperature in use (a 0-dim tensor with ``beta="auto"``)."""
        return self.beta if self.beta_tuner is None else self.beta_tuner.temperature(psi)

    def _scored_candidates(self, tensordict: TensorDictBase):
        centre = tensordict.get(self.action_key)
        candidates = monte_carlo_actions(
            centre, self.num_samples, self.current_noise_std, self.low, self.high
        )
        states = {key: tensordict.get(key) for key in self.state_keys}
        with with_params(self.critic, self.critic_params):
            psi = critic_on_candidates(
                self.critic,
                states,
                candidates,
                action_key=self.action_key,
                value_key=self.value_key,
            )
        return candidates, psi

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not _explores():
            return tensordict
        candidates, psi = self._scored_candidates(tensordict)
        beta = self.current_beta(psi)
        entropy = normalized_entropy(psi * beta)
        self.sampling_entropy.copy_(entropy.mean())
        tensordict.set(self.action_key, boltzmann_sample(candidates, psi, beta))
        tensordict.set(self.entropy_key, entropy.unsqueeze(-1))
        return tensordict

    @torch.no_grad()
    def adapt(self, tensordict: TensorDictBase) -> torch.Tensor:
        """One step of ``beta="auto"`` on states whose centre actions are in ``tensordict``.

        Returns the mean normalised sampling entropy of those states at the current ``beta``
        (also for a fixed ``beta``, which is left unchanged).
        """
        _, psi = self._scored_candidates(tensordict)
        if self.beta_tuner is None:
            return normalized_entropy(psi * self.beta).mean()
        return self.beta_tuner.step(psi)


class BoltzmannSamplingActor(TensorDictSequential):
    """Exploration policy of CDPP: ``TensorDictSequential(actor, BoltzmannSamplingModule)``.

    Shaped like TorchRL's ``TensorDictSequential(actor, AdditiveGaussianModule(...))``: element
    0 computes the actor's action, element 1 (``policy[1]``) replaces it by a Boltzmann draw
    from the Monte Carlo set under ``ExplorationType.RANDOM`` (the collector's default) and
    leaves it under ``DETERMINISTIC`` (evaluation). ``policy[1].step(n)`` advances the optional
    noise schedule. No autograd graph is built.

    With ``actor_params`` (e.g. :meth:`from_loss` with ``use_target=True``, the paper's
    Algorithm 2) exploration is driven by those parameters while evaluation
    (``DETERMINISTIC``) returns the actor's own action mu(s), as in the paper.

    Args:
        actor: the deterministic actor mu.
        critic: the critic Psi.

    Keyword Args:
        action_spec: bounded action spec (or a Composite holding ``action_key``).
        num_samples, noise_std, beta, beta_target_entropy, action_key, value_key,
            noise_std_end, annealing_num_steps, entropy_key: see
            :class:`BoltzmannSamplingModule`. Paper: m = 50, noise 0.1, beta = 1.
        actor_params, critic_params: parameters to run the networks with (by reference, so
            in-place updates such as :class:`~torchrl.objectives.SoftUpdate` are seen);
            ``None`` uses the networks' own. :meth:`from_loss` fills them from a loss.

    Without ``action_spec``, the bounds are found on the actor as :class:`~torchrl_cdpp.CDPPLoss`
    finds them: its ``spec``, else the ``TanhModule`` writing ``action_key`` (see
    :func:`~torchrl_cdpp.sampling.resolve_action_spec`).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl.modules import MLP, Actor, ValueOperator
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> actor = Actor(MLP(in_features=3, out_features=2, num_cells=[16]), spec=spec)
        >>> critic = ValueOperator(MLP(in_features=5, out_features=1, num_cells=[16]), in_keys=["observation", "action"])
        >>> policy = BoltzmannSamplingActor(actor, critic, action_spec=spec)
        >>> td = TensorDict({"observation": torch.randn(5, 3)}, [5])
        >>> policy(td)["action"].shape
        torch.Size([5, 2])
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     deterministic = policy(td.clone())["action"]
        >>> torch.equal(deterministic, actor(td.clone())["action"])
        True
    """

    def __init__(
        self,
        actor: TensorDictModuleBase,
        critic: TensorDictModuleBase,
        *,
        action_spec: TensorSpec | None = None,
        num_samples: int = 50,
        noise_std: float = 0.1,
        beta: float | str = PAPER_BETA,
        beta_target_entropy: float = BETA_TARGET_ENTROPY,
        action_key: NestedKey = "action",
        value_key: NestedKey = "state_action_value",
        actor_params: TensorDictBase | None = None,
        critic_params: TensorDictBase | None = None,
        noise_std_end: float | None = None,
        annealing_num_steps: int = 1,
        entropy_key: NestedKey = "sampling_entropy",
    ) -> None:
        sampler = BoltzmannSamplingModule(
            critic,
            action_spec=resolve_action_spec(actor, action_spec, action_key),
            num_samples=num_samples,
            noise_std=noise_std,
            beta=beta,
            beta_target_entropy=beta_target_entropy,
            action_key=action_key,
            value_key=value_key,
            critic_params=critic_params,
            noise_std_end=noise_std_end,
            annealing_num_steps=annealing_num_steps,
            entropy_key=entropy_key,
        )
        if actor_params is not None:
            actor = _WithParams(actor, actor_params)
        super().__init__(actor, sampler)

    @classmethod
    def from_loss(cls, loss, *, use_target: bool = True, **kwargs) -> BoltzmannSamplingActor:
        """Builds the policy from a :class:`~torchrl_cdpp.CDPPLoss` (its networks and bounds).

        Args:
            loss: the loss whose actor and critic drive the exploration.
            use_target: ``True`` (the paper, Algorithm 2): the *target* actor and critic, read
                by reference so every target update is seen; ``False``: the online networks.
            **kwargs: forwarded to the constructor (``num_samples``, ``noise_std``, ``beta``, ...);
                ``action_spec`` defaults to the loss's bounds.
        """
        from torchrl.data import Bounded

        if "action_spec" not in kwargs:
            low, high = loss.action_low, loss.action_high
            kwargs["action_spec"] = Bounded(low, high, low.shape, device=low.device)
        kwargs.setdefault("action_key", loss.tensor_keys.action)
        kwargs.setdefault("value_key", loss.tensor_keys.state_action_value)
        if use_target:
            kwargs.setdefault("actor_params", loss.target_actor_network_params)
            kwargs.setdefault("critic_params", loss.target_value_network_params)
        # Otherwise the networks' own parameters are the loss's online parameters.
        return cls(loss.actor_network, loss.value_network, **kwargs)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase, **kwargs) -> TensorDictBase:
        return super().forward(tensordict, **kwargs)

    @torch.no_grad()
    def adapt_temperature(self, tensordict: TensorDictBase, num_states: int = 16) -> torch.Tensor:
        """Adapts ``beta="auto"`` on replay states, as exploration would score them.

        Call it in the update with the replayed batch: the first ``num_states`` rows (a replay
        sample is already random) get their Monte Carlo sets around the exploring actor's
        action, scored by the exploring critic, and one
        :class:`~torchrl_cdpp.temperature.AutoTemperature` step is taken on them. Adapting here,
        not in the collector, keeps ``beta`` on the learner and the same for every collector
        kind; the new value reaches workers with the policy's weights.

        Returns:
            the mean normalised sampling entropy of those states before the step (for a fixed
            ``beta``, nothing is adapted and this is only a diagnostic).
        """
        actor, sampler = self[0], self[-1]
        td = tensordict[:num_states].select(*actor.in_keys, *sampler.state_keys).clone(False)
        td = actor.explore(td) if isinstance(actor, _WithParams) else actor(td)
        return sampler.adapt(td)

    @property
    def sampling_entropy(self) -> torch.Tensor:
        """The mean normalised sampling entropy of the last exploring call (0-dim buffer)."""
        return self[-1].sampling_entropy
