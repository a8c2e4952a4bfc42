"""What a run will cost, estimated from its config and its task's sizes, before anything is built.

:func:`estimate` adds up the memory of the replay buffer, of the networks with their gradients,
Adam state and target copies, and of what one update of the algorithm needs beyond them, and
the floating-point operations (FLOP) of one gradient update and of one exploration step. The
networks are the run's own, built on PyTorch's ``meta`` device (shapes, no memory) and counted;
what the algorithm adds is its :meth:`~torchrl_cdpp.app.algorithms.Algorithm.cost`.
:func:`check_budget` refuses a run whose memory exceeds what the machine has available, or whose
update or step costs more than :data:`MAX_UPDATE_FLOP` / :data:`MAX_STEP_FLOP`, naming the keys
that drive the estimate. The figures are estimates of the dominant terms (matrix products,
float32 storage), not measurements.

Example:
    >>> from torchrl_cdpp.app.algorithms import CDPPConfig
    >>> from torchrl_cdpp.app.config import Config, OptimConfig
    >>> cost = estimate(Config(algo=CDPPConfig()), n_obs=17, n_act=6)  # HalfCheetah's sizes
    >>> round(cost.buffer_bytes / 1e9, 2), f"{cost.update_flop:.1e}"
    (0.22, '6.7e+08')
    >>> huge = Config(algo=CDPPConfig(num_samples=4096), optim=OptimConfig(batch_size=4096))
    >>> check_budget(huge, n_obs=17, n_act=6, available_bytes=10**12)
    Traceback (most recent call last):
    ...
    torchrl_cdpp.app.settings.ConfigError: algo.num_samples=4096 is invalid: one update would cost about 4.9e+12 FLOP (driven by ...
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, NoReturn

import torch
from torchrl.data import Bounded

from torchrl_cdpp.app.algorithms import get_algorithm
from torchrl_cdpp.app.algorithms.base import FLOAT_BYTES, FORWARD_FLOP, Algorithm, Cost
from torchrl_cdpp.app.config import NetworkConfig, OptimConfig
from torchrl_cdpp.app.envs import task_sizes
from torchrl_cdpp.app.settings import fail

__all__ = [
    "MAX_STEP_FLOP",
    "MAX_UPDATE_FLOP",
    "Estimate",
    "available_memory",
    "check_budget",
    "check_task_and_budget",
    "estimate",
    "network_parameters",
]

#: The most one gradient update may cost: 1e11 FLOP is about a second on one CPU thread, so a
#: run of a million updates already takes weeks there (and about an hour on a large GPU).
MAX_UPDATE_FLOP = 1e11

#: The most one exploration step (the policy's candidates, per environment) may cost: 1e10 FLOP
#: is about 0.1 s on one CPU thread, days for a million frames.
MAX_STEP_FLOP = 1e10

# Per trained parameter: the value, its gradient and Adam's two moments.
_TRAINED_PARAMETER_BYTES = 4 * FLOAT_BYTES
# Per transition, beyond observations and actions: reward, episode return, done flags, step
# counters and trajectory ids, some of them twice (root and "next"); rounded up.
_TRANSITION_OVERHEAD_BYTES = 64
# A forward pass and its backward pass cost about three forward passes.
_FORWARD_BACKWARD = 3 * FORWARD_FLOP


def network_parameters(algorithm: Algorithm, network: Any, n_obs: int, n_act: int) -> tuple:
    """``(actor, critic)``: the parameters of the algorithm's networks for these sizes.

    Built by the algorithm's own builders on the ``meta`` device, so that no memory is taken
    whatever their width.
    """
    spec = Bounded(-torch.ones(n_act), torch.ones(n_act), (n_act,))
    actor = algorithm.make_actor(n_obs, spec, network, device="meta")
    critic = algorithm.make_critic(n_obs, n_act, network, device="meta")
    return tuple(sum(p.numel() for p in net.parameters()) for net in (actor, critic))


@dataclass(frozen=True)
class Estimate:
    """A run's estimated memory (bytes) and cost (FLOP); :func:`estimate` computes it.

    ``update_flop`` is the whole update's: the networks' and ``algorithm``'s own terms.
    """

    buffer_bytes: int
    network_bytes: int
    update_flop: float
    algorithm: Cost

    @property
    def total_bytes(self) -> int:
        return self.buffer_bytes + self.network_bytes + self.algorithm.update_bytes

    def summary(self) -> str:
        """The memory terms in words, in GB."""
        text = (
            f"replay buffer {self.buffer_bytes / 1e9:.2f} GB, networks with Adam state "
            f"{self.network_bytes / 1e9:.2f} GB"
        )
        if self.algorithm.memory:
            text += f", {self.algorithm.memory} {self.algorithm.update_bytes / 1e9:.2f} GB"
        return text


def estimate(cfg: Any, n_obs: int, n_act: int) -> Estimate:
    """The memory and cost of a run of ``cfg`` on a task of these observation and action sizes."""
    algorithm = get_algorithm(cfg.algo.name)
    batch = int(cfg.optim.batch_size)
    actor, critic = network_parameters(algorithm, cfg.network, n_obs, n_act)
    critics = algorithm.num_critics * critic
    # Targets: a copy of every critic and of the actor (an upper bound where none is kept).
    network_bytes = _TRAINED_PARAMETER_BYTES * (actor + critics) + FLOAT_BYTES * (actor + critics)
    buffer_bytes = int(cfg.replay_buffer.size) * (
        FLOAT_BYTES * (2 * n_obs + n_act) + _TRANSITION_OVERHEAD_BYTES
    )
    # The critic's update (its target included) and the actor's, through the critic.
    update_flop = float(batch) * (
        FORWARD_FLOP * (actor + critics) + _FORWARD_BACKWARD * (critics + actor + critic)
    )
    own = algorithm.cost(cfg, n_obs, n_act, critic)
    return Estimate(buffer_bytes, network_bytes, update_flop + own.update_flop, own)


def available_memory(device: str = "cpu") -> tuple[int, str] | None:
    """Bytes free for the run on ``device`` and where that was read; None if unknown.

    CPU: ``MemAvailable`` in ``/proc/meminfo``. CUDA: the device's free memory.
    """
    if device.startswith("cuda") or device == "auto":
        if torch.cuda.is_available():
            free, _ = torch.cuda.mem_get_info(torch.device(device if device != "auto" else "cuda"))
            return int(free), f"free on {device}"
    try:
        meminfo = Path("/proc/meminfo").read_text()
    except OSError:  # not Linux: the memory check is skipped
        return None
    for line in meminfo.splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) * 1024, "MemAvailable in /proc/meminfo"
    return None


def _fail(cfg: Any, key: str, reason: str) -> NoReturn:
    head, _, tail = key.partition(".")
    value = getattr(getattr(cfg, head), tail)  # a DictConfig or the dataclasses
    if not isinstance(value, (int, float, str)):
        value = list(value)
    fail(key, value, reason)


def _largest_driver(cfg: Any, own: Cost | None) -> str:
    """Of the keys a cost grows with, the one furthest above its default (its ratio to it).

    ``own``: the algorithm's terms, when they are most of the cost (their key competes).
    """
    width = max(int(h) for h in cfg.network.hidden_sizes)
    ratios = {
        "network.hidden_sizes": (width / max(NetworkConfig().hidden_sizes)) ** 2,
        "optim.batch_size": cfg.optim.batch_size / OptimConfig().batch_size,
    }
    if own is not None:
        ratios[f"algo.{own.update_key}"] = own.update_ratio
    return max(ratios, key=ratios.get)


def check_budget(
    cfg: Any,
    n_obs: int,
    n_act: int,
    available_bytes: int | None = None,
    where: str = "",
    *,
    training: bool = True,
) -> Estimate:
    """Refuses ``cfg`` when its :func:`estimate` exceeds memory or the cost ceilings.

    ``available_bytes``: the memory to compare with (default: :func:`available_memory` of
    ``cfg.device``). ``training=False`` (``examples/evaluate.py``): only the networks count,
    since an evaluation builds no replay buffer and makes no update. Raises :class:`~torchrl_cdpp.app.settings.ConfigError` naming the key that
    drives the largest term; returns the estimate otherwise.
    """
    cost = estimate(cfg, n_obs, n_act)
    own = cost.algorithm
    if not training:
        cost = replace(cost, buffer_bytes=0, algorithm=replace(own, update_bytes=0))
    if available_bytes is None:
        found = available_memory(str(cfg.device))
        if found is not None:
            available_bytes, where = found
    if available_bytes is not None and cost.total_bytes > available_bytes:
        terms = {
            "replay_buffer.size": cost.buffer_bytes,
            "network.hidden_sizes": cost.network_bytes,
        }
        if own.update_key:
            terms[f"algo.{own.update_key}"] = cost.algorithm.update_bytes
        key = max(terms, key=terms.get)
        where = f" ({where})" if where else ""
        _fail(
            cfg,
            key,
            f"the run needs about {cost.total_bytes / 1e9:.1f} GB ({cost.summary()}), but "
            f"{available_bytes / 1e9:.1f} GB is available{where}",
        )
    if not training:
        return cost
    if cost.update_flop > MAX_UPDATE_FLOP:
        own_driven = own.update_flop > cost.update_flop / 2
        drivers = (
            f"algo.{own.update_key}, optim.batch_size and network.hidden_sizes"
            if own_driven
            else "network.hidden_sizes and optim.batch_size"
        )
        _fail(
            cfg,
            _largest_driver(cfg, own if own_driven else None),
            f"one update would cost about {cost.update_flop:.1e} FLOP (driven by {drivers}), "
            f"beyond the ceiling of {MAX_UPDATE_FLOP:.0e} FLOP per update",
        )
    if own.step_flop > MAX_STEP_FLOP:
        _fail(
            cfg,
            f"algo.{own.step_key}",
            f"one exploration step would cost about {own.step_flop:.1e} FLOP (driven by "
            f"algo.{own.step_key}, network.hidden_sizes and collector.env_per_collector), "
            f"beyond the ceiling of {MAX_STEP_FLOP:.0e} FLOP per step",
        )
    return cost


def check_task_and_budget(cfg: Any, *, training: bool = True) -> None:
    """Refuses a task the app cannot train on, and a run beyond memory or the cost ceilings.

    Reads the task's observation and action sizes from its library (no TorchRL env, network,
    buffer or collector is built), then :func:`~torchrl_cdpp.app.budget.check_budget` (with
    ``training``).

    Raises:
        ConfigError: naming ``env.name`` or the key that drives the estimate.
    """
    n_obs, n_act = task_sizes(cfg.env.name, cfg.env.backend)
    check_budget(cfg, n_obs, n_act, training=training)
