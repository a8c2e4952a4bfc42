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
* ``diag/action_grad_norm`` and ``diag/local_curvature``: the action landscape that the actor
  follows, on the same fixed replay states, the same for every algorithm (the control's critic
  included), so that arms compare on one quantity whatever their losses log
  (:func:`action_landscape`): the mean norm of ``dPsi/da`` at ``mu(s)`` (online critic), and
  ``Psi(s, mu(s))`` minus its mean over fixed perturbations ``mu(s) + e``, ``e ~ N(0, 0.1^2 I)``
  (clamped to the action bounds; positive where mu(s) sits on a local peak of Psi).

:class:`Probe` logs them (the ``diag/`` rows of an evaluation) and keeps the fixed states. What is
one algorithm's own (the check that CDPP's mechanisms act) is in its module,
:mod:`torchrl_cdpp.app.algorithms`, behind :meth:`~torchrl_cdpp.app.algorithms.Algorithm.update_check`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = [
    "LANDSCAPE_NOISE_STD",
    "LANDSCAPE_NUM_DRAWS",
    "PROBE_STATES",
    "Probe",
    "action_landscape",
    "discounted_returns",
    "landscape_noise",
    "overestimation",
    "policy_shift",
]

#: The landscape probe's perturbations of mu(s): their standard deviation (the paper's sampling
#: noise, so that the curvature is measured at the scale CDPP's Monte Carlo sets smooth over) and
#: how many fixed draws per probe state.
LANDSCAPE_NOISE_STD = 0.1
LANDSCAPE_NUM_DRAWS = 16
#: The fixed replay states the policy's shift and the landscape are measured on.
PROBE_STATES = 256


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
        with torch.no_grad():
            predicted = agent.critic_value(rollout[:valid]).double() / value_scale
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


def landscape_noise(
    num_states: int, action_dim: int, seed: int, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """The probe's fixed perturbations ``e``, ``[LANDSCAPE_NUM_DRAWS, num_states, action_dim]``.

    Drawn from a generator of their own, seeded by the run's seed, so that the probe leaves the
    training's random streams untouched and a resumed run draws the same ones.

    Example:
        >>> landscape_noise(4, 2, seed=0).shape
        torch.Size([16, 4, 2])
        >>> bool((landscape_noise(4, 2, seed=0) == landscape_noise(4, 2, seed=0)).all())
        True
    """
    generator = torch.Generator().manual_seed(seed)
    draws = torch.randn(LANDSCAPE_NUM_DRAWS, num_states, action_dim, generator=generator)
    return (draws * LANDSCAPE_NOISE_STD).to(device)


def action_landscape(
    value: Callable[[TensorDictBase], torch.Tensor],
    probe: TensorDictBase,
    actions: torch.Tensor,
    noise: torch.Tensor,
    low: torch.Tensor,
    high: torch.Tensor,
    value_scale: float = 1.0,
) -> tuple[float, float]:
    """``(action_grad_norm, local_curvature)`` of a critic on the probe states.

    ``value`` maps a TensorDict of ``observation`` and ``action`` to Psi, one value per row: the
    app passes the agent's online critic (``Agent.critic_value``; the first of several
    Q-networks). ``action_grad_norm`` is the mean over the states of ``||dPsi/da||`` at
    ``a = mu(s)`` (``actions``); ``local_curvature`` the mean of
    ``Psi(s, mu(s)) - mean_e Psi(s, clamp(mu(s) + e))`` over the fixed draws ``noise``
    (``[K, N, action_dim]``). Both are divided by ``value_scale`` (``env.reward_scale``), so that
    they are in the task's units like ``train/pred_value``. The gradient is taken with
    :func:`torch.autograd.grad` on the action alone: no parameter's ``.grad`` is touched.
    """
    obs = probe.get("observation")
    action = actions.detach().clone().requires_grad_(True)
    batch = obs.shape[:-1]
    with torch.enable_grad():
        psi = value(TensorDict({"observation": obs, "action": action}, batch))
        (grad,) = torch.autograd.grad(psi.sum(), action)
    with torch.no_grad():
        draws = noise.shape[0]
        perturbed = (action.detach().unsqueeze(0) + noise).clamp(low, high)
        states = obs.unsqueeze(0).expand(draws, *obs.shape)
        noisy = value(TensorDict({"observation": states, "action": perturbed}, [draws, *batch]))
        curvature = psi.detach() - noisy.mean(0)
    return float(grad.norm(dim=-1).mean()) / value_scale, float(curvature.mean()) / value_scale


class Probe:
    """The ``diag/`` log of a run's evaluations once learning has started.

    Overestimation on each evaluation's episodes; on :data:`PROBE_STATES` fixed replay states,
    drawn at the first call, the policy's shift since the previous call and the action landscape
    of the online critic (every algorithm logs them). Its state is the fixed states, the actions
    of the previous call and the landscape's fixed perturbations.

    Args:
        gamma: the discount of the returns the critic's values compare with.
        value_scale: ``env.reward_scale``: the critic learnt scaled rewards.
        seed: the run's seed, which seeds the perturbations (a generator of their own).
        low, high: the action bounds, on the learner's device.
    """

    def __init__(self, gamma: float, value_scale: float, seed: int, low, high) -> None:
        self.gamma, self.value_scale, self.seed = gamma, value_scale, seed
        self.low, self.high = low, high
        self.states: TensorDictBase | None = None
        self.actions: torch.Tensor | None = None
        self.noise: torch.Tensor | None = None

    def __call__(self, agent, rollouts: list[TensorDictBase], buffer) -> dict[str, float]:
        """The ``diag/`` log of one evaluation, whose episodes are ``rollouts``."""
        log = {"diag/overestimation": overestimation(agent, rollouts, self.gamma, self.value_scale)}
        if self.states is None:
            # Indexing, not sample(): the buffer's own batch size is the training one.
            index = torch.randint(len(buffer), (PROBE_STATES,))
            self.states = buffer[index].select("observation").clone()
        shift, self.actions = policy_shift(agent.eval_policy, self.states, self.actions)
        if not math.isnan(shift):
            log["diag/policy_shift"] = shift
        if self.noise is None:
            num_states, action_dim = self.actions.shape
            self.noise = landscape_noise(num_states, action_dim, self.seed, agent.device)
        grad_norm, curvature = action_landscape(
            agent.critic_value,
            self.states,
            self.actions,
            self.noise,
            self.low,
            self.high,
            value_scale=self.value_scale,
        )
        log["diag/action_grad_norm"] = grad_norm
        log["diag/local_curvature"] = curvature
        return log
