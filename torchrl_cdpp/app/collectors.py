"""Data collection with TorchRL's collectors: one process, several, or a Ray cluster.

``collector.kind`` picks the machinery; learning and the replay buffer always stay in the main
process. How stale the exploring policy can be with each kind:

* ``sync`` (default): TorchRL's :class:`~torchrl.collectors.Collector` in the training process.
  The policy *is* the learner's (CDPP's targets are read by reference), so every step uses the
  latest weights; collection and learning alternate.
* ``multi_sync``: :class:`~torchrl.collectors.MultiSyncCollector`, ``collector.num_workers``
  processes step their environments in parallel and deliver one batch together. Weights are
  sent after every update batch, so the policy that collects batch ``k+1`` is the one after the
  updates on batch ``k``: the same staleness as ``sync``, with the environments stepped in
  parallel.
* ``multi_async``: :class:`~torchrl.collectors.MultiAsyncCollector`, workers keep collecting
  while the learner updates; a batch can come from weights one or more update rounds old.

* ``ray``: TorchRL's Ray collector (``Collector(backend="ray")``), ``collector.num_workers``
  Ray actors, each running a TorchRL ``Collector``, on a local Ray instance or on the cluster at
  ``collector.ray_address``. Collection is synchronous: the learner asks every actor for its
  share of a batch, updates, then pushes the new weights (TorchRL's Ray weight-sync scheme)
  before asking again, so the staleness is the same as ``multi_sync``.

How the workers of ``multi_sync`` and ``multi_async`` get the learner's weights
(:func:`weight_sync_schemes`): with TorchRL 0.15, TorchRL's ``SharedMemWeightSyncScheme`` with
``atomic=True``, chosen explicitly (0.15 warns without a choice, and 0.16 makes it the default).
Each worker keeps its own copy and takes a new one whole, between two policy calls, when
``update_policy_weights_()`` sends it (after each batch of updates): no environment step acts
with a mix of two updates, which a ``multi_async`` worker could otherwise read while an
optimiser step writes the weights in place. It costs one copy of the policy's weights per
worker. TorchRL 0.14 has no such option: its workers read the learner's weights in place.
``multi_sync`` is unaffected (its workers wait while the learner updates); a ``multi_async``
worker can then act with a half-applied update, and the app says so when it builds one.

``replay_buffer.n_steps > 1`` makes every collected batch n-step transitions
(:class:`~torchrl_cdpp.NStepReturns`, TorchRL's ``MultiStep`` as the collector's ``postproc``,
on each batch with time last, for every kind); windows stop at a batch's end.

A local Ray instance starts its workers at normal priority (``RAY_worker_niceness=0`` unless
set): Ray's default of nice 15 lets a busy learner starve its own collectors on a small machine.

``collector.env_per_collector > 1`` batches environments inside each collector (a
:class:`~torchrl.envs.ParallelEnv` of that many processes for ``sync``, a
:class:`~torchrl.envs.SerialEnv` inside each worker otherwise, to avoid nested process pools).
"""

from __future__ import annotations

import functools
import os
import warnings

import torch
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv
from torchrl.weight_update import SharedMemWeightSyncScheme

from torchrl_cdpp._compat import ATOMIC_WEIGHT_SYNC
from torchrl_cdpp.app.config import COLLECTOR_KINDS
from torchrl_cdpp.app.envs import env_from_config
from torchrl_cdpp.app.settings import ConfigError, fail
from torchrl_cdpp.nstep import NStepReturns

# COLLECTOR_KINDS (the values of collector.kind) is config.py's, which validates them.
__all__ = [
    "COLLECTOR_KINDS",
    "make_collector",
    "make_n_step_postproc",
    "make_train_env",
    "weight_sync_schemes",
]


def make_train_env(cfg, seed: int, *, in_worker: bool = False) -> EnvBase:
    """The training environment: one env, or ``env_per_collector`` of them batched."""
    n = cfg.collector.env_per_collector
    if n == 1:
        return env_from_config(cfg, seed)
    batched = SerialEnv if in_worker else ParallelEnv
    env = batched(n, functools.partial(env_from_config, cfg, seed))
    env.set_seed(seed)
    return env


