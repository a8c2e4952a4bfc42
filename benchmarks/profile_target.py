"""torch.profiler table of CDPP's Monte Carlo critic target (docs/PERFORMANCE.md).

Profiles ``MellowmaxEstimator.target_and_diagnostics`` alone (the target actor on s', both Monte
Carlo sets, one critic call on 2 x B x (m + 1) rows, Mellowmax and the diagnostics), with the
app's networks (observation 17, action 6, 256x256 MLPs, ReLU by default) and the loss's target
parameters, as in an update. Prints the time per target and the operators by self CPU time as a
markdown table.

    python benchmarks/profile_target.py                          # batch 64, m = 30, 2 threads
    python benchmarks/profile_target.py --threads 1 --mc-dtype bfloat16
    python benchmarks/profile_target.py --compile --activation tanh
    python benchmarks/profile_target.py --layer    # the hidden layer alone, three ways
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.profiler import ProfilerActivity, profile
from torchrl.data import Bounded
from torchrl.objectives import SoftUpdate
from update_speed import HIDDEN, N_ACT, N_OBS, header, make_batch

from torchrl_cdpp import CDPPLoss
from torchrl_cdpp.app.devices import compile_with_eager_random
from torchrl_cdpp.app.networks import make_actor, make_critic

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def make_target(args):
    spec = Bounded(-torch.ones(N_ACT), torch.ones(N_ACT), (N_ACT,))
    actor = make_actor(N_OBS, spec, HIDDEN, args.activation)
    critic = make_critic(N_OBS, N_ACT, HIDDEN, args.activation)
    kwargs = {} if args.mc_dtype is None else {"mc_dtype": DTYPES[args.mc_dtype]}
    loss = CDPPLoss(actor, critic, action_spec=spec, num_samples=args.num_samples, **kwargs)
    loss.make_value_estimator(gamma=0.99)
    SoftUpdate(loss, tau=5e-3)
    estimator = loss.value_estimator
    params = loss._cached_target_params

    def target(batch):
        return estimator.target_and_diagnostics(batch, target_params=params)[0]

    return torch.compile(target) if args.compile else target


def bench_layer(args) -> None:
    """The 256x256 hidden layer (+ ReLU) on 2 x B x (m + 1) rows: float32, plain bfloat16 (the
    activations cast, error relative to the values) and about the centre (mc_dtype's way)."""
    import statistics

    import torch.nn.functional as F

    from torchrl_cdpp.sampling import _linear_about_centre

    rows, width = 2 * args.batch_size, args.num_samples + 1
    g = torch.Generator().manual_seed(0)
    source = torch.randn(rows, width, 256, generator=g).relu_()
    weight, bias = torch.randn(256, 256, generator=g) / 16, torch.randn(256, generator=g)

    def float32(h):
        return F.linear(h.view(-1, 256), weight, bias).relu_()

    def plain_bf16(h):
        out = F.linear(h.view(-1, 256).bfloat16(), weight.bfloat16(), bias.bfloat16())
        return out.float().relu_()

    def about_centre(h):
        return _linear_about_centre(h, weight, bias, torch.bfloat16).relu_()

    variants = {
        "float32": float32,
        "bfloat16, plain": plain_bf16,
        "bfloat16, about centre": about_centre,
    }
    times = {name: [] for name in variants}
    with torch.no_grad():
        for _ in range(args.iters // 5):  # interleaved rounds of 5 calls each
            for name, fn in variants.items():
                inputs = [source.clone() for _ in range(5)]  # about_centre consumes its input
                start = time.perf_counter()
                for h in inputs:
                    fn(h)
                times[name].append((time.perf_counter() - start) / 5 * 1e3)
    print(f"hidden layer {rows * width} x 256 x 256 + ReLU, {args.threads} threads:")
    print()
    print("| variant | ms (median) | min |")
    print("| --- | --- | --- |")
    for name, t in times.items():
        print(f"| {name} | {statistics.median(t):.2f} | {min(t):.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--num-samples", type=int, default=30)
    parser.add_argument("--activation", default="relu", choices=["relu", "tanh", "elu"])
    parser.add_argument("--mc-dtype", default=None, choices=sorted(DTYPES))
    parser.add_argument("--compile", action="store_true")
    parser.add_argument("--iters", type=int, default=50)
    parser.add_argument("--rows", type=int, default=12, help="operators listed")
    parser.add_argument("--layer", action="store_true", help="time the hidden layer alone")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    compile_with_eager_random()  # as the app's compile=true on a CPU
    print(header(args.threads))
    if args.layer:
        bench_layer(args)
        return
    target = make_target(args)
    batches = [make_batch(args.batch_size, seed) for seed in range(4)]
    with torch.no_grad():
        for batch in batches * 5:  # warm-up (and compilation)
            target(batch)
        start = time.perf_counter()
        for i in range(args.iters):
            target(batches[i % len(batches)])
        plain_ms = (time.perf_counter() - start) / args.iters * 1e3
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for i in range(args.iters):
                target(batches[i % len(batches)])
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    print(
        f"target: batch {args.batch_size}, m = {args.num_samples}, {args.activation}, "
        f"mc_dtype {args.mc_dtype or 'float32 (default)'}, "
        f"{'compiled' if args.compile else 'eager'}: {plain_ms:.2f} ms per target "
        f"({total / args.iters / 1e3:.2f} ms under the profiler)"
    )
    print()
    print("| operator | calls per target | ms per target | share |")
    print("| --- | --- | --- | --- |")
    rows = sorted(events, key=lambda e: e.self_cpu_time_total, reverse=True)
    for e in rows[: args.rows]:
        print(
            f"| `{e.key}` | {e.count / args.iters:.0f} | "
            f"{e.self_cpu_time_total / args.iters / 1e3:.3f} | "
            f"{100 * e.self_cpu_time_total / total:.0f}% |"
        )


if __name__ == "__main__":
    main()
