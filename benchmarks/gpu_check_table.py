"""The report of benchmarks/gpu_check.sh: its stages' outputs in, one markdown table out.

Standard library only (``info`` aside, which imports torch), so that the report is written even
when a stage, or the install of the carried wheels, failed: a stage that did not finish shows
its status (``FAILED (exit N)``, ``TIMEOUT after N s``, ``skipped ...``) in its rows.

    python benchmarks/gpu_check_table.py info --mode gpu --out WORK/info.json
    python benchmarks/gpu_check_table.py report WORK --out OUT/gpu_check.md --total-seconds 241

WORK is gpu_check.sh's scratch folder: ``info.json``, and per stage ``NAME.out`` (its output),
``NAME.status`` and ``NAME.seconds``; the end-to-end runs' ``e2e_ALGO/metrics.csv``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

#: The stages of gpu_check.sh, in the order they run, and what each is.
STAGES = {
    "install": "install the carried wheels (GPU mode)",
    "info": "device and versions",
    "td3": "TD3 policy delay (benchmarks/td3_cudagraph_check.py)",
    "update": "update throughput (benchmarks/update_speed.py --all-modes)",
    "e2e_cdpp": "end to end, algo=cdpp",
    "e2e_ddpg": "end to end, algo=ddpg",
}
MODES = ("eager", "compiled", "compiled+cudagraphs")
MC_DTYPES = ("float32", "bfloat16")
E2E_ALGOS = ("cdpp", "ddpg")
#: The goal for CDPP's end-to-end speed against DDPG's (a fraction of its frames per second).
E2E_GOAL = 0.9
#: The packages whose versions the report names.
PACKAGES = ("torchrl", "tensordict", "gymnasium", "mujoco", "hydra-core", "omegaconf", "numpy")


def update_labels(mc_dtypes: tuple[str, ...] = MC_DTYPES) -> list[str]:
    """The contenders of ``update_speed.py --all-modes``, in its order (12 with both dtypes).

    >>> update_labels(("float32",))[:2]
    ['CDPPLoss eager (float32)', 'CDPPLoss compiled (float32)']
    >>> len(update_labels())
    12
    """
    labels = [f"CDPPLoss {mode} ({dtype})" for dtype in mc_dtypes for mode in MODES]
    return labels + [f"{loss} {mode}" for loss in ("DDPGLoss", "TD3Loss") for mode in MODES]


@dataclass
class UpdateRow:
    batch: int
    label: str
    updates_per_s: float | None  # None: the row carries a note instead
    note: str = ""


def parse_update_rows(text: str) -> list[UpdateRow]:
    """The contender rows of update_speed.py's markdown table, and its warnings (no ratios).

    Where the table is missing for a batch size (the run was stopped while timing), the
    per-round ``rate | batch | round | contender | updates/s`` lines that ``--all-modes``
    prints as it goes give the medians of the rounds it finished, marked partial.

    >>> rows = parse_update_rows(
    ...     "| 256 | DDPGLoss eager | 812.5 | 800.0 | 820.1 | 0.361 | 293.3 | 1% |\\n"
    ...     "| 256 | TD3Loss compiled+cudagraphs | skipped (CPU) | | | | | |\\n"
    ...     "| 256 | ratios | a / b = 1.00x | | | | | |\\n"
    ...     "| 256 | warning | 1 compilation(s) during the timed rounds | | | | | |\\n"
    ... )
    >>> [(r.batch, r.label, r.updates_per_s, r.note) for r in rows]
    [(256, 'DDPGLoss eager', 812.5, ''), (256, 'TD3Loss compiled+cudagraphs', None, 'skipped (CPU)'), (256, 'warning', None, '1 compilation(s) during the timed rounds')]
    """
    rows, rates = [], {}
    for line in text.splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if len(cells) == 5 and cells[0] == "rate" and cells[1].isdigit():
            try:
                rates.setdefault((int(cells[1]), cells[3]), []).append(float(cells[4]))
            except ValueError:
                pass
            continue
        # The ratios are recomputed here. A "warning" row (something compiled while the
        # harness was timing) is kept as a row without a rate, so the report shows it.
        if len(cells) < 3 or not cells[0].isdigit() or cells[1] == "ratios":
            continue
        try:
            rows.append(UpdateRow(int(cells[0]), cells[1], float(cells[2])))
        except ValueError:
            rows.append(UpdateRow(int(cells[0]), cells[1], None, cells[2]))
    tabled = {row.batch for row in rows}
    for (batch, label), values in rates.items():
        if batch not in tabled:
            note = f"partial: {len(values)} round{'s' if len(values) > 1 else ''}"
            rows.append(UpdateRow(batch, label, statistics.median(values), note))
    return rows


def _mode(label: str) -> str:
    return label.split(" (")[0].split(" ", 1)[1]


def _ratio(value: float | None, base: float | None) -> str:
    if value is None or not base:
        return ""
    return f"{value / base:.2f}x"


def update_section(rows: list[UpdateRow], status: str, labels: list[str]) -> list[str]:
    """Markdown lines: every expected contender per batch size, with both DDPG ratios.

    A contender the stage did not print (it failed or ran out of time) shows the stage's status.

    >>> lines = update_section([UpdateRow(64, "DDPGLoss eager", 100.0),
    ...                         UpdateRow(64, "CDPPLoss eager (float32)", 50.0)],
    ...                        "ok", ["CDPPLoss eager (float32)", "DDPGLoss eager", "TD3Loss eager"])
    >>> lines[2:]
    ['| 64 | CDPPLoss eager (float32) | 50.0 | 0.50x | 0.50x |', '| 64 | DDPGLoss eager | 100.0 | 1.00x | 1.00x |', '| 64 | TD3Loss eager | not in the output (stage: ok) | | |']
    """
    lines = [
        "| batch | contender | updates/s (median) | vs DDPGLoss eager | vs DDPGLoss, same mode |",
        "| --- | --- | --- | --- | --- |",
    ]
    batches = sorted({row.batch for row in rows}, reverse=True)
    if not batches:
        lines += [f"| - | {label} | {status} | | |" for label in labels]
        return lines
    for batch in batches:
        found = {row.label: row for row in rows if row.batch == batch}
        ddpg = {
            _mode(label): found[label].updates_per_s
            for label in found
            if label.startswith("DDPGLoss ")
        }
        for label in labels + [label for label in found if label not in labels]:
            row = found.get(label)
            if row is None:
                lines.append(f"| {batch} | {label} | not in the output (stage: {status}) | | |")
            elif row.updates_per_s is None:
                lines.append(f"| {batch} | {label} | {row.note} | | |")
            else:
                value = row.updates_per_s
                shown = f"{value:.1f}" + (f" ({row.note})" if row.note else "")
                lines.append(
                    f"| {batch} | {label} | {shown} | {_ratio(value, ddpg.get('eager'))} | "
                    f"{_ratio(value, ddpg.get(_mode(label)))} |"
                )
    return lines


@dataclass
class E2E:
    frames: int  # the last step logged
    fps: float | None  # median time/fps over the batches after warm-up
    batches: int  # how many batches the median is over


def e2e_fps(metrics_csv: Path, after_step: int) -> E2E:
    """Environment steps/s of a run: the median of its logged ``time/fps`` past ``after_step``.

    >>> import tempfile
    >>> path = Path(tempfile.mkdtemp()) / "metrics.csv"
    >>> _ = path.write_text("step,key,value\\n100,time/fps,900.0\\n200,time/fps,10.0\\n"
    ...                     "300,time/fps,400.0\\n400,time/fps,420.0\\n500,time/fps,410.0\\n")
    >>> e2e_fps(path, after_step=200)
    E2E(frames=500, fps=410.0, batches=3)
    """
    frames, values = 0, []
    if metrics_csv.is_file():
        with open(metrics_csv, newline="") as f:
            for row in csv.DictReader(f):
                try:
                    step = int(row["step"])
                except (KeyError, TypeError, ValueError):
                    continue
                frames = max(frames, step)
                if row.get("key") == "time/fps" and step > after_step:
                    try:
                        value = float(row["value"])
                    except (TypeError, ValueError):
                        continue
                    if math.isfinite(value):
                        values.append(value)
    return E2E(frames, statistics.median(values) if values else None, len(values))


def td3_verdict(text: str, status: str) -> str:
    """The check's last verdict line, or why there is none.

    >>> td3_verdict("update 1: ...\\nTD3 policy-delay check: PASS (compile on cpu): ok\\n", "ok")
    'PASS (compile on cpu): ok'
    >>> td3_verdict("Traceback ...", "TIMEOUT after 45 s")
    'FAIL: no verdict (stage: TIMEOUT after 45 s)'
    """
    marker = "TD3 policy-delay check: "
    lines = [line for line in text.splitlines() if line.startswith(marker)]
    if not lines:
        return f"FAIL: no verdict (stage: {status})"
    return lines[-1][len(marker) :]


def _read(path: Path, default: str = "") -> str:
    try:
        return path.read_text(errors="replace")
    except OSError:
        return default


def stage_status(work: Path, name: str) -> tuple[str, str]:
    """(status, seconds) of a stage; ``not run`` when gpu_check.sh never reached it."""
    status = _read(work / f"{name}.status").strip() or "not run"
    return status, _read(work / f"{name}.seconds").strip()


def report(work: Path, total_seconds: float | None, init_random_frames: int, skip: int) -> str:
    info = {}
    try:
        info = json.loads(_read(work / "info.json", "{}") or "{}")
    except json.JSONDecodeError:
        pass
    packages = info.get("packages", {})
    mode = info.get("mode", "?")
    lines = ["# GPU check", ""]
    lines += ["| | |", "| --- | --- |"]
    lines += [
        f"| mode | {'GPU' if mode == 'gpu' else 'dry run (CPU, tiny sizes)'} |",
        f"| device | {info.get('device', 'unknown (info stage did not finish)')} |",
        f"| torch | {info.get('torch', '?')}, CUDA {info.get('cuda', '?')} |",
        f"| python | {info.get('python', '?')} |",
        "| packages | " + ", ".join(f"{k} {v}" for k, v in packages.items()) + " |",
        f"| commit | {info.get('commit', 'unknown')} |",
        f"| date | {info.get('date', '?')} |",
        f"| total wall time | {f'{total_seconds:.0f} s' if total_seconds is not None else '?'} |",
        "",
        "## Stages",
        "",
        "| stage | what | status | seconds |",
        "| --- | --- | --- | --- |",
    ]
    for name, what in STAGES.items():
        status, seconds = stage_status(work, name)
        lines.append(f"| {name} | {what} | {status} | {seconds} |")

    status, _ = stage_status(work, "update")
    lines += ["", "## Update throughput", "", f"`{_read(work / 'update.cmd').strip()}`", ""]
    lines += update_section(parse_update_rows(_read(work / "update.out")), status, update_labels())

    lines += ["", "## End to end", "", f"`{_read(work / 'e2e.cmd').strip()}`", ""]
    left_out = f"the {init_random_frames} random warm-up frames"
    if skip:
        left_out += f", then {skip} frames of compiling and CUDA-graph capture"
    lines += [
        f"Env steps/s: the median of the logged `time/fps` over the batches after frame "
        f"{init_random_frames + skip} ({left_out} left out); a run stopped by its timeout "
        "reports the frames it reached.",
        "",
        "| algo | status | frames reached | wall s | env steps/s | batches in the median |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    fps = {}
    for algo in E2E_ALGOS:
        status, seconds = stage_status(work, f"e2e_{algo}")
        run = e2e_fps(work / f"e2e_{algo}" / "metrics.csv", init_random_frames + skip)
        fps[algo] = run.fps
        value = f"{run.fps:.1f}" if run.fps is not None else "no data"
        lines.append(f"| {algo} | {status} | {run.frames} | {seconds} | {value} | {run.batches} |")
    if fps["cdpp"] and fps["ddpg"]:
        ratio = fps["cdpp"] / fps["ddpg"]
        verdict = "met" if ratio >= E2E_GOAL else "NOT met"
        if mode != "gpu":
            verdict = "not judged: a dry run on a CPU"
        lines += ["", f"CDPP / DDPG end to end: **{ratio:.2f}x** (goal >= {E2E_GOAL}x: {verdict})"]
    else:
        lines += ["", "CDPP / DDPG end to end: not measured (a run has no data)"]

    status, _ = stage_status(work, "td3")
    lines += ["", "## TD3 policy delay under the compiled update", ""]
    lines += [f"`{_read(work / 'td3.cmd').strip()}`", ""]
    lines += [f"TD3 check: **{td3_verdict(_read(work / 'td3.out'), status)}**", ""]
    return "\n".join(lines)


def info(mode: str, commit: str) -> dict:
    """Device, versions, commit and date, for the report's header."""
    import importlib.metadata as metadata
    import platform
    from datetime import datetime, timezone

    import torch

    if torch.cuda.is_available():
        device = torch.cuda.get_device_name(0)
        major, minor = torch.cuda.get_device_capability(0)
        device += f" (compute capability {major}.{minor})"
    else:
        device = f"CPU: {platform.processor() or platform.machine()}, no CUDA"
    packages = {}
    for name in PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = "missing"
    return {
        "mode": mode,
        "device": device,
        "torch": torch.__version__,
        "cuda": torch.version.cuda or "none",
        "python": platform.python_version(),
        "packages": packages,
        "commit": commit,
        "date": f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC",
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p_info = sub.add_parser("info", help="device and versions as JSON on stdout")
    p_info.add_argument("--mode", choices=("gpu", "dry"), required=True)
    p_info.add_argument("--commit", default="unknown")
    p_info.add_argument("--out", type=Path, help="also write the JSON there")
    p_report = sub.add_parser("report", help="the markdown report of a gpu_check.sh run")
    p_report.add_argument("work", type=Path)
    p_report.add_argument("--out", type=Path, required=True)
    p_report.add_argument("--total-seconds", type=float)
    p_report.add_argument("--init-random-frames", type=int, required=True)
    p_report.add_argument("--skip-frames", type=int, default=0)
    args = parser.parse_args(argv)
    if args.command == "info":
        text = json.dumps(info(args.mode, args.commit), indent=1)
        if args.out is not None:
            args.out.write_text(text)
        print(text)
        return 0
    text = report(args.work, args.total_seconds, args.init_random_frames, args.skip_frames)
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
