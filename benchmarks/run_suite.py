"""Run a benchmark suite: every algorithm preset x seed on a task, through examples/cdpp.py.

Each run writes <results>/<suite>/<task>/<algo>/seed<k>/ (metrics.csv, config.yaml,
learning_curve.png, stdout.log, and checkpoints/last.pt while it is in progress, committed so
that a stopped suite resumes from a clone). ``<algo>`` is a preset of conf/algo/ (for example
``cdpp``, ``cdpp_auto`` or ``ddpg_cdpp_hparams``), or ``NAME=PRESET`` to run a preset under
another folder name (``cdpp=cdpp_paper`` keeps a suite that ran the paper's values under
``cdpp/``). An entry may carry per-arm Hydra overrides after the preset, in one quoted word:
``"cdpp_alpha0=cdpp algo.alpha=0"``. ``--arms FILE`` reads the arms from a YAML file instead
(``benchmarks/suites/*.yaml``: each arm's preset, overrides and optionally its own seeds), so that
a suite's definition is committed beside its results. Every arm is composed and validated
before the first run starts, so a typo in an override fails at once. Runs execute ``--jobs`` at
a time, each with one torch thread. A run that already finished is skipped and its checkpoint removed; one that
was interrupted is resumed from its checkpoint, so the same command continues a suite after a
stop. A run's ``.hydra/`` keeps Hydra's record of its first command line; each resume's goes to
``.hydra/resume-<UTC time>/``.

``--buffer-cache DIR`` dumps each run's replay buffer with its checkpoints under DIR (outside
the tree: dumps are large), so that a resume on the same machine restores it; without the
cache the buffer is refilled, and the run's stdout.log says so.

To keep a long suite on one version of the code while the project moves on, run this script
from a git worktree pinned at one commit and point ``--results`` at the main checkout: the runs
import the package of the worktree (PYTHONPATH), and every invocation appends the code's commit
to <results>/<suite>/pins.log.

    python benchmarks/run_suite.py --suite cheetah100k --task cheetah-run --frames 100000
    python -m torchrl_cdpp.analysis benchmarks/results/cheetah100k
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
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
# The runner's own imports (the arms' configs) and the runs' (PYTHONPATH below) take this
# checkout's package, also where another checkout is installed in editable mode.
sys.path.insert(0, str(ROOT))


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


@dataclass(frozen=True)
class Arm:
    """One arm of a suite: its folder name, the ``conf/algo`` preset, its own overrides.

    ``seeds``: the arm's seeds when it runs fewer than the suite (``None``: the suite's).
    """

    name: str
    preset: str
    overrides: tuple[str, ...] = ()
    seeds: tuple[int, ...] | None = None


def split_entry(entry: str) -> Arm:
    """An ``--algos`` entry, ``PRESET``, ``NAME=PRESET`` or ``"NAME=PRESET override ..."``.

    Example:
        >>> split_entry("cdpp_alpha0=cdpp algo.alpha=0")
        Arm(name='cdpp_alpha0', preset='cdpp', overrides=('algo.alpha=0',), seeds=None)
    """
    head, *overrides = shlex.split(entry) or [""]
    name, _, preset = head.partition("=")
    return Arm(name, preset or name, tuple(overrides))


def read_arms(path: Path) -> list[Arm]:
    """The arms of a suite file: ``arms: {NAME: {preset, overrides: [...], seeds: [...]}}``.

    ``preset`` defaults to the arm's name, ``overrides`` to none, ``seeds`` to the suite's.
    """
    import yaml

    data = yaml.safe_load(path.read_text())
    arms = data.get("arms") if isinstance(data, dict) else None
    if not isinstance(arms, dict) or not arms:
        raise ValueError(f"{path}: expected a mapping 'arms: {{NAME: {{preset: ...}}}}'")
    out = []
    allowed = {"preset", "overrides", "seeds", "isolates"}
    for name, spec in arms.items():
        spec = spec or {}
        if not isinstance(spec, dict) or set(spec) - allowed:
            raise ValueError(
                f"{path}: arm {name!r} may have only the keys {sorted(allowed)}, got {spec!r}"
            )
        seeds = spec.get("seeds")
        out.append(
            Arm(
                str(name),
                str(spec.get("preset", name)),
                tuple(str(o) for o in spec.get("overrides") or ()),
                None if seeds is None else tuple(int(k) for k in seeds),
            )
        )
    return out


def compose_arm(args, arm: Arm) -> None:
    """Composes and validates an arm's config as its first run would (nothing is built).

    Raises:
        ValueError: Hydra rejects an override, or the config fails validation; the message
            names the arm.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from torchrl_cdpp.app.hydra_store import register_configs
    from torchrl_cdpp.app.validation import validate_config

    register_configs()
    GlobalHydra.instance().clear()
    overrides = [*_task_and_preset(args, arm), *args.overrides, *arm.overrides]
    try:
        with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
            validate_config(compose("config", overrides=overrides))
    except Exception as err:  # Hydra's override and schema errors, and ConfigError
        raise ValueError(f"arm {arm.name!r} ({shlex.join(overrides)}): {err}") from None
    finally:
        GlobalHydra.instance().clear()


def _task_and_preset(args, arm: Arm) -> list[str]:
    task = (
        f"env={args.task}"
        if (ROOT / "conf" / "env" / f"{args.task}.yaml").exists()
        else f"env.name={args.task}"
    )
    return [task, f"algo={arm.preset}"]


