"""Update throughput of CDPPLoss against TorchRL's DDPGLoss and TD3Loss.

One process, interleaved rounds, the same synthetic HalfCheetah-shaped batches for every
contender (observation 17, action 6, 256x256 ReLU MLPs). An update is: loss, backward, one Adam
step on actor and critic, one soft target update. CDPP runs once per ``--mc-dtypes`` entry (the
dtype of the target critic's hidden matmuls, CDPPLoss's ``mc_dtype``). Prints the CPU model and
its bfloat16-relevant flags, updates/s (median over rounds), the CDPP/DDPG ratios (every CDPP row
against DDPGLoss eager, compiled CDPP against compiled DDPG), the achieved GFLOP/s against the
float32 matmul peak measured in the same run, and the BoltzmannSamplingActor's latency per
environment step. Compiled contenders run with Inductor's ``fallback_random``, as the app's
``compile=true`` on a CPU (torchrl_cdpp.app.agents.Agent.compile).

``--device cuda`` runs the same contenders on a GPU (the device is synchronised before and after
each timed stretch). ``--all-modes`` times every loss (CDPP once per ``--mc-dtypes`` entry, DDPG,
TD3) eager, compiled, and compiled inside tensordict's CudaGraphModule ("compiled+cudagraphs",
on CUDA only: those rows read "skipped (CPU)" elsewhere). In that mode the compiled update takes
the batch's tensors rather than a TensorDict (the batch is rebuilt inside the compiled code), and
its CUDA-graph row replays that same compiled function, so each loss compiles once.

    python benchmarks/update_speed.py                      # batch 64 and 256, m = 30
    python benchmarks/update_speed.py --threads 1 --rounds 7
    python benchmarks/update_speed.py --mc-dtypes float32  # no bfloat16 rows
    python benchmarks/update_speed.py --end-to-end --frames 3000   # examples/cdpp.py steps/s
    python benchmarks/update_speed.py --device cuda --all-modes --batch-sizes 256 --rounds 3 --seconds 1

The markdown table it prints is what docs/PERFORMANCE.md records.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path

import torch
from tensordict import TensorDict
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import DDPGLoss, SoftUpdate, TD3Loss

from torchrl_cdpp import BoltzmannSamplingActor, CDPPLoss
from torchrl_cdpp.app.devices import bf16_matmul_units, compile_with_eager_random, cpu_flags
from torchrl_cdpp.app.networks import make_actor, make_critic

ROOT = Path(__file__).resolve().parents[1]
N_OBS, N_ACT, HIDDEN = 17, 6, [256, 256]
MC_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
#: The CPU flags that decide what a bfloat16 (or float32) matmul costs.
FLAGS = ("avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
#: The entries of a batch, in the order the tensor-only update (``--all-modes``) takes them.
BATCH_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
)
#: The modes of ``--all-modes``, in the order their rows are printed.
MODES = ("eager", "compiled", "compiled+cudagraphs")
#: What a row of a contender that cannot run here says instead of its numbers.
SKIPPED_CPU = "skipped (CPU)"


def synchronize(device: torch.device | str) -> None:
    """Waits for the device's queued work (nothing to wait for on a CPU)."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def eager_name(name: str) -> str:
    """The eager contender whose counted FLOPs a row shares (the same loss, the same work).

    >>> eager_name("CDPPLoss compiled+cudagraphs (bfloat16)")
    'CDPPLoss eager (bfloat16)'
    >>> eager_name("DDPGLoss compiled")
    'DDPGLoss eager'
    """
    return re.sub(r"compiled(\+cudagraphs)?", "eager", name)


def mode_of(name: str) -> str:
    """The mode a contender's name says (eager, compiled or compiled+cudagraphs).

    >>> mode_of("TD3Loss compiled+cudagraphs"), mode_of("CDPPLoss eager (float32)")
    ('compiled+cudagraphs', 'eager')
    """
    return name.split(" (")[0].split(" ", 1)[1]


