"""Does the app's compiled TD3 update keep its policy delay (under CUDA graphs on a GPU)?

Builds the app's TD3 agent (``make_agent`` on the composed ``algo=td3`` config, HalfCheetah-sized:
observation 17, action 6), compiles its update as ``compile=true`` does (``agent.compile``, with
``cudagraphs=True`` on CUDA), runs 16 updates on random replay-like batches and records,
per update, whether the critic's, the actor's and the target networks' parameters changed.
Expected with ``policy_delay=2``: the critic every update, the actor and the targets on exactly
every second update (the same updates for both). A CUDA graph replays what it recorded, so an
update that chooses in Python whether the actor moves can freeze that choice at the capture:
this check is there to see it. Only the public API is used (``make_agent``, ``agent.compile``,
``agent.update``, ``agent.loss``), so it holds however the update is split inside.

    python benchmarks/td3_cudagraph_check.py                 # CUDA if available, else CPU
    python benchmarks/td3_cudagraph_check.py --device cpu    # compile only (no CUDA graphs)
    python benchmarks/td3_cudagraph_check.py --no-compile    # the eager update
    python benchmarks/td3_cudagraph_check.py --device cpu --backend aot_eager  # traced, no codegen

Prints one line per update and a last line ``TD3 policy-delay check: PASS ...`` or ``... FAIL
...``; exits 1 on FAIL.
"""

from __future__ import annotations

import argparse
import sys
import time
import traceback
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
N_OBS, N_ACT = 17, 6
#: The loss's parameter sets that the check watches, by role.
WATCHED = {
    "critic": ("qvalue_network_params",),
    "actor": ("actor_network_params",),
    "targets": ("target_actor_network_params", "target_qvalue_network_params"),
}


def compose_td3(device: str, overrides: list[str] = ()):
    """The app's config for ``algo=td3`` on HalfCheetah-v5, composed from ``conf/``."""
    from hydra import compose, initialize_config_dir

    from torchrl_cdpp.app.hydra_store import register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(
            "config", overrides=["algo=td3", "env=HalfCheetah-v5", f"device={device}", *overrides]
        )


def make_batches(n: int, batch_size: int, device: torch.device) -> list:
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(1)
    batches = []
    for _ in range(n):
        batch = TensorDict(
            {
                "observation": torch.randn(batch_size, N_OBS, generator=g),
                "action": torch.rand(batch_size, N_ACT, generator=g) * 2 - 1,
                ("next", "observation"): torch.randn(batch_size, N_OBS, generator=g),
                ("next", "reward"): torch.randn(batch_size, 1, generator=g),
                ("next", "done"): torch.zeros(batch_size, 1, dtype=torch.bool),
                ("next", "terminated"): torch.zeros(batch_size, 1, dtype=torch.bool),
            },
            [batch_size],
        )
        batches.append(batch.to(device))
    return batches


def snapshot(loss) -> dict[str, list[torch.Tensor]]:
    """Copies of the watched parameters, by role."""
    out = {}
    for role, names in WATCHED.items():
        leaves = []
        for name in names:
            params = getattr(loss, name, None)
            if params is None:
                raise AttributeError(f"the TD3 loss has no {name}")
            leaves += [p.detach().clone() for p in params.values(True, True)]
        out[role] = leaves
    return out


def changed(before: list[torch.Tensor], after: list[torch.Tensor]) -> bool:
    return any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))


