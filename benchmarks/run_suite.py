"""Run a benchmark suite: every algorithm x seed on a task, through examples/cdpp.py.

Each run writes benchmarks/results/<suite>/<task>/<algo>/seed<k>/ (metrics.csv, config.yaml,
learning_curve.png, stdout.log and checkpoints/last.pt, committed so that a stopped suite
resumes from a clone). Runs execute ``--jobs`` at a time, each with one torch thread. A run
that already finished is skipped; one that was interrupted is resumed from its checkpoint, so
the same command continues a suite after a stop.

    python benchmarks/run_suite.py --suite cheetah100k --task cheetah-run --frames 100000
    python -m torchrl_cdpp.app.analysis benchmarks/results/cheetah100k
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
ALGOS = ("cdpp", "cdpp_b", "ddpg", "td3", "sac")


def finished(run_dir: Path, frames: int) -> bool:
    metrics = run_dir / "metrics.csv"
    if not metrics.exists():
        return False
    df = pd.read_csv(metrics)
    return bool(((df["key"] == "eval/return") & (df["step"] >= frames)).any())


def run_one(args, algo: str, seed: int) -> str:
    run_dir = ROOT / "benchmarks" / "results" / args.suite / args.task / algo / f"seed{seed}"
    if finished(run_dir, args.frames):
        return f"{algo} seed{seed}: done already"
    cmd = [sys.executable, str(ROOT / "examples" / "cdpp.py")]
    if (run_dir / "checkpoints" / "last.pt").exists():
        cmd += [f"resume={run_dir}", f"collector.total_frames={args.frames}"]
    else:
        cmd += [
            f"env={args.task}"
            if (ROOT / "conf" / "env" / f"{args.task}.yaml").exists()
            else f"env.name={args.task}",
            f"algo={algo}",
            f"seed={seed}",
            f"collector.total_frames={args.frames}",
            f"logger.eval_iter={args.eval_iter}",
            f"checkpoint.interval={args.checkpoint_interval}",
            *args.overrides,
        ]
    cmd.append(f"hydra.run.dir={run_dir}")
    run_dir.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    start = time.time()
    with open(run_dir / "stdout.log", "a") as log:
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    return f"{algo} seed{seed}: exit {proc.returncode} after {time.time() - start:.0f} s"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--suite", required=True)
    parser.add_argument("--task", default="cheetah-run")
    parser.add_argument("--algos", nargs="+", default=list(ALGOS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--eval-iter", type=int, default=5000)
    parser.add_argument("--checkpoint-interval", type=int, default=5000)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides for every run")
    args = parser.parse_args()
    # Seed-major order: every algorithm gets seed 0 before any gets seed 1.
    work = [(algo, seed) for seed in args.seeds for algo in args.algos]
    with ThreadPoolExecutor(args.jobs) as pool:
        for line in pool.map(lambda item: run_one(args, *item), work):
            print(line, flush=True)


if __name__ == "__main__":
    main()
