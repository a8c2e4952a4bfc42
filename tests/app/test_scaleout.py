"""Scale-out: batched environments, multi-process collectors, Ray, cluster launcher presets."""

from __future__ import annotations

import functools
import importlib.util
import os
import subprocess
import warnings
from pathlib import Path

import pandas as pd
import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict.nn import TensorDictModule

from torchrl_cdpp._compat import ATOMIC_WEIGHT_SYNC
from torchrl_cdpp.app.collectors import make_collector, make_train_env
from torchrl_cdpp.app.hydra_store import config_dir, register_configs
from torchrl_cdpp.app.settings import ConfigError
from torchrl_cdpp.app.validation import validate_config

from . import forked

ROOT = Path(__file__).resolve().parents[2]
TRAIN = ROOT / "examples" / "cdpp.py"

# Two evaluations and 600 updates: each collector kind's whole loop, with its processes, quickly.
SMALL = [
    "env=Pendulum-v1",
    "collector.total_frames=800",
    "collector.init_random_frames=200",
    "collector.frames_per_batch=200",
    "logger.eval_iter=400",
    "logger.eval_episodes=1",
    "network.hidden_sizes=[32,32]",
    "algo.num_samples=4",
    "algo.policy_num_samples=8",
]


def train(tmp_path: Path, *args: str) -> tuple[Path, subprocess.CompletedProcess]:
    run_dir = tmp_path / "run"
    args = [*SMALL, *args, f"hydra.run.dir={run_dir}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return run_dir, forked.run(TRAIN, *args, env=env, cwd=tmp_path, timeout=300)


def check_trained(run_dir: Path, proc: subprocess.CompletedProcess) -> pd.DataFrame:
    assert proc.returncode == 0, proc.stderr[-3000:]
    # The multi-process kinds choose their weight sync: TorchRL 0.15 has nothing to warn about.
    assert "SharedMemWeightSyncScheme was created without" not in proc.stderr
    df = pd.read_csv(run_dir / "metrics.csv")
    assert df[df["key"] == "eval/return"]["step"].tolist() == [400, 800]
    assert df[df["key"] == "train/loss_value"]["value"].notna().all()
    # The sampling entropy travels in the collected rows, from every collector kind.
    entropy = df[df["key"] == "train/sampling_entropy"]["value"]
    assert len(entropy) and entropy.between(0, 1).all()
    return df


@pytest.mark.slow
def test_batched_envs_with_the_boltzmann_policy(tmp_path):
    run_dir, proc = train(tmp_path, "collector.env_per_collector=2")
    df = check_trained(run_dir, proc)
    # Two envs of 200-step episodes, 400 frames each: returns of finished episodes are logged.
    assert "train/return" in set(df["key"])


@pytest.mark.slow
def test_multi_sync_with_two_workers_and_two_envs_each(tmp_path):
    run_dir, proc = train(
        tmp_path,
        "collector.kind=multi_sync",
        "collector.num_workers=2",
        "collector.env_per_collector=2",
    )
    check_trained(run_dir, proc)


@pytest.mark.slow
def test_n_step_transitions_from_worker_processes(tmp_path):
    # Batches of [worker, env, time]: MultiStep's windows run along each environment's row.
    from .test_nstep import dumped_steps

    args = ["collector.kind=multi_sync", "collector.env_per_collector=2", "replay_buffer.n_steps=3"]
    run_dir, proc = train(tmp_path, *args, "checkpoint.save_buffer=true")
    check_trained(run_dir, proc)
    steps = dumped_steps(run_dir)
    # 4 rows of 50 steps per batch, Pendulum's 200-step episodes: 2 cut windows per row.
    assert len(steps) == 800 and (steps < 3).sum() == 2 * 4 * 4


@pytest.mark.slow
def test_multi_async_collects_and_trains(tmp_path):
    run_dir, proc = train(tmp_path, "collector.kind=multi_async", "collector.num_workers=2")
    check_trained(run_dir, proc)


@pytest.mark.slow
def test_ray_collector_trains_on_a_local_ray_instance(tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[ray]')")
    run_dir, proc = train(tmp_path, "collector.kind=ray", "collector.num_workers=2")
    check_trained(run_dir, proc)


def _compose(*overrides: str):
    register_configs()
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def _batches_around_a_weight_update(kind: str, policy, change) -> tuple:
    """Two batches of a ``kind`` collector: before and after ``change()`` + a weight update."""
    if kind == "ray":
        pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[ray]')")
    cfg = _compose(
        "env=Pendulum-v1",
        f"collector.kind={kind}",
        "collector.num_workers=2",
        "collector.frames_per_batch=20",
    )
    environ = dict(os.environ)  # ray.init sets variables of its own in this process
    try:
        collector = make_collector(
            cfg, policy, seed=0, total_frames=60, init_random_frames=0, policy_device="cpu"
        )
        try:
            batches = iter(collector)
            before = next(batches)
            change()
            collector.update_policy_weights_()
            return before, next(batches)
        finally:
            collector.shutdown()
    finally:
        if kind == "ray":  # the local instance started in this process: free its CPUs
            import ray

            ray.shutdown()
            # Left set, they would make each later test's process a new interpreter instead
            # of a fork (tests/app/forked.py compares the environments).
            for key in set(os.environ) - set(environ):
                del os.environ[key]
            os.environ.update((k, v) for k, v in environ.items() if os.environ.get(k) != v)


@pytest.mark.parametrize(
    "kind",
    [
        "sync",
        pytest.param("multi_sync", marks=pytest.mark.slow),
        pytest.param("ray", marks=pytest.mark.slow),
    ],
)
def test_new_weights_reach_the_collecting_policy_before_the_next_batch(kind):
    # A constant policy: every action of a batch shows which weights collected it.
    linear = torch.nn.Linear(3, 1)
    with torch.no_grad():
        linear.weight.zero_()
        linear.bias.fill_(0.5)
    policy = TensorDictModule(linear, in_keys=["observation"], out_keys=["action"])
    before, after = _batches_around_a_weight_update(
        kind, policy, lambda: linear.bias.data.fill_(-1.0)
    )
    assert torch.allclose(before["action"], torch.tensor(0.5))
    assert torch.allclose(after["action"], torch.tensor(-1.0))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["multi_sync", "ray"])
def test_the_adapted_beta_reaches_the_workers_with_the_weights(kind):
    # beta="auto" adapts on the learner; its state (buffers) must reach the collecting workers.
    from tensordict import TensorDict
    from torchrl.envs import GymEnv

    from torchrl_cdpp import BoltzmannSamplingActor
    from torchrl_cdpp.app.networks import make_actor, make_critic

    spec = GymEnv("Pendulum-v1").action_spec
    policy = BoltzmannSamplingActor(
        make_actor(3, spec, [16]), make_critic(3, 1, [16]), action_spec=spec, beta="auto"
    )
    tuner = policy[1].beta_tuner
    policy.adapt_temperature(TensorDict({"observation": torch.randn(64, 3)}, [64]))
    tuner.log_t.fill_(-tuner.log_bound)  # beta 100x below 1 / spread: uniform sampling
    # In place, as the adaptation does: then near greedy.
    before, after = _batches_around_a_weight_update(
        kind, policy, lambda: tuner.log_t.fill_(tuner.log_bound)
    )
    assert before["sampling_entropy"].min() > 0.99
    assert after["sampling_entropy"].mean() < 0.6


class VersionedPolicy(torch.nn.Module):
    """A constant policy whose two parameters say which weights acted at each step.

    The action is ``first`` and ``second`` is written beside it: an update sets both, so a
    step with ``action != second`` acted with half of one.
    """

    def __init__(self) -> None:
        super().__init__()
        self.first = torch.nn.Parameter(torch.zeros(1))
        self.second = torch.nn.Parameter(torch.zeros(1))

    def forward(self, observation):
        shape = (*observation.shape[:-1], 1)
        return self.first.detach().expand(shape).clone(), self.second.detach().expand(shape).clone()


def _versions(batch) -> tuple[set, int]:
    """The versions whole steps acted with, and the number of steps that mixed two."""
    first, second = batch["action"].flatten(), batch["second"].flatten()
    return set(first[first == second].tolist()), int((first != second).sum())


def _batches_around_a_half_written_update(collector, net) -> tuple[list, list]:
    """Batches after half of an update is written in place, then after it is whole and sent."""
    batches = iter(collector)
    with torch.no_grad():
        next(batches)
        net.first.fill_(1.0)  # an optimiser step under way: one tensor of two written
        half = [next(batches) for _ in range(2)]
        net.second.fill_(1.0)
    collector.update_policy_weights_()
    return half, [next(batches) for _ in range(4)]


def _versioned_collector(kind: str, net: VersionedPolicy, scheme=None):
    """The app's collector of ``kind`` for ``net``; with ``scheme``, TorchRL's with that one."""
    policy = TensorDictModule(net, in_keys=["observation"], out_keys=["action", "second"])
    cfg = _compose("env=Pendulum-v1", f"collector.kind={kind}", "collector.frames_per_batch=20")
    if scheme is None:
        return make_collector(
            cfg, policy, seed=0, total_frames=400, init_random_frames=0, policy_device="cpu"
        )
    from torchrl.collectors import MultiSyncCollector

    env_fn = functools.partial(make_train_env, cfg, 0, in_worker=True)
    return MultiSyncCollector(
        [env_fn, env_fn],
        policy,
        frames_per_batch=20,
        total_frames=400,
        weight_sync_schemes={"policy": scheme},
    )


@pytest.mark.parametrize(
    "kind", ["multi_sync", pytest.param("multi_async", marks=pytest.mark.slow)]
)
def test_workers_act_with_the_weights_of_one_update(kind):
    net = VersionedPolicy()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        collector = _versioned_collector(kind, net)
        try:
            half, after = _batches_around_a_half_written_update(collector, net)
        finally:
            collector.shutdown()
    # The choice is explicit: TorchRL 0.15 does not warn that the default will change.
    assert not [w for w in caught if issubclass(w.category, FutureWarning)]
    if not ATOMIC_WEIGHT_SYNC and kind == "multi_async":
        # TorchRL 0.14: workers read the learner's weights in place, and multi_async's keep
        # collecting while it writes them: the app says so.
        assert any("multi_async with TorchRL 0.14" in str(w.message) for w in caught)
        return
    # However the batches fall, each step acted with whole weights once they were sent.
    assert all(_versions(batch)[1] == 0 for batch in after)
    assert any(_versions(batch)[0] == {1.0} for batch in after)
    if kind == "multi_sync":  # its workers wait while the learner updates
        assert all(_versions(batch) == ({1.0}, 0) for batch in after)
    if ATOMIC_WEIGHT_SYNC:  # TorchRL 0.15, atomic=True: a worker never sees a write in place
        assert all(_versions(batch) == ({0.0}, 0) for batch in half)
    else:  # TorchRL 0.14's in-place weights: what multi_sync's waiting makes harmless
        assert all(_versions(batch) == (set(), 20) for batch in half)


@pytest.mark.slow
@pytest.mark.skipif(not ATOMIC_WEIGHT_SYNC, reason="TorchRL 0.14 has no atomic weight sync")
def test_the_half_written_update_is_seen_by_workers_that_read_weights_in_place():
    # The check above can fail: TorchRL's in-place scheme (atomic=False) shows the mix it avoids.
    from torchrl.weight_update import SharedMemWeightSyncScheme

    net = VersionedPolicy()
    collector = _versioned_collector("multi_sync", net, SharedMemWeightSyncScheme(atomic=False))
    try:
        half, after = _batches_around_a_half_written_update(collector, net)
    finally:
        collector.shutdown()
    assert all(_versions(batch) == (set(), 20) for batch in half)
    assert all(_versions(batch) == ({1.0}, 0) for batch in after)


def test_ray_needs_a_cpu_learner():
    # Without Ray, the config is refused for that first (an install with only the app extras).
    pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[ray]')")
    with pytest.raises(ConfigError, match="device='cuda' is invalid"):
        validate_config(_compose("collector.kind=ray", "device=cuda"))


def test_frames_per_batch_must_split_across_workers_and_envs():
    register_configs()
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(
            "config",
            overrides=[
                "collector.kind=multi_sync",
                "collector.num_workers=3",
                "collector.frames_per_batch=100",
            ],
        )
    with pytest.raises(ConfigError, match="collector.frames_per_batch"):
        validate_config(cfg)


@pytest.mark.parametrize(
    "launcher, plugin, key",
    [
        ("local", "hydra_plugins.hydra_joblib_launcher", "n_jobs"),
        ("slurm", "hydra_plugins.hydra_submitit_launcher", "timeout_min"),
    ],
)
def test_cluster_launcher_presets_compose(launcher, plugin, key):
    try:
        found = importlib.util.find_spec(plugin) is not None
    except ModuleNotFoundError:  # no hydra_plugins package at all
        found = False
    if not found:
        pytest.skip(f"{plugin} is not installed (pip install -e '.[cluster]')")
    register_configs()
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose("config", overrides=[f"hydra/launcher={launcher}"], return_hydra_config=True)
    assert key in cfg.hydra.launcher
