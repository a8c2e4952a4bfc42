"""n-step transitions: TorchRL's ``MultiStep``, with each window's termination carried along.

TorchRL's :class:`~torchrl.data.postprocs.MultiStep` turns each step ``t`` of a batch of
trajectories (time last) into an n-step transition: the reward becomes
``r_t + gamma r_{t+1} + ... + gamma^(k-1) r_{t+k-1}``, every ``("next", ...)`` entry moves to step
``t + k - 1`` and ``steps_to_next_obs = k``, with ``k = n`` or fewer where the episode (or the
batch) ends first. A loss that reads ``steps_to_next_obs`` then discounts the bootstrap by
``gamma^k``: TorchRL's TD(0) estimator (``DDPGLoss``, ``TD3Loss``, ``SACLoss``) and CDPP's
(:class:`~torchrl_cdpp.MellowmaxEstimator`).

One entry does not move: the done flags stay step ``t``'s. A window that reaches a termination
(``t < T <= t + k - 1``) therefore keeps ``terminated = False`` while its next state is the
terminal one, and its target bootstraps from the critic's value of a terminal state.
:class:`NStepReturns` carries ``terminated`` to the window's end, so that those transitions stop
the bootstrap as the terminal step itself does; everything else is ``MultiStep``'s output.
"""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data.postprocs import MultiStep

from torchrl_cdpp._checks import check_count, check_unit_interval

__all__ = ["NStepReturns"]

# Where the step-wise termination rides through MultiStep, which moves it as any "next" entry.
_CARRIED = "_terminated_at_window_end"


class NStepReturns(MultiStep):
    """TorchRL's ``MultiStep`` whose transitions are terminated where their window is.

    Use it where ``MultiStep`` goes: as a collector's ``postproc`` (TorchRL's
    :class:`~torchrl.collectors.Collector` and its multi-process kinds apply it to each batch,
    time last), or on a ``[*B, T]`` batch of trajectories before it is stored. Windows do not
    reach across batches: the last ``n - 1`` steps of each row get the steps the batch holds.

    Args:
        gamma: the discount of the summed rewards, in ``(0, 1]``; the loss's ``gamma``.
        n_steps: the window ``n`` (1: one-step transitions, with ``steps_to_next_obs = 1``).

    Keyword Args:
        terminated_key: the termination flag under ``"next"``. Defaults to ``"terminated"``.

    The output is ``MultiStep``'s (``steps_to_next_obs``, the discounted reward sum under
    ``("next", "reward")``, ``("next", "original_reward")``, ``gamma``, ``nonterminal``),
    with ``("next", terminated_key)`` taken at the window's last step. ``done`` and
    ``truncated`` stay step ``t``'s, as in ``MultiStep``: episode ends found by ``done`` (to log
    returns) are where they were, and a window ending at a truncation still bootstraps.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> ended = torch.tensor([False, False, False, True]).unsqueeze(-1)  # terminates at t=3
        >>> data = TensorDict({
        ...     "observation": torch.arange(4.0).unsqueeze(-1),
        ...     ("next", "observation"): torch.arange(1.0, 5.0).unsqueeze(-1),
        ...     ("next", "reward"): torch.ones(4, 1),
        ...     ("next", "done"): ended, ("next", "terminated"): ended.clone(),
        ... }, [4])
        >>> out = NStepReturns(gamma=0.5, n_steps=2)(data)
        >>> out["steps_to_next_obs"].tolist(), out["next", "reward"].squeeze(-1).tolist()
        ([2, 2, 2, 1], [1.5, 1.5, 1.5, 1.0])
        >>> # t=2's window ends at the termination (with MultiStep alone, only t=3 is terminated)
        >>> out["next", "terminated"].squeeze(-1).tolist()
        [False, False, True, True]
    """

    def __init__(
        self, gamma: float, n_steps: int, *, terminated_key: NestedKey = "terminated"
    ) -> None:
        super().__init__(check_unit_interval(gamma, "gamma"), check_count(n_steps, "n_steps"))
        self.terminated_key = unravel_key(("next", terminated_key))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The n-step transitions of ``tensordict`` (a new TensorDict; the input is unchanged)."""
        key = self.terminated_key
        if key not in tensordict.keys(True, True):
            raise KeyError(
                f"NStepReturns: the batch has no {key!r} entry (terminated_key): the window's "
                f"termination is read from it. Entries: {sorted(map(str, tensordict.keys(True, True)))}"
            )
        carried = ("next", _CARRIED)
        data = tensordict.clone(False)  # the caller's batch keeps its entries
        data.set(carried, data.get(key))
        out = super().forward(data)
        out.set(key, out.get(carried))
        del out[carried]
        return out

    def extra_repr(self) -> str:
        return f"gamma={self.gamma}, n_steps={self.n_steps}"
