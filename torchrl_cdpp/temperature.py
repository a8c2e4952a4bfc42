"""Normalised entropies of CDPP's softmaxes, and reward-scale-invariant automatic temperatures.

Both of CDPP's temperatures multiply critic values: Mellowmax's ``eta`` (eq. 13 and 19) and the
sampling policy's ``beta`` (eq. 22) act on ``eta * Psi`` and ``beta * Psi``. What they do
therefore depends on the reward scale: the paper's ``eta = 0.05`` and ``beta = 1`` were tuned
where Psi is in the hundreds; with rewards of at most 1 per step (DM Control) the same values make
the Boltzmann sampling uniform and Mellowmax the plain mean.

The quantity that says whether a softmax over a candidate set does anything is its *normalised
entropy* ``H(softmax(t * Psi)) / log n``: 1 for a uniform distribution (Mellowmax = mean), 0 for
a one-hot one (Mellowmax = max). :class:`AutoTemperature` adapts a temperature online so that
this entropy tracks a target, and does so exactly invariantly to the reward scale.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from torchrl_cdpp._checks import AUTO, check_positive, check_target_entropy, check_unit_interval

__all__ = [
    "AUTO",
    "BETA_TARGET_ENTROPY",
    "ETA_TARGET_ENTROPY",
    "PAPER_BETA",
    "PAPER_ETA",
    "AutoTemperature",
    "normalized_entropy",
    "population_spread",
]

#: The paper's fixed temperatures (Table III and eq. 22), the core's defaults.
PAPER_ETA = 0.05
PAPER_BETA = 1.0

#: Default targets of the automatic temperatures (normalised entropies). The Mellowmax target is
#: kept close to 1: Mellowmax sits about ``eta * Var / 2`` above the mean, and the sampling target
#: lower, where the Boltzmann draw clearly prefers the better-scored candidates. How they were
#: chosen (a measured sweep) is in the project's docs (docs/MECHANISMS.md).
ETA_TARGET_ENTROPY = 0.9
BETA_TARGET_ENTROPY = 0.8


def normalized_entropy(logits: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Entropy of ``softmax(logits)`` along ``dim`` divided by ``log n``, in ``[0, 1]``.

    1 means the distribution is uniform, 0 that it is one-hot. Computed from log-probabilities
    (``log_softmax``), so it is finite for logits of any scale.

    Example:
        >>> normalized_entropy(torch.zeros(5))
        tensor(1.)
        >>> float(normalized_entropy(torch.tensor([0.0, 1e4, 0.0]))) < 1e-6
        True
    """
    n = logits.shape[dim]
    if n < 2:
        return torch.ones_like(logits.sum(dim))
    log_p = torch.log_softmax(logits, dim=dim)
    entropy = -(log_p.exp() * log_p).sum(dim)
    return (entropy / math.log(n)).clamp(0.0, 1.0)


