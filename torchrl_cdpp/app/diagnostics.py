"""The paper's diagnostics as logged metrics, and the check that CDPP's mechanisms act.

* ``diag/overestimation`` (Fig. 11): on the states of the deterministic evaluation episodes,
  mean of the critic's prediction Psi(s, mu(s)) minus the Monte Carlo discounted return that the
  policy actually obtained from s. Positive values are overestimation. Only states whose
  return is known to within 1% of the discounted horizon count: ``gamma^(T - t) < 0.01`` or an
  episode that terminated (a truncated tail would otherwise look like overestimation). If an
  episode is too short for that (e.g. 200-step Pendulum with gamma = 0.99), its first half is
  used and the gap is biased by the missing tail gamma^(T - t) V(s_T): upwards where rewards
  are positive, downwards where they are negative (Pendulum's are <= 0).
* ``diag/policy_shift`` (Fig. 10): mean L2 distance between the deterministic actions mu(s) of
  two consecutive evaluations on a fixed set of replay states (drawn at the first evaluation).
* :class:`InertMechanismWarning`: CDPP's two mechanisms (the Mellowmax target and the
  Boltzmann sampling) do nothing when their normalised entropies are close to 1, which is what
  the paper's fixed temperatures give at small reward scales; the trainer warns once when the
  first updates look like that (docs/MECHANISMS.md).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

__all__ = ["InertMechanismWarning", "discounted_returns", "overestimation", "policy_shift"]


def discounted_returns(rewards: torch.Tensor, gamma: float) -> torch.Tensor:
    """``G_t = sum_k gamma^k r_{t+k}`` along one episode (1-D ``rewards``).

    Example:
        >>> discounted_returns(torch.tensor([1.0, 1.0, 1.0]), 0.5)
        tensor([1.7500, 1.5000, 1.0000])
    """
    out = torch.empty_like(rewards)
    running = rewards.new_zeros(())
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = rewards[t] + gamma * running
        out[t] = running
    return out


def overestimation(
    agent, rollouts: list[TensorDictBase], gamma: float, value_scale: float = 1.0
) -> float:
    """Mean Psi(s, mu(s)) / value_scale - G(s) over the valid states of the evaluation episodes.

    ``value_scale`` is ``env.reward_scale``: the critic learnt scaled rewards, the returns are
    in the task's units.
    """
    horizon = math.ceil(math.log(0.01) / math.log(gamma)) if gamma < 1 else None
    gaps = []
    for rollout in rollouts:
        rewards = rollout["next", "reward"].reshape(-1).double()
        steps = rewards.shape[0]
        returns = discounted_returns(rewards, gamma)
        terminated = bool(rollout["next", "terminated"].reshape(-1)[-1])
        if terminated or horizon is None:
            valid = steps
        elif steps > horizon:
            valid = steps - horizon
        else:
            valid = max(steps // 2, 1)
        predicted = agent.predict_value(rollout[:valid]).double() / value_scale
        gaps.append(predicted - returns[:valid])
    return float(torch.cat(gaps).mean())


@torch.no_grad()
def policy_shift(
    actor, probe: TensorDictBase, previous: torch.Tensor | None
) -> tuple[float, torch.Tensor]:
    """``(mean ||mu(s) - mu_prev(s)||, mu(s))`` on the probe states (NaN the first time)."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        actions = actor(probe.select("observation").clone())["action"]
    if previous is None:
        return math.nan, actions
    return float((actions - previous).norm(dim=-1).mean()), actions


class InertMechanismWarning:
    """Warns once if CDPP's mechanisms were inert over the first ``window`` updates.

    Both normalised entropies (``train/mellowmax_entropy`` and ``train/sampling_entropy``)
    above ``threshold`` on average mean that Mellowmax is the mean and the sampling is uniform:
    CDPP is then DDPG with CDPP's learning rates and tau. Fed each logging step's means (tensors:
    nothing is read on the host before the window closes).

    Example:
        >>> import torch
        >>> check = InertMechanismWarning(window=2)
        >>> check.observe(1, torch.tensor(0.999), torch.tensor(0.998))
        >>> print(check.observe(1, torch.tensor(0.999), torch.tensor(0.997)))  # doctest: +ELLIPSIS
        warning: CDPP's mechanisms are inert at this reward scale...
    """

    def __init__(self, window: int = 1000, threshold: float = 0.99) -> None:
        self.window, self.threshold = window, threshold
        self.updates = 0
        self.sums = None
        self.done = False

    def observe(self, updates: int, mellowmax_entropy, sampling_entropy) -> str | None:
        """Adds ``updates`` updates whose mean entropies are given; the warning once it is due."""
        if self.done or updates <= 0 or mellowmax_entropy is None or sampling_entropy is None:
            return None
        mellowmax_entropy = torch.as_tensor(mellowmax_entropy)
        sampling_entropy = torch.as_tensor(sampling_entropy, device=mellowmax_entropy.device)
        values = torch.stack([mellowmax_entropy, sampling_entropy]).detach().double() * updates
        self.sums = values if self.sums is None else self.sums + values
        self.updates += updates
        return self.finish() if self.updates >= self.window else None

    def finish(self) -> str | None:
        """Closes the window early (a run shorter than it); returns the warning if it is due."""
        if self.done or self.sums is None:
            return None
        self.done = True
        mellowmax, sampling = (self.sums / self.updates).cpu().tolist()  # the one host read
        if min(mellowmax, sampling) <= self.threshold:
            return None
        return (
            f"warning: CDPP's mechanisms are inert at this reward scale: over the first "
            f"{self.updates} updates the normalised Mellowmax entropy was {mellowmax:.4f} and the "
            f"sampling entropy {sampling:.4f} (1 means no effect; both are above "
            f"{self.threshold}). Mellowmax is then the mean and the Boltzmann sampling uniform, so "
            "this run is DDPG with CDPP's learning rates and tau. Remedies: algo.eta=auto "
            "algo.beta=auto (temperatures that adapt to the reward scale), env.reward_scale=C "
            "(rescales the rewards the loss sees, for every algorithm), or larger algo.eta and "
            "algo.beta. See docs/MECHANISMS.md#two-remedies."
        )