def judge(pattern: dict[str, list[bool]], delay: int) -> tuple[bool, str]:
    """PASS when the critic moved on every update and the actor and the targets on exactly
    every ``delay``-th update (the same ones, in any phase).

    >>> judge({"critic": [True] * 4, "actor": [False, True] * 2, "targets": [False, True] * 2}, 2)
    (True, 'critic 4/4 updates; actor and targets on updates 2, 4 (one in 2)')
    >>> judge({"critic": [True] * 4, "actor": [False] * 4, "targets": [False] * 4}, 2)[0]
    False
    """
    n = len(pattern["critic"])
    moved = [i + 1 for i, c in enumerate(pattern["actor"]) if c]
    targets = [i + 1 for i, c in enumerate(pattern["targets"]) if c]
    critic = sum(pattern["critic"])
    problems = []
    if critic != n:
        problems.append(f"critic moved on {critic}/{n} updates, expected all")
    phases = [r for r in range(delay) if moved == [i for i in range(1, n + 1) if i % delay == r]]
    if not phases:
        problems.append(
            f"actor moved on updates {moved or 'none'}, expected one in every {delay}, the same phase throughout"
        )
    if targets != moved:
        problems.append(
            f"targets moved on updates {targets or 'none'}, the actor on {moved or 'none'}"
        )
    if problems:
        return False, "; ".join(problems)
    listed = ", ".join(map(str, moved))
    return (
        True,
        f"critic {critic}/{n} updates; actor and targets on updates {listed} (one in {delay})",
    )


def main() -> int:
    from torchrl_cdpp.app.devices import COMPILE_BACKENDS

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--updates", type=int, default=16)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--no-compile", action="store_true", help="the eager update")
    parser.add_argument(
        "--no-cudagraphs", action="store_true", help="on CUDA: compile without CUDA graphs"
    )
    parser.add_argument(
        "--backend",
        default=COMPILE_BACKENDS[0],
        choices=COMPILE_BACKENDS,
        help="torch.compile's backend, as the app's compile_backend (default: %(default)s)",
    )
    args = parser.parse_args()
    device = torch.device(args.device)
    compiled = not args.no_compile
    cudagraphs = compiled and device.type == "cuda" and not args.no_cudagraphs
    mode = "eager" if not compiled else "compile + CUDA graphs" if cudagraphs else "compile"
    if compiled and args.backend != "inductor":
        mode += f" with {args.backend}"
    print(f"device {device}; torch {torch.__version__}; {mode}; {args.updates} updates", flush=True)
    torch.manual_seed(0)
    try:
        from torchrl.data import Bounded

        from torchrl_cdpp.app.agents import make_agent

        cfg = compose_td3(args.device)
        delay = int(cfg.algo.policy_delay)
        spec = Bounded(-torch.ones(N_ACT), torch.ones(N_ACT), (N_ACT,))
        agent = make_agent(cfg, N_OBS, spec, device)
        if compiled:
            agent.compile(cudagraphs=cudagraphs, backend=args.backend)
        batches = make_batches(4, args.batch_size, device)
        pattern: dict[str, list[bool]] = {role: [] for role in WATCHED}
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for i in range(args.updates):
                before = snapshot(agent.loss)
                start = time.perf_counter()
                # A fresh copy, as the replay buffer samples one: the loss writes into it.
                agent.update(batches[i % len(batches)].clone())
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                seconds = time.perf_counter() - start
                after = snapshot(agent.loss)
                moved = {role: changed(before[role], after[role]) for role in WATCHED}
                for role, value in moved.items():
                    pattern[role].append(value)
                flags = ", ".join(f"{role} {'yes' if v else 'no'}" for role, v in moved.items())
                print(f"update {i + 1:2d}: {flags} ({seconds:.2f} s)", flush=True)
        # Warnings from the update itself (e.g. CudaGraphModule ignoring changed arguments).
        seen = set()
        for w in caught:
            text = f"{w.category.__name__}: {str(w.message).splitlines()[0][:200]}"
            if text not in seen and "lock_()" not in text:
                seen.add(text)
                print(f"warning during the updates: {text}")
        ok, summary = judge(pattern, delay)
    except Exception as err:  # the check reports, it does not crash
        traceback.print_exc()
        ok, summary = False, f"error: {type(err).__name__}: {str(err).splitlines()[0][:200]}"
    verdict = "PASS" if ok else "FAIL"
    print(f"TD3 policy-delay check: {verdict} ({mode} on {device.type}): {summary}", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