def population_spread(psi: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Standard deviation of the values along ``dim`` (population: correction 0)."""
    return psi.std(dim=dim, correction=0)


class AutoTemperature(nn.Module):
    """An inverse temperature that adapts so that ``normalized_entropy(t * Psi)`` tracks a target.

    The temperature is ``t = exp(log_t) / spread``, where ``spread`` is an exponential moving
    average of the population standard deviation of Psi over the candidate sets and ``log_t`` a
    dimensionless log temperature. Multiplying Psi by ``c`` multiplies ``spread`` by ``c`` and
    leaves ``t * Psi``, the entropies and ``log_t``'s trajectory unchanged: the adaptation is
    exactly invariant to the reward scale (while the spread is above ``1e-8``, the floor that
    keeps the temperature of a flat critic finite). ``log_t = 0`` (the start) is already the right order
    of magnitude (a softmax at temperature ``1 / spread`` has a normalised entropy of about 0.87
    for 51 Gaussian-spread candidates), so a plain step reaches the target in hundreds of updates
    from any scale, where an Adam step on ``log t`` would need tens of thousands.

    After each batch, :meth:`step` moves ``log_t`` by ``lr * (H - target)`` (a higher entropy
    than wanted raises the inverse temperature), clamped to ``[log(1 / max_ratio), log(max_ratio)]``, so
    that a flat critic (H = 1 whatever ``t``) cannot wind it up without bound. All state lives in
    0-dim buffers updated in place, with no host synchronisation: the adaptation works under
    :func:`torch.compile` and is saved in ``state_dict``.

    Args:
        target_entropy: the normalised entropy to track, in ``(0, 1)``.
        name: the parameter's name in error messages (e.g. ``"eta_target_entropy"``).

    Keyword Args:
        lr: the step size on ``log_t`` per batch. Default 0.05.
        spread_decay: weight of the newest batch in the spread's moving average. Default 0.01.
        max_ratio: ``exp(log_t)`` stays within ``[1 / max_ratio, max_ratio]``. Default 100.

    Example:
        >>> import torch
        >>> _ = torch.manual_seed(0)
        >>> tuner = AutoTemperature(0.5)
        >>> psi = torch.randn(64, 31)
        >>> for _ in range(300):
        ...     _ = tuner.step(psi)
        >>> round(float(normalized_entropy(tuner.temperature(psi) * psi).mean()), 2)
        0.5
        >>> t_large = AutoTemperature(0.5)
        >>> for _ in range(300):
        ...     _ = t_large.step(100 * psi)
        >>> bool(torch.isclose(t_large.temperature() * 100, tuner.temperature()))
        True
    """

    def __init__(
        self,
        target_entropy: float,
        name: str = "target_entropy",
        *,
        lr: float = 0.05,
        spread_decay: float = 0.01,
        max_ratio: float = 100.0,
    ) -> None:
        super().__init__()
        self.target_entropy = check_target_entropy(target_entropy, name)
        self.lr = check_positive(lr, "lr")
        self.spread_decay = check_unit_interval(spread_decay, "spread_decay")
        if check_positive(max_ratio, "max_ratio") <= 1:
            raise ValueError(f"max_ratio must be a finite number > 1, got {max_ratio!r}.")
        # The floor only matters for a flat critic (a spread below it), where it keeps the
        # temperature finite; above it the adaptation is exactly scale invariant.
        self.min_spread = 1e-8
        self.log_bound = math.log(max_ratio)
        self.register_buffer("log_t", torch.zeros(()))
        self.register_buffer("spread", torch.zeros(()))
        self.register_buffer("num_steps", torch.zeros((), dtype=torch.long))

    def extra_repr(self) -> str:
        return f"target_entropy={self.target_entropy}, lr={self.lr}"

    def _spread(self, psi: torch.Tensor | None) -> torch.Tensor:
        # Before the first step the moving average is empty: the current set's spread stands in.
        if psi is None:
            return self.spread
        current = population_spread(psi.detach()).mean().to(self.spread.dtype)
        return torch.where(self.num_steps > 0, self.spread, current)

    def temperature(self, psi: torch.Tensor | None = None) -> torch.Tensor:
        """The current inverse temperature ``exp(log_t) / spread`` (a 0-dim tensor).

        Args:
            psi: the values the temperature will multiply, ``[*B, n]``; only used before the
                first :meth:`step`, when their spread stands in for the moving average.
        """
        return self.log_t.exp() / self._spread(psi).clamp_min(self.min_spread)

    @torch.no_grad()
    def step(self, psi: torch.Tensor) -> torch.Tensor:
        """Adapts to a batch of candidate values ``psi`` (``[*B, n]``).

        Returns:
            the batch's mean normalised entropy at which ``log_t`` was stepped (after the
            spread's update, before ``log_t``'s).
        """
        psi = psi.detach()
        current = population_spread(psi).mean().to(self.spread.dtype)
        decayed = torch.lerp(self.spread, current, self.spread_decay)
        self.spread.copy_(torch.where(self.num_steps > 0, decayed, current))
        entropy = normalized_entropy(self.temperature() * psi).mean()
        log_t = self.log_t + self.lr * (entropy.to(self.log_t.dtype) - self.target_entropy)
        self.log_t.copy_(log_t.clamp(-self.log_bound, self.log_bound))
        self.num_steps.add_(1)
        return entropy