def make_batch(batch_size: int, seed: int, device: torch.device | str = "cpu") -> TensorDict:
    g = torch.Generator().manual_seed(seed)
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
    # Drawn on the CPU whatever the device: the same numbers on every device.
    return batch if torch.device(device).type == "cpu" else batch.to(device)


def _make_loss_update(
    kind: str,
    num_samples: int,
    fused_adam: bool = True,
    mc_dtype: torch.dtype | None = None,
    device: torch.device | str = "cpu",
) -> tuple[Callable, object]:
    """One contender's eager update (a TensorDict in, the critic loss out) and its loss."""
    spec = Bounded(-torch.ones(N_ACT), torch.ones(N_ACT), (N_ACT,)).to(device)
    actor = make_actor(N_OBS, spec, HIDDEN).to(device)
    critic = make_critic(N_OBS, N_ACT, HIDDEN).to(device)
    if kind == "cdpp":
        # float32 is the parameters' dtype, i.e. the default path (identical results): passed
        # only when it is not, so that the harness also runs on commits before mc_dtype.
        extra = {} if mc_dtype in (None, torch.float32) else {"mc_dtype": mc_dtype}
        loss = CDPPLoss(actor, critic, action_spec=spec, num_samples=num_samples, **extra)
    elif kind == "ddpg":
        loss = DDPGLoss(actor, critic, delay_actor=True)
    elif kind == "td3":
        loss = TD3Loss(actor, critic, action_spec=spec)
    else:
        raise ValueError(kind)
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, tau=5e-3)
    # The app's optimiser, the same for every contender.
    optim = torch.optim.Adam(loss.parameters(), lr=1e-4, fused=fused_adam)

    value_key = "loss_qvalue" if kind == "td3" else "loss_value"

    def update(batch):
        # Every contender does the same work: both losses, one backward, both Adam steps (TD3
        # included: its policy delay is a training-loop choice, not part of the update's cost).
        out = loss(batch)
        (out["loss_actor"] + out[value_key]).backward()
        optim.step()
        optim.zero_grad(set_to_none=True)
        updater.step()
        return out[value_key].detach()

    return update, loss


def make_update(
    kind: str,
    num_samples: int,
    compile_: bool,
    fused_adam: bool = True,
    mc_dtype: torch.dtype | None = None,
    device: torch.device | str = "cpu",
) -> tuple[Callable, object]:
    update, loss = _make_loss_update(kind, num_samples, fused_adam, mc_dtype, device)
    return (torch.compile(update) if compile_ else update), loss


def make_mode_updates(
    kind: str,
    num_samples: int,
    batch_size: int,
    modes: list[str],
    mc_dtype: torch.dtype | None = None,
    device: torch.device | str = "cpu",
    cudagraph_warmup: int = 3,
) -> dict[str, Callable]:
    """One loss's contenders of ``--all-modes``: each takes a TensorDict batch.

    ``eager`` is :func:`make_update`'s eager update, on its own networks. ``compiled`` is a
    tensor-only update (the batch's tensors in, in :data:`BATCH_KEYS` order; the batch rebuilt
    inside) compiled with torch.compile, and ``compiled+cudagraphs`` replays that same compiled
    function inside tensordict's CudaGraphModule, with
    ``torch.compiler.cudagraph_mark_step_begin()`` before each call: the two share networks and
    optimiser (an update's cost does not depend on the weights' values) and one compilation.
    """
    fns: dict[str, Callable] = {}
    if "eager" in modes:
        fns["eager"] = make_update(kind, num_samples, False, mc_dtype=mc_dtype, device=device)[0]
    if not {"compiled", "compiled+cudagraphs"} & set(modes):
        return fns
    update, loss = _make_loss_update(kind, num_samples, mc_dtype=mc_dtype, device=device)
    # A loss sets its in_keys on first use, which would recompile the update at its second call
    # (a guard on the unset value): set them before compiling, so that each loss compiles once.
    loss.in_keys  # noqa: B018

    def tensor_update(*tensors: torch.Tensor) -> torch.Tensor:
        entries = {key: tensors[i] for i, key in enumerate(BATCH_KEYS)}
        return update(TensorDict(entries, [batch_size]))

    compiled = torch.compile(tensor_update)

    def call_compiled(batch: TensorDict) -> torch.Tensor:
        return compiled(*(batch.get(key) for key in BATCH_KEYS))

    if "compiled" in modes:
        fns["compiled"] = call_compiled
    if "compiled+cudagraphs" in modes:
        from tensordict.nn import CudaGraphModule

        graph = CudaGraphModule(compiled, warmup=cudagraph_warmup, device=torch.device(device))

        def call_graph(batch: TensorDict) -> torch.Tensor:
            torch.compiler.cudagraph_mark_step_begin()
            return graph(*(batch.get(key) for key in BATCH_KEYS))

        fns["compiled+cudagraphs"] = call_graph
    return fns


