"""Soft-maximum operators over a finite set of action preferences.

CDPP replaces the hard ``max`` of Q-learning by a soft maximum of the critic Psi over a
Monte Carlo set of actions. Two operators are used in the paper:

* Mellowmax (eq. 13), the one CDPP uses::

      M_eta(X) = (logsumexp(eta * X) - log n) / eta

* the Boltzmann softmax operator (the CDPP-B ablation)::

      B_eta(X) = sum_i softmax(eta * X)_i * X_i

Both are computed through ``logsumexp`` / ``softmax``, never through ``exp`` then ``log``: Psi is
routinely in the hundreds, and ``exp(eta * Psi)`` overflows float32 for eta close to 1.
"""

from __future__ import annotations

import torch

from torchrl_cdpp._checks import check_positive

__all__ = ["OPERATORS", "boltzmann_softmax", "check_operator", "mellowmax"]


def _eta(eta: float | torch.Tensor) -> float | torch.Tensor:
    # A tensor eta (an adaptive temperature, see torchrl_cdpp.temperature) is used as it is:
    # validating it would read it on the host, a sync per call and a graph break under compile.
    return eta if isinstance(eta, torch.Tensor) else check_positive(eta, "eta")


def mellowmax(x: torch.Tensor, eta: float | torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Mellowmax ``M_eta`` of the values of ``x`` along ``dim`` (paper eq. 13).

    ``M_eta`` lies between the mean (``eta -> 0``) and the max (``eta -> inf``) of the values,
    and commutes with shifts: ``M_eta(X + c) = M_eta(X) + c``.

    Args:
        x: the values (for CDPP, Psi at the m+1 Monte Carlo actions).
        eta: inverse temperature, > 0 (a float, validated, or a 0-dim tensor, used as is).
        dim: the dimension that holds the set. It is reduced.

    Example:
        >>> import torch
        >>> x = torch.tensor([1.0, 2.0, 3.0])
        >>> mellowmax(x, eta=1e-6)  # ~ mean
        tensor(2.0000)
        >>> mellowmax(x, eta=1e3)  # ~ max (minus log(n) / eta)
        tensor(2.9989)
        >>> mellowmax(torch.full((4,), 7.0), eta=0.05)  # n equal values: that value, exactly
        tensor(7.)
        >>> mellowmax(torch.tensor([500.0, 1000.0]), eta=1.0)  # no overflow
        tensor(999.30...)
    """
    eta = _eta(eta)
    # logsumexp(eta X) - log n = c + log(mean(exp(eta (X - c)))), written with expm1/log1p so that
    # it neither overflows (X - c <= 0 with c = max X) nor cancels catastrophically for small
    # eta (where logsumexp(eta X) - log n would subtract two nearly equal numbers), and so that n
    # equal values give exactly that value.
    c = x.detach().amax(dim=dim, keepdim=True)
    soft = torch.log1p(torch.expm1((x - c) * eta).mean(dim=dim)) / eta
    return c.squeeze(dim) + soft


def boltzmann_softmax(x: torch.Tensor, eta: float | torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Boltzmann softmax operator ``B_eta(X) = sum_i softmax(eta X)_i X_i`` along ``dim``.

    The operator of the CDPP-B ablation. Like Mellowmax it lies between the mean and the max of
    the values, but it is not a non-expansion.

    Args:
        x: the values.
        eta: inverse temperature, > 0 (a float, validated, or a 0-dim tensor, used as is).
        dim: the dimension that holds the set. It is reduced.

    Example:
        >>> import torch
        >>> boltzmann_softmax(torch.tensor([1.0, 2.0, 3.0]), eta=1e3)
        tensor(3.)
        >>> boltzmann_softmax(torch.tensor([500.0, 1000.0]), eta=1.0)
        tensor(1000.)
    """
    eta = _eta(eta)
    return (torch.softmax(x * eta, dim=dim) * x).sum(dim)


#: The soft-maximum operators by the names the losses and configs use.
OPERATORS = {"mellowmax": mellowmax, "boltzmann": boltzmann_softmax}


def check_operator(operator: str) -> str:
    """Validates the name of a soft-maximum operator: a key of :data:`OPERATORS`.

    Example:
        >>> check_operator("softmax")
        Traceback (most recent call last):
        ...
        ValueError: operator must be one of ['boltzmann', 'mellowmax'], got 'softmax'.
    """
    if operator not in OPERATORS:
        raise ValueError(f"operator must be one of {sorted(OPERATORS)}, got {operator!r}.")
    return operator
