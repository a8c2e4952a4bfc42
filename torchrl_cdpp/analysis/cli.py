"""``python -m torchrl_cdpp.analysis RESULTS [options]``: a suite's plots and ``summary.md``;
``python -m torchrl_cdpp.analysis figure SUITE... --task T --out F``: several suites' curves of one
task on one axis (:func:`figure`).

The options are read and checked here, before anything is written (an arm that is not in the
suite, a window that is not one, an effects file that is not a mapping of pairs), then each
task's runs are split (:func:`~torchrl_cdpp.analysis.loading.split_runs`), drawn
(:mod:`~torchrl_cdpp.analysis.plots`) and written up (:mod:`~torchrl_cdpp.analysis.report`).
The package docstring (``--help``) says what the summary holds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

import torchrl_cdpp.analysis as package
from torchrl_cdpp.analysis.loading import load_suite, read_statuses, split_runs, suite_algos
from torchrl_cdpp.analysis.plots import SUITE_STYLES, draw_task, plot_suites
from torchrl_cdpp.analysis.report import Options, no_complete_run, task_section


def _add_area_options(parser: argparse.ArgumentParser) -> None:
    """The primary endpoint's options: the area window, Holm's family and the decomposition."""
    parser.add_argument(
        "--area",
        type=int,
        nargs=2,
        metavar=("START", "END"),
        default=None,
        help="the area measure: each run's mean evaluation return from START to END inclusive",
    )
    parser.add_argument(
        "--family",
        nargs="+",
        default=[],
        metavar="ARM:REF",
        help="the comparisons of the area measure that Holm's correction covers (the rest are "
        "exploratory)",
    )
    parser.add_argument(
        "--effect",
        nargs="+",
        action="extend",
        default=[],
        metavar="NAME=A:B",
        help="a row of the decomposition table: the area of arm A minus that of arm B",
    )
    parser.add_argument(
        "--effects-file",
        type=Path,
        default=None,
        help="decomposition rows from a YAML or JSON mapping, effect name: [arm A, arm B]",
    )


def _add_landscape_options(parser: argparse.ArgumentParser) -> None:
    window = parser.add_mutually_exclusive_group()
    window.add_argument(
        "--landscape-after",
        type=int,
        default=None,
        help="the landscape table averages each run's values after this step (default: half the "
        "largest budget, as the diagnostic tables)",
    )
    window.add_argument(
        "--landscape-at",
        type=int,
        nargs="+",
        default=None,
        help="the landscape table averages each run's values at these steps instead",
    )


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_cdpp.analysis",
        description=package.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("results", type=Path)
    parser.add_argument(
        "--threshold",
        type=float,
        nargs="+",
        default=None,
        help="one or more returns (default: halfway from the mean first evaluation to the best "
        "mean final return)",
    )
    parser.add_argument("--budgets", type=int, nargs="+", default=[25_000, 50_000, 100_000])
    parser.add_argument(
        "--frames",
        type=int,
        default=None,
        help="a run is complete when it was evaluated at this step (default: the latest step)",
    )
    parser.add_argument(
        "--reference",
        nargs="+",
        default=["cdpp"],
        help="the algorithms the t-tests compare every other one to",
    )
    parser.add_argument("--last", type=int, default=4, help="evaluations in a run's score")
    _add_area_options(parser)
    parser.add_argument(
        "--no-plots",
        dest="plots",
        action="store_false",
        help="write summary.md only (the tables; no figure is drawn)",
    )
    _add_landscape_options(parser)
    return parser.parse_args(argv)


def _arm_pair(text: str, option: str) -> tuple[str, str]:
    """``"A:B"`` -> ``("A", "B")``; a clear error naming ``option`` otherwise."""
    arm, sep, other = text.partition(":")
    if not sep or not arm or not other or ":" in other:
        raise ValueError(f"{option} {text!r}: expected two arms as A:B")
    return arm, other


def _effects_file(path: Path) -> list[tuple[str, str, str]]:
    """The decomposition rows of an ``--effects-file``: ``name: [arm A, arm B]``."""
    if not path.is_file():
        raise FileNotFoundError(f"--effects-file {path}: no such file")
    try:
        spec = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ValueError(f"--effects-file {path}: not YAML or JSON ({err})") from None
    if not isinstance(spec, dict):
        raise ValueError(f"--effects-file {path}: expected a mapping of effect name: [A, B]")
    effects = []
    for name, arms in spec.items():
        if not (
            isinstance(arms, list) and len(arms) == 2 and all(isinstance(a, str) for a in arms)
        ):
            raise ValueError(
                f"--effects-file {path}: effect {name!r} must be a list of two arm names, "
                f"got {arms!r}"
            )
        effects.append((str(name), *arms))
    return effects


def _effects(args: argparse.Namespace) -> list[tuple[str, str, str]]:
    """The decomposition rows ``(name, arm A, arm B)`` of ``--effect`` and ``--effects-file``."""
    effects = []
    for text in args.effect:
        name, sep, pair = text.rpartition("=")
        if not sep or not name:
            raise ValueError(f"--effect {text!r}: expected NAME=A:B")
        effects.append((name, *_arm_pair(pair, f"--effect {name!r}:")))
    if args.effects_file is not None:
        effects += _effects_file(args.effects_file)
    return effects


def options(args: argparse.Namespace, algos: list[str]) -> Options:
    """The summary's :class:`~torchrl_cdpp.analysis.report.Options`, once every option's arms
    are known to be in the suite and the area is a window. Raises before anything is written."""
    known = ", ".join(algos)
    for ref in args.reference:
        if ref not in algos:
            raise ValueError(
                f"--reference {ref!r}: no runs of it under {args.results}; "
                f"the algorithms there are {known}"
            )
    if args.area is not None and args.area[0] > args.area[1]:
        raise ValueError(f"--area {args.area[0]} {args.area[1]}: START must not be after END")
    family = [_arm_pair(text, "--family") for text in args.family]
    effects = _effects(args)
    if (family or effects) and args.area is None:
        raise ValueError("--family and --effect compare the area measure: give --area START END")
    named = [("--family", f"{a}:{b}", (a, b)) for a, b in family]
    named += [("effect", repr(name), (a, b)) for name, a, b in effects]
    for option, entry, arms in named:
        for arm in arms:
            if arm not in algos:
                raise ValueError(
                    f"{option} {entry}: no runs of {arm!r} under {args.results}; "
                    f"the algorithms there are {known}"
                )
    return Options(
        budgets=args.budgets,
        thresholds=args.threshold,
        references=args.reference,
        last=args.last,
        area=None if args.area is None else tuple(args.area),
        family=family,
        effects=effects,
        landscape_after=args.landscape_after,
        landscape_at=args.landscape_at,
        plots=args.plots,
    )


def parse_figure_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_cdpp.analysis figure",
        description="The evaluation-return curves of several suites' arms on one task, on one "
        "axis: per arm the mean over its complete seeds and a +- std band, each suite in its own "
        "line style.",
    )
    parser.add_argument("suites", type=Path, nargs="+", help="suite result folders")
    parser.add_argument("--task", required=True, help="the task folder every suite has")
    parser.add_argument("--out", type=Path, required=True, help="the image file to write")
    parser.add_argument(
        "--frames",
        type=int,
        default=None,
        help="a run is complete when it was evaluated at this step (default: per suite, its "
        "latest step)",
    )
    parser.add_argument("--title", default=None, help="default: '<task>: evaluation return'")
    return parser.parse_args(argv)


def figure(argv: list[str]) -> Path:
    """Draws ``--out`` from the complete runs of ``--task`` in each suite; returns its path.

    Every suite is read and checked (it has the task, and a complete run of it) before anything
    is written."""
    args = parse_figure_args(argv)
    if len(args.suites) > len(SUITE_STYLES):
        raise ValueError(f"at most {len(SUITE_STYLES)} suites on one axis, got {len(args.suites)}")
    suites = []
    for results in args.suites:
        df = load_suite(results)
        task_df = df[df["task"] == args.task]
        if task_df.empty:
            tasks = ", ".join(sorted(set(df["task"])))
            raise ValueError(f"{results}: no runs of {args.task!r}; its tasks are {tasks}")
        task_df, _ = split_runs(task_df, read_statuses(results / args.task), args.frames)
        if task_df.empty:
            raise ValueError(f"{results}: no complete run of {args.task!r}")
        suites.append((results.name, task_df))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    plot_suites(suites, args.title or f"{args.task}: evaluation return", args.out)
    print(f"wrote {args.out}")
    return args.out


def main(argv: list[str] | None = None) -> Path:
    """Writes ``<results>/analysis/``: the plots (none with ``--no-plots``; figures an earlier
    run drew there are left as they are) and ``summary.md``; returns that folder. With
    ``figure`` first, :func:`figure` instead."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["figure"]:
        return figure(argv[1:])
    args = parse_args(argv)
    df = load_suite(args.results)
    opts = options(args, sorted(set(suite_algos(args.results)) | set(df["algo"])))
    # Every status.json is read (and checked) before anything is written, too.
    tasks = [
        (task, task_df, read_statuses(args.results / task)) for task, task_df in df.groupby("task")
    ]
    out = args.results / "analysis"
    out.mkdir(parents=True, exist_ok=True)
    sections = [f"# Suite `{args.results.name}`", ""]
    for task, task_df, statuses in tasks:
        task_df, left_out = split_runs(task_df, statuses, args.frames)
        if task_df.empty:
            sections += no_complete_run(task, left_out, statuses)
            continue
        if opts.plots:
            thresholds = opts.thresholds_for(task_df)
            draw_task(task, task_df, out, thresholds, opts.budgets, opts.last, opts.area)
        sections += task_section(task, task_df, left_out, statuses, opts)
    (out / "summary.md").write_text("\n".join(sections))
    print(f"wrote {out}")
    return out
