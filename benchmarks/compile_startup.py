"""What ``compile=true`` costs before the first update, and what it buys after: the app's Agent.

For each algorithm, the app's agent (``make_agent``, the app's defaults, HalfCheetah-shaped:
observation 17, action 6, 256x256 MLPs) in three layouts: eager; ``Agent.compile()`` (each step's
loss terms compiled, backward, Adam and the targets eager); and the layout before it, each whole
step compiled. It prints:

- start-up: the CPU seconds of the first ``--warmup`` updates in the measuring process, when
  Dynamo traces and Inductor compiles (its C++ compiler's subprocesses are not counted), each layout in a fresh process with an empty Inductor cache (CPU seconds, not wall:
  the figure two runs sharing a machine still agree on), with the Dynamo frames compiled and the
  graph breaks met (``torch._dynamo.utils.counters``);
- steady state: ms per update, the median over ``--rounds`` of ``--updates`` updates, the three
  layouts' rounds interleaved in one process (so a machine whose speed drifts slows all three).

    python benchmarks/compile_startup.py                       # ddpg td3 sac cdpp, batch 256
    python benchmarks/compile_startup.py --algos cdpp --batch-size 64
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from update_speed import N_ACT, N_OBS, header, make_batch

#: eager; Agent.compile() (each step's loss terms); the layout before it (each whole step).
LAYOUTS = ("eager", "terms", "whole")


def _batches(batch_size: int) -> list:
    # update_speed's synthetic HalfCheetah-shaped batches (the same shapes as N_OBS, N_ACT).
    return [make_batch(batch_size, seed) for seed in range(4)]


def _updates(agent, batches: list, n: int) -> None:
    for i in range(n):
        agent.update(batches[i % len(batches)].clone())


def _agent(algo: str, layout: str):
    """The app's agent for ``algo``: eager, ``Agent.compile()`` ("terms"), or "whole"."""
    import torch
    from omegaconf import OmegaConf
    from torchrl.data import Bounded

    from torchrl_cdpp.app.agents import make_agent
    from torchrl_cdpp.app.config import structured_config
    from torchrl_cdpp.app.devices import compile_with_eager_random

    torch.manual_seed(0)
    spec = Bounded(-torch.ones(N_ACT), torch.ones(N_ACT), (N_ACT,))
    cfg = structured_config(OmegaConf.create({"algo": {"name": algo}}))
    agent = make_agent(cfg, N_OBS, spec, torch.device("cpu"))
    if layout == "terms":
        agent.compile()
    elif layout == "whole":
        # The layout before: torch.compile of each whole step (terms, backward, Adam, targets).
        compile_with_eager_random()
        agent._critic_update = torch.compile(agent.critic_step)
        agent._actor_update = torch.compile(agent.actor_step)
    return agent


def startup(algo: str, layout: str, batch_size: int, warmup: int) -> dict:
    """CPU seconds of the first ``warmup`` updates, Dynamo's frames and graph breaks."""

    from torch._dynamo.utils import counters

    batches = _batches(batch_size)
    agent = _agent(algo, layout)
    start = time.process_time()
    _updates(agent, batches, warmup)
    return {
        "startup_cpu_s": time.process_time() - start,
        "frames": counters["frames"]["ok"],
        "graph_breaks": sum(counters["graph_break"].values()),
    }


def steady(algo: str, batch_size: int, warmup: int, updates: int, rounds: int) -> dict:
    """ms per update of each layout, rounds interleaved (the median of each)."""
    batches = _batches(batch_size)
    agents = {layout: _agent(algo, layout) for layout in LAYOUTS}
    for agent in agents.values():
        _updates(agent, batches, warmup)
    times = {layout: [] for layout in LAYOUTS}
    for _ in range(rounds):
        for layout, agent in agents.items():
            start = time.perf_counter()
            _updates(agent, batches, updates)
            times[layout].append((time.perf_counter() - start) / updates * 1e3)
    return {layout: statistics.median(ms) for layout, ms in times.items()}


def package_commit() -> str:
    import torchrl_cdpp

    root = Path(torchrl_cdpp.__file__).resolve().parents[1]
    out = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True
    )
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--", "torchrl_cdpp"],
        cwd=root,
        capture_output=True,
        text=True,
    ).stdout.strip()
    return (out.stdout.strip() or "unknown") + (" (modified)" if dirty else "") + f" at {root}"


def _child(args, *child_args: str) -> dict:
    """Runs this script for one measurement in a fresh process with an empty Inductor cache."""
    with tempfile.TemporaryDirectory() as cache:
        env = {
            **os.environ,
            "TORCHINDUCTOR_CACHE_DIR": cache,  # cold: what a first compile=true run pays
            "OMP_NUM_THREADS": str(args.threads),
        }
        cmd = [
            sys.executable,
            __file__,
            *child_args,
            "--batch-size",
            str(args.batch_size),
            "--warmup",
            str(args.warmup),
            "--updates",
            str(args.updates),
            "--rounds",
            str(args.rounds),
            "--threads",
            str(args.threads),
        ]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(f"{' '.join(child_args)}: the measuring process failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--algos", nargs="+", default=["ddpg", "td3", "sac", "cdpp"])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--warmup", type=int, default=4, help="updates counted as start-up")
    parser.add_argument("--updates", type=int, default=20, help="updates per timed round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    # The child processes: one measurement each.
    parser.add_argument("--startup", nargs=2, metavar=("ALGO", "LAYOUT"), help=argparse.SUPPRESS)
    parser.add_argument("--steady", metavar="ALGO", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.warmup < 2:
        # TD3's first actor step is its second update.
        parser.error(f"--warmup must be at least 2 (got {args.warmup})")

    import torch

    torch.set_num_threads(args.threads)
    if args.startup:
        print(json.dumps(startup(*args.startup, args.batch_size, args.warmup)))
        return
    if args.steady:
        result = steady(args.steady, args.batch_size, args.warmup, args.updates, args.rounds)
        print(json.dumps(result))
        return

    print(header(args.threads))
    print(f"package: torchrl_cdpp {package_commit()}; batch {args.batch_size}\n")
    print(
        f"| algo | layout | start-up, CPU s (first {args.warmup} updates, cold cache) "
        "| Dynamo frames | graph breaks | ms/update (median of rounds, interleaved) |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for algo in args.algos:
        ms = _child(args, "--steady", algo)
        print(f"| {algo} | eager | - | - | - | {ms['eager']:.2f} |")
        for layout, name in (("terms", "compile() (terms)"), ("whole", "whole steps (before)")):
            r = _child(args, "--startup", algo, layout)
            print(
                f"| {algo} | {name} | {r['startup_cpu_s']:.1f} | {r['frames']} "
                f"| {r['graph_breaks']} | {ms[layout]:.2f} |"
            )


if __name__ == "__main__":
    main()