def compiled_graphs() -> int:
    """How many graphs Dynamo has compiled in this process so far (to catch timed recompiles)."""
    from torch._dynamo.utils import counters

    return int(counters["stats"]["unique_graphs"])


def rate(fn: Callable, batches: list, seconds: float, device: torch.device | str = "cpu") -> float:
    synchronize(device)
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        fn(batches[n % len(batches)])
        n += 1
    synchronize(device)  # the queued updates count in the stretch that launched them
    return n / (time.perf_counter() - start)


def matmul_peak(
    seconds: float = 1.0,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
    size: int = 2048,
) -> float:
    """GFLOP/s of a ``size``^3 matmul in ``dtype``, timed for ``seconds`` after one warm-up call."""
    a, b = torch.randn(size, size).to(dtype), torch.randn(size, size).to(dtype)
    if torch.device(device).type != "cpu":
        a, b = a.to(device), b.to(device)
    a @ b
    synchronize(device)
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        a @ b
        n += 1
    synchronize(device)
    return 2 * size**3 * n / (time.perf_counter() - start) / 1e9


def bf16_peak_size(device: torch.device) -> int:
    """The matmul size of the bfloat16 peak: 2048, or 512 where bfloat16 matmuls are emulated.

    An emulated 2048^3 bfloat16 matmul runs at about 0.1 GFLOP/s (AMD EPYC, no AVX-512 BF16):
    minutes per call, for a number that only says "emulated".
    """
    return 2048 if device.type != "cpu" or bf16_matmul_units(device) else 512


class _FlopCounter(TorchDispatchMode):
    """Counts FLOPs of the operators torch's flop registry knows (matmuls, convolutions).

    torch's FlopCounterMode also tracks modules, which trips over TensorDictParams; the count is
    the same registry's.
    """

    def __init__(self) -> None:
        super().__init__()
        self.flops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        counter = flop_registry.get(func._overloadpacket)
        if counter is not None:
            self.flops += counter(*args, **kwargs, out_val=out)
        return out


def update_flops(update: Callable, batch: TensorDict) -> int:
    """FLOPs of one update (forward and backward passes), counted, not estimated."""
    with _FlopCounter() as counter:
        update(batch)
    return counter.flops


def actor_latency_ms(rounds: int = 300, device: torch.device | str = "cpu") -> float:
    spec = Bounded(-torch.ones(N_ACT), torch.ones(N_ACT), (N_ACT,)).to(device)
    loss = CDPPLoss(
        make_actor(N_OBS, spec, HIDDEN).to(device),
        make_critic(N_OBS, N_ACT, HIDDEN).to(device),
        action_spec=spec,
    )
    SoftUpdate(loss, tau=5e-3)
    policy = BoltzmannSamplingActor.from_loss(loss, num_samples=50)
    td = TensorDict({"observation": torch.randn(N_OBS)}, [], device=device)
    with set_exploration_type(ExplorationType.RANDOM):
        for _ in range(20):
            policy(td.clone())
        synchronize(device)
        start = time.perf_counter()
        for _ in range(rounds):
            policy(td.clone())
        synchronize(device)
    return (time.perf_counter() - start) / rounds * 1e3


