"""The paper's diagnostics as logged metrics (benchmarks.md section 4).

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
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

__all__ = ["discounted_returns", "overestimation", "policy_shift"]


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


def overestimation(agent, rollouts: list[TensorDictBase], gamma: float) -> float:
    """Mean Psi(s, mu(s)) - G(s) over the valid states of the evaluation episodes."""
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
        predicted = agent.predict_value(rollout[:valid]).double()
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
