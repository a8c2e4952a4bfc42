"""Run a benchmark suite: every algorithm preset x seed on a task, through examples/cdpp.py.

Each run writes <results>/<suite>/<task>/<algo>/seed<k>/ (metrics.csv, config.yaml,
learning_curve.png, stdout.log, and checkpoints/last.pt while it is in progress, committed so
that a stopped suite resumes from a clone). ``<algo>`` is a preset of conf/algo/ (for example
``cdpp``, ``cdpp_auto`` or ``ddpg_cdpp_hparams``), or ``NAME=PRESET`` to run a preset under
another folder name (``cdpp=cdpp_paper`` keeps a suite that ran the paper's values under
``cdpp/``). Runs execute ``--jobs`` at a time, each with
one torch thread. A run that already finished is skipped and its checkpoint removed; one that
was interrupted is resumed from its checkpoint, so the same command continues a suite after a
stop.

``--buffer-cache DIR`` dumps each run's replay buffer with its checkpoints under DIR (outside
the tree: dumps are large), so that a resume on the same machine restores it; without the
cache the buffer is refilled, and the run's stdout.log says so.

To keep a long suite on one version of the code while the project moves on, run this script
from a git worktree pinned at one commit and point ``--results`` at the main checkout: the runs
import the package of the worktree (PYTHONPATH), and every invocation appends the code's commit
to <results>/<suite>/pins.log.

    python benchmarks/run_suite.py --suite cheetah100k --task cheetah-run --frames 100000
    python -m torchrl_cdpp.app.analysis benchmarks/results/cheetah100k
"""

from __future__ import annotations

import argparse
import datetime
import os
import shlex
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]


def registered_algorithms() -> list[str]:
    """The default ``--algos``: every algorithm of the app's registry, under its own preset."""
    from torchrl_cdpp.app.algorithms import names

    return list(names())


def finished(run_dir: Path, frames: int) -> bool:
    metrics = run_dir / "metrics.csv"
    if not metrics.exists():
        return False
    df = pd.read_csv(metrics)
    return bool(((df["key"] == "eval/return") & (df["step"] >= frames)).any())


def _tidy_finished(run_dir: Path, cache: Path | None) -> None:
    # A finished run keeps metrics.csv, config.yaml and stdout.log; checkpoints and dumps go.
    shutil.rmtree(run_dir / "checkpoints", ignore_errors=True)
    if cache is not None:
        shutil.rmtree(cache, ignore_errors=True)


def split_entry(entry: str) -> tuple[str, str]:
    """An ``--algos`` entry, ``PRESET`` or ``NAME=PRESET``, as ``(folder name, preset)``."""
    name, _, preset = entry.partition("=")
    return name, preset or name


def run_one(args, algo: str, seed: int) -> str:
    algo, preset = split_entry(algo)
    relative = Path(args.suite) / args.task / algo / f"seed{seed}"
    run_dir = args.results / relative
    cache = args.buffer_cache / relative if args.buffer_cache else None
    if finished(run_dir, args.frames):
        _tidy_finished(run_dir, cache)
        return f"{algo} seed{seed}: done already"
    cmd = [sys.executable, str(ROOT / "examples" / "cdpp.py")]
    if (run_dir / "checkpoints" / "last.pt").exists():
        cmd += [f"resume={run_dir}", f"collector.total_frames={args.frames}"]
    else:
        cmd += [
            f"env={args.task}"
            if (ROOT / "conf" / "env" / f"{args.task}.yaml").exists()
            else f"env.name={args.task}",
            f"algo={preset}",
            f"seed={seed}",
            f"collector.total_frames={args.frames}",
            f"logger.eval_iter={args.eval_iter}",
            f"checkpoint.interval={args.checkpoint_interval}",
            *args.overrides,
        ]
    if cache is not None:
        cmd += ["checkpoint.save_buffer=true", f"checkpoint.buffer_dir={cache}"]
    cmd.append(f"hydra.run.dir={run_dir}")
    run_dir.mkdir(parents=True, exist_ok=True)
    # PYTHONPATH: the runs use this checkout's package even where another one is installed.
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    start = time.time()
    with open(run_dir / "stdout.log", "a") as log:
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    if finished(run_dir, args.frames):
        _tidy_finished(run_dir, cache)
    return f"{algo} seed{seed}: exit {proc.returncode} after {time.time() - start:.0f} s"


def code_commit() -> str:
    """The commit of the code that runs (with ``-dirty`` if it has uncommitted changes)."""

    def git(*argv: str) -> str:
        out = subprocess.run(["git", *argv], cwd=ROOT, capture_output=True, text=True)
        return out.stdout.strip()

    commit = git("rev-parse", "HEAD") or "unknown"
    dirty = git(
        "status",
        "--porcelain",
        "--untracked-files=no",
        "--",
        "torchrl_cdpp",
        "conf",
        "examples",
        "benchmarks/run_suite.py",
    )
    return commit + ("-dirty" if dirty else "")


def record_pin(args) -> None:
    log = args.results / args.suite / "pins.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    with open(log, "a") as f:
        f.write(f"{stamp} code={code_commit()} root={ROOT} argv={shlex.join(sys.argv[1:])}\n")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line; ``--algos`` defaults to the registry's algorithms."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--suite", required=True)
    parser.add_argument("--task", default="cheetah-run")
    parser.add_argument("--algos", nargs="+", default=None, help="default: every algorithm")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--eval-iter", type=int, default=5000)
    parser.add_argument("--checkpoint-interval", type=int, default=5000)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument(
        "--results",
        type=Path,
        default=ROOT / "benchmarks" / "results",
        help="where the suite's folders go (default: this checkout's benchmarks/results)",
    )
    parser.add_argument(
        "--buffer-cache",
        type=Path,
        default=None,
        help="dump replay buffers here with the checkpoints (outside the tree)",
    )
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides for every run")
    args = parser.parse_args(argv)
    if args.algos is None:
        args.algos = registered_algorithms()
    args.results = args.results.expanduser().resolve()
    if args.buffer_cache is not None:
        args.buffer_cache = args.buffer_cache.expanduser().resolve()
    # Each entry is PRESET or NAME=PRESET; report the whole entry, so that a Hydra override
    # swallowed by --algos (its nargs="+" takes every word up to the next option) is recognisable.
    unknown = [
        a
        for a in args.algos
        if not (ROOT / "conf" / "algo" / f"{split_entry(a)[1]}.yaml").is_file()
    ]
    if unknown:
        known = sorted(p.stem for p in (ROOT / "conf" / "algo").glob("*.yaml"))
        hint = ""
        if any("=" in a for a in unknown):
            hint = (
                "; --algos takes every word up to the next option, so put Hydra overrides"
                " after '--' (for example: --algos cdpp ddpg -- compile=true)"
            )
        parser.error(
            f"--algos: unknown preset(s) in {unknown} (an entry is PRESET or NAME=PRESET); "
            f"the presets are {known}{hint}"
        )
    return args


def main() -> None:
    args = parse_args()
    record_pin(args)
    # Seed-major order: every algorithm gets seed 0 before any gets seed 1.
    work = [(algo, seed) for seed in args.seeds for algo in args.algos]
    with ThreadPoolExecutor(args.jobs) as pool:
        for line in pool.map(lambda item: run_one(args, *item), work):
            print(line, flush=True)


if __name__ == "__main__":
    main()