def _run_paths(args, arm: Arm, seed: int) -> tuple[Path, Path | None]:
    """A run's directory under ``--results``, and its dump's under ``--buffer-cache`` (or None)."""
    relative = Path(args.suite) / args.task / arm.name / f"seed{seed}"
    return args.results / relative, args.buffer_cache / relative if args.buffer_cache else None


def run_arguments(args, arm: Arm, seed: int) -> list[str]:
    """``examples/cdpp.py``'s arguments for one run: a new one, or the resume of a stopped one.

    A resume writes Hydra's record of its own command line to ``.hydra/resume-<UTC time>/``:
    Hydra writes ``.hydra/`` into the run directory before the app starts, and the run's first
    record there (its preset and overrides, which ``config.yaml`` holds only as values) must
    survive every resume.
    """
    run_dir, cache = _run_paths(args, arm, seed)
    if (run_dir / "checkpoints" / "last.pt").exists():
        stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        cmd = [
            f"resume={run_dir}",
            f"collector.total_frames={args.frames}",
            f"hydra.output_subdir=.hydra/resume-{stamp}",
        ]
    else:
        cmd = [
            *_task_and_preset(args, arm),
            f"seed={seed}",
            f"collector.total_frames={args.frames}",
            f"logger.eval_iter={args.eval_iter}",
            f"checkpoint.interval={args.checkpoint_interval}",
            *args.overrides,
            *arm.overrides,  # the arm's own come last: they win
        ]
    if cache is not None:
        cmd += ["checkpoint.save_buffer=true", f"checkpoint.buffer_dir={cache}"]
    return [*cmd, f"hydra.run.dir={run_dir}"]


def _restart_if_never_checkpointed(run_dir: Path, cache: Path | None) -> None:
    """A run stopped before its first checkpoint has nothing to resume: it starts again.

    The app refuses a fresh run in a folder that holds a run, or with a dump folder that holds
    dumps; the runner owns its folders, so it clears such a run's files and its dump folder
    (its ``stdout.log`` keeps the record, with a line saying so).
    """
    from torchrl_cdpp.app.rundir import RUN_FILES

    if (run_dir / "checkpoints" / "last.pt").exists():
        return
    if cache is not None and cache.exists():
        shutil.rmtree(cache)  # what a save cut short left: no checkpoint names it
    found = [name for name in RUN_FILES if (run_dir / name).is_file()]
    if not found:
        return
    for name in found:
        (run_dir / name).unlink()
    with open(run_dir / "stdout.log", "a") as log:
        log.write(
            f"run_suite: no checkpoint to resume from; removed {', '.join(found)} and restarted\n"
        )


def run_one(args, arm: Arm, seed: int) -> str:
    algo = arm.name
    run_dir, cache = _run_paths(args, arm, seed)
    if finished(run_dir, args.frames):
        _tidy_finished(run_dir, cache)
        return f"{algo} seed{seed}: done already"
    run_dir.mkdir(parents=True, exist_ok=True)
    _restart_if_never_checkpointed(run_dir, cache)
    cmd = [sys.executable, str(ROOT / "examples" / "cdpp.py"), *run_arguments(args, arm, seed)]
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
    parser.add_argument(
        "--algos",
        nargs="+",
        default=None,
        help="arms: PRESET, NAME=PRESET or 'NAME=PRESET override ...' (default: every algorithm)",
    )
    parser.add_argument(
        "--arms",
        type=Path,
        default=None,
        help="a YAML file of arms (benchmarks/suites/*.yaml), instead of --algos",
    )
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
    if args.arms is not None and args.algos is not None:
        parser.error("--arms and --algos: give one of them")
    if args.arms is not None:
        try:
            args.algos = read_arms(args.arms)
        except (OSError, ValueError) as err:
            parser.error(f"--arms: {err}")
    else:
        entries = args.algos if args.algos is not None else registered_algorithms()
        args.algos = [split_entry(a) for a in entries]
        args.entries = entries
    args.results = args.results.expanduser().resolve()
    if args.buffer_cache is not None:
        args.buffer_cache = args.buffer_cache.expanduser().resolve()
    names = [arm.name for arm in args.algos]
    if len(set(names)) != len(names):
        parser.error(f"arms: each arm needs its own name, got {names}")
    # Each entry is PRESET or NAME=PRESET; report the whole entry, so that a Hydra override
    # swallowed by --algos (its nargs="+" takes every word up to the next option) is recognisable.
    shown = getattr(args, "entries", None) or [arm.name for arm in args.algos]
    unknown = [
        entry
        for entry, arm in zip(shown, args.algos, strict=True)
        if not (ROOT / "conf" / "algo" / f"{arm.preset}.yaml").is_file()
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


def work_list(args) -> list[tuple[Arm, int]]:
    """The runs in seed-major order: every arm gets seed 0 before any gets seed 1."""
    seeds = sorted({*args.seeds, *(k for arm in args.algos for k in arm.seeds or ())})
    return [
        (arm, seed)
        for seed in seeds
        for arm in args.algos
        if seed in (arm.seeds if arm.seeds is not None else args.seeds)
    ]


def main() -> None:
    args = parse_args()
    for arm in args.algos:  # a typo costs seconds, not a run
        try:
            compose_arm(args, arm)
        except ValueError as err:
            sys.exit(f"run_suite: {err}")
    record_pin(args)
    work = work_list(args)
    with ThreadPoolExecutor(args.jobs) as pool:
        for line in pool.map(lambda item: run_one(args, *item), work):
            print(line, flush=True)


if __name__ == "__main__":
    main()