def header(threads: int, device: torch.device | str = "cpu") -> str:
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip()
    except OSError:
        commit = "unknown"
    cpu = platform.processor() or platform.machine()
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        cpu = next(
            line.split(":", 1)[1].strip()
            for line in out.splitlines()
            if line.startswith("Model name")
        )
    except (OSError, StopIteration):
        try:
            for line in Path("/proc/cpuinfo").read_text().splitlines():
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
        except OSError:
            pass
    present = cpu_flags()
    flags = ", ".join(f"{flag} {'yes' if flag in present else 'no'}" for flag in FLAGS)
    units = bf16_matmul_units(torch.device("cpu"))
    bf16 = (
        f"bfloat16 matrix units: yes ({units})"
        if units
        else "bfloat16 matrix units: NO (bfloat16 matmuls are emulated on this CPU)"
    )
    text = (
        f"machine: {cpu}, {os.cpu_count()} cores; torch {torch.__version__}; threads {threads}; "
        f"date {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC; commit {commit}\n"
        f"CPU flags: {flags}; {bf16}"
    )
    device = torch.device(device)
    if device.type == "cuda":
        major, minor = torch.cuda.get_device_capability(device)
        gpu_bf16 = "yes" if bf16_matmul_units(device) else "no"
        text += (
            f"\ndevice: {torch.cuda.get_device_name(device)} (compute capability {major}.{minor}); "
            f"CUDA {torch.version.cuda}; native bfloat16: {gpu_bf16}"
        )
    return text


def contenders(mc_dtypes: list[str], no_compile: bool) -> list[tuple[str, str, bool, object]]:
    """(name, loss, compiled, mc_dtype) of every contender, in the order they are timed."""
    rows = []
    for name in mc_dtypes:
        for comp in (False, True):
            mode = "compiled" if comp else "eager"
            rows.append((f"CDPPLoss {mode} ({name})", "cdpp", comp, MC_DTYPES[name]))
    rows += [
        ("DDPGLoss eager", "ddpg", False, None),
        ("DDPGLoss compiled", "ddpg", True, None),
        ("TD3Loss eager", "td3", False, None),
    ]
    return [row for row in rows if not (no_compile and row[2])]


def all_mode_contenders(mc_dtypes: list[str]) -> list[tuple[str, str, str, object]]:
    """(name, loss, mode, mc_dtype) of ``--all-modes``: every loss in every mode, in order.

    >>> [name for name, *_ in all_mode_contenders(["float32"])][:3]
    ['CDPPLoss eager (float32)', 'CDPPLoss compiled (float32)', 'CDPPLoss compiled+cudagraphs (float32)']
    >>> len(all_mode_contenders(["float32", "bfloat16"]))
    12
    """
    rows = [
        (f"CDPPLoss {mode} ({name})", "cdpp", mode, MC_DTYPES[name])
        for name in mc_dtypes
        for mode in MODES
    ]
    rows += [(f"DDPGLoss {mode}", "ddpg", mode, None) for mode in MODES]
    rows += [(f"TD3Loss {mode}", "td3", mode, None) for mode in MODES]
    return rows