def make_n_step_postproc(cfg) -> NStepReturns | None:
    """The collector's ``postproc`` for ``replay_buffer.n_steps``: ``None`` for one step.

    With one step the collector gets no postproc at all, so that a run is what it always was.
    The window's rewards are discounted with the algorithm's ``gamma``, the loss's.
    """
    n_steps = int(cfg.replay_buffer.n_steps)
    if n_steps == 1:
        return None
    return NStepReturns(gamma=float(cfg.algo.gamma), n_steps=n_steps)


def weight_sync_schemes(kind: str) -> dict | None:
    """The ``weight_sync_schemes`` of a multi-process collector (see the module docstring).

    TorchRL 0.15: ``SharedMemWeightSyncScheme(atomic=True)``. TorchRL 0.14: ``None``, its
    default and only behaviour (weights read in place), with a warning for ``multi_async``.
    """
    if ATOMIC_WEIGHT_SYNC:
        return {"policy": SharedMemWeightSyncScheme(atomic=True)}
    if kind == "multi_async":
        warnings.warn(
            "collector.kind=multi_async with TorchRL 0.14: the workers read the learner's weights "
            "in place (0.14 has no atomic weight sync), so a step collected during an optimiser "
            "step can act with a mix of two updates; TorchRL 0.15 (or collector.kind=multi_sync, "
            "whose workers wait while the learner updates) avoids it",
            UserWarning,
            stacklevel=3,
        )
    return None


def make_collector(
    cfg, policy, *, seed: int, total_frames: int, init_random_frames: int, policy_device
):
    """The collector named by ``cfg.collector.kind`` (see the module docstring)."""
    kind = cfg.collector.kind
    if kind not in COLLECTOR_KINDS:
        fail("collector.kind", kind, "must be one of " + ", ".join(map(repr, COLLECTOR_KINDS)))
    common = {
        "frames_per_batch": cfg.collector.frames_per_batch,
        "total_frames": total_frames,
        "init_random_frames": init_random_frames,
        "policy_device": policy_device,
    }
    postproc = make_n_step_postproc(cfg)
    if postproc is not None:
        common["postproc"] = postproc
    if kind == "sync":
        from torchrl.collectors import Collector

        # compile=true also compiles the exploration policy (the Boltzmann actor's candidate
        # scoring), with the update's backend; cudagraphs=true captures it in a CUDA graph (GPU
        # only, validated earlier).
        return Collector(
            make_train_env(cfg, seed),
            policy,
            device="cpu",
            compile_policy={"backend": cfg.compile_backend} if cfg.compile else False,
            cudagraph_policy=bool(cfg.cudagraphs),
            **common,
        )
    workers = cfg.collector.num_workers
    env_fns = [
        functools.partial(make_train_env, cfg, seed + 1000 * i, in_worker=True)
        for i in range(workers)
    ]
    if kind in ("multi_sync", "multi_async"):
        from torchrl.collectors import MultiAsyncCollector, MultiSyncCollector

        cls = MultiSyncCollector if kind == "multi_sync" else MultiAsyncCollector
        return cls(env_fns, policy, weight_sync_schemes=weight_sync_schemes(kind), **common)
    return _make_ray_collector(cfg, policy, env_fns, common)  # kind == "ray"


def _make_ray_collector(cfg, policy, env_fns, common):
    """TorchRL's Ray collector: one remote ``Collector`` per worker, synchronous batches."""
    from torchrl.collectors import Collector

    if torch.device(common["policy_device"]).type != "cpu":
        raise ConfigError(
            f"device={cfg.device} is invalid: must resolve to 'cpu' with collector.kind=ray"
        )
    address = cfg.collector.ray_address
    workers = len(env_fns)
    ray_init = {"address": address, "include_dashboard": False, "log_to_driver": False}
    if address is None:
        # A local instance: enough logical CPUs for every actor (more actors than cores would
        # otherwise wait for resources forever), and workers at the learner's priority.
        ray_init["num_cpus"] = max(os.cpu_count() or 1, workers)
        os.environ.setdefault("RAY_worker_niceness", "0")
    collector = Collector(
        env_fns,
        policy,
        backend="ray",
        num_collectors=workers,
        sync=True,
        backend_options={
            "ray_init_config": ray_init,
            "remote_configs": {"num_cpus": 1, "num_gpus": 0},
        },
        **common,
    )
    # The first push also connects TorchRL's weight-sync scheme to every actor.
    collector.update_policy_weights_()
    return collector