def _build_all_modes(
    args, batch_size: int, device: torch.device
) -> tuple[dict, list[tuple[str, str]]]:
    """The contenders of ``--all-modes`` that run here, and (name, why) of those skipped."""
    updates, skipped = {}, []
    groups: dict[tuple[str, object], list[tuple[str, str]]] = {}
    for name, kind, mode, dtype in all_mode_contenders(args.mc_dtypes):
        if mode == "compiled+cudagraphs" and device.type != "cuda":
            skipped.append((name, SKIPPED_CPU))
        elif mode != "eager" and args.no_compile:
            skipped.append((name, "skipped (--no-compile)"))
        else:
            groups.setdefault((kind, dtype), []).append((name, mode))
    for (kind, dtype), members in groups.items():
        start = time.perf_counter()
        fns = make_mode_updates(
            kind,
            args.num_samples,
            batch_size,
            [mode for _, mode in members],
            mc_dtype=dtype,
            device=device,
        )
        for name, mode in members:
            updates[name] = fns[mode]
        print(f"built {kind} ({dtype}) in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return updates, skipped


def bench_updates(args) -> None:
    device = torch.device(args.device)
    rows = [] if args.all_modes else contenders(args.mc_dtypes, args.no_compile)
    peak = matmul_peak(device=device)
    print(f"float32 matmul peak (2048^3): {peak:.1f} GFLOP/s", end="")
    if "bfloat16" in args.mc_dtypes:
        size = bf16_peak_size(device)
        bf16 = matmul_peak(dtype=torch.bfloat16, device=device, size=size)
        print(f"; bfloat16: {bf16:.1f} GFLOP/s" + (f" ({size}^3)" if size != 2048 else ""), end="")
    print(" (% of peak below: of the float32 one)")
    print()
    print(
        "| batch | contender | updates/s (median) | min | max | GFLOP/update | GFLOP/s | % of peak |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for batch_size in args.batch_sizes:
        batches = [make_batch(batch_size, seed, device) for seed in range(8)]
        skipped = []
        if args.all_modes:
            updates, skipped = _build_all_modes(args, batch_size, device)
        else:
            updates = {
                name: make_update(kind, args.num_samples, comp, mc_dtype=dtype, device=device)[0]
                for name, kind, comp, dtype in rows
            }
        flops = {}
        for pass_ in range(2):
            for name, fn in updates.items():
                start = time.perf_counter()
                # Warm-up and compilation on the batches themselves: the first call adds
                # "td_error" to a batch, and a compiled update must not meet that change while
                # being timed.
                for batch in batches * 2:
                    fn(batch)
                if pass_ == 0 and " eager" in name:
                    flops[name] = update_flops(fn, batches[0].clone())
                synchronize(device)
                if args.all_modes:
                    print(f"warm: {name} in {time.perf_counter() - start:.1f} s", file=sys.stderr)
            # A second pass: building and warming a later contender can invalidate an earlier
            # one's compiled code (a guard on tensordict's global tensorclass memo), which would
            # otherwise recompile inside its first timed round.
        graphs_before = compiled_graphs()
        results = {name: [] for name in updates}
        for round_ in range(args.rounds):  # interleaved: machine noise hits every contender alike
            for name, fn in updates.items():
                results[name].append(rate(fn, batches, args.seconds, device))
                if args.all_modes:  # as it comes: a run stopped early still tells something
                    print(
                        f"rate | {batch_size} | {round_ + 1} | {name} | {results[name][-1]:.1f}",
                        file=sys.stderr,
                        flush=True,
                    )
        medians = {name: statistics.median(r) for name, r in results.items()}
        for name, r in results.items():
            base = eager_name(name)
            gflop = flops.get(base, float("nan")) / 1e9
            achieved = gflop * medians[name]
            print(
                f"| {batch_size} | {name} | {medians[name]:.1f} | {min(r):.1f} | {max(r):.1f} | "
                f"{gflop:.3f} | {achieved:.1f} | {100 * achieved / peak:.0f}% |"
            )
        for name, why in skipped:
            print(f"| {batch_size} | {name} | {why} | | | | | |")
        ratios = [
            f"{name} / DDPGLoss eager = {medians[name] / medians['DDPGLoss eager']:.2f}x"
            for name in updates
            if name.startswith("CDPP")
        ]
        # Compiled against compiled (and CUDA graphs against CUDA graphs).
        for mode in MODES[1:]:
            if f"DDPGLoss {mode}" in medians:
                ddpg = medians[f"DDPGLoss {mode}"]
                ratios += [
                    f"{name} / DDPGLoss {mode} = {medians[name] / ddpg:.2f}x"
                    for name in updates
                    if name.startswith("CDPP") and mode_of(name) == mode
                ]
        print(f"| {batch_size} | ratios | {', '.join(ratios)} | | | | | |")
        recompiled = compiled_graphs() - graphs_before
        if recompiled:
            print(
                f"| {batch_size} | warning | {recompiled} compilation(s) during the timed rounds | | | | | |"
            )
    print()
    latency = actor_latency_ms(device=device)
    print(f"BoltzmannSamplingActor (m = 50) latency per environment step: {latency:.3f} ms")


def bench_end_to_end(args) -> None:
    """Environment steps/s of examples/cdpp.py for algo=cdpp vs algo=ddpg, same frames."""
    import pandas as pd

    print(
        "| algo | frames | wall s | frames/s after warm-up (median of logged time/fps) |",
        flush=True,
    )
    print("| --- | --- | --- | --- |")
    for round_ in range(args.rounds):
        for contender in args.algos:
            # "cdpp" or "cdpp:compile=true,optim.utd_ratio=0.5": an algorithm and its overrides.
            algo, _, extra = contender.partition(":")
            run_dir = (
                ROOT
                / "benchmarks"
                / "results"
                / "_e2e"
                / re.sub(r"[^A-Za-z0-9_.-]", "_", f"{contender}_{round_}")
            )
            cmd = [
                sys.executable,
                str(ROOT / "examples" / "cdpp.py"),
                f"algo={algo}",
                f"env={args.env}",
                f"collector.total_frames={args.frames}",
                f"collector.init_random_frames={args.init_random_frames}",
                f"logger.eval_iter={args.frames}",
                "logger.eval_episodes=1",
                f"checkpoint.interval={args.frames * 10}",
                f"hydra.run.dir={run_dir}",
                *args.overrides,
                *[o for o in extra.split(",") if o],
            ]
            start = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            wall = time.perf_counter() - start
            df = pd.read_csv(run_dir / "metrics.csv")
            fps = df[(df["key"] == "time/fps") & (df["step"] > args.init_random_frames)]["value"]
            print(f"| {contender} | {args.frames} | {wall:.0f} | {fps.median():.1f} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[64, 256])
    parser.add_argument("--num-samples", type=int, default=30)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=2.0, help="per contender and round")
    parser.add_argument("--no-compile", action="store_true")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (update throughput)")
    parser.add_argument(
        "--all-modes",
        action="store_true",
        help="every loss eager, compiled and compiled + CUDA graphs (CUDA only; skipped rows "
        "elsewhere)",
    )
    parser.add_argument(
        "--mc-dtypes",
        nargs="+",
        default=["float32", "bfloat16"],
        choices=sorted(MC_DTYPES),
        help="CDPPLoss mc_dtype of the CDPP rows (the target critic's hidden matmuls)",
    )
    parser.add_argument("--end-to-end", action="store_true")
    parser.add_argument("--env", default="cheetah-run")
    parser.add_argument("--algos", nargs="+", default=["cdpp", "ddpg"])
    parser.add_argument("--frames", type=int, default=3000)
    parser.add_argument("--init-random-frames", type=int, default=1000)
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides for --end-to-end")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: CUDA is not available on this machine")
    if device.type == "cpu":
        compile_with_eager_random()  # as the app's compile=true on a CPU
    # Every contender's update is a closure of the same function, so Dynamo counts all of their
    # compilations against one code object's limit (8): past it, the later contenders (batch
    # 256) would silently run eager. 64 leaves room for every row of --all-modes.
    # Hitting it anyway fails loudly rather than timing eager code as "compiled". (torch < 2.7
    # names these cache_size_limit and fail_on_cache_limit_hit.)
    dynamo = torch._dynamo.config
    new_names = hasattr(dynamo, "recompile_limit")
    setattr(dynamo, "recompile_limit" if new_names else "cache_size_limit", 64)
    setattr(dynamo, "fail_on_recompile_limit_hit" if new_names else "fail_on_cache_limit_hit", True)
    print(header(args.threads, device))
    if args.end_to_end:
        bench_end_to_end(args)
    else:
        bench_updates(args)


if __name__ == "__main__":
    main()
