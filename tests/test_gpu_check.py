"""benchmarks/gpu_check.sh: its report helpers, the TD3 policy-delay verdict,
update_speed.py's CPU rows, and the script's dry run and failure reporting end to end."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from builders import compile_with_backend

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"


def load(name: str):
    """A benchmarks/ script as a module (they import each other by bare name)."""
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


table = load("gpu_check_table")


def cells(line: str) -> list[str]:
    """The cells of a markdown table row."""
    return [cell.strip() for cell in line.strip().strip("|").split("|")]


#: The legacy rows of update_speed.py (no --all-modes), in order: what docs/PERFORMANCE.md has.
LEGACY_ROWS = [
    "CDPPLoss eager (float32)",
    "CDPPLoss compiled (float32)",
    "CDPPLoss eager (bfloat16)",
    "CDPPLoss compiled (bfloat16)",
    "DDPGLoss eager",
    "DDPGLoss compiled",
    "TD3Loss eager",
]


# --- the report's helpers (standard library only) ---------------------------------------------


@pytest.mark.parametrize("name", ["gpu_check_table", "td3_cudagraph_check", "update_speed"])
def test_doctests_of_the_scripts(name):
    import doctest

    result = doctest.testmod(load(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0 and result.attempted > 0


def test_update_labels_are_update_speeds_all_modes_contenders():
    update_speed = load("update_speed")
    names = [name for name, *_ in update_speed.all_mode_contenders(["float32", "bfloat16"])]
    assert names == table.update_labels() and len(names) == 12
    assert {update_speed.mode_of(name) for name in names} == set(table.MODES)


def test_parse_update_rows_reads_numbers_and_notes():
    text = "\n".join(
        [
            "float32 matmul peak (2048^3): 80.0 GFLOP/s",
            "| batch | contender | updates/s (median) | min | max | GFLOP/update | GFLOP/s | % |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |",
            "| 64 | CDPPLoss eager (float32) | 50.5 | 49.0 | 51.0 | 0.617 | 31.2 | 38% |",
            "| 64 | DDPGLoss eager | 101.0 | 99.0 | 102.0 | 0.090 | 9.1 | 11% |",
            "| 64 | DDPGLoss compiled | skipped (--no-compile) | | | | | |",
            "| 64 | ratios | CDPPLoss eager (float32) / DDPGLoss eager = 0.50x | | | | | |",
        ]
    )
    rows = table.parse_update_rows(text)
    assert [(r.label, r.updates_per_s, r.note) for r in rows] == [
        ("CDPPLoss eager (float32)", 50.5, ""),
        ("DDPGLoss eager", 101.0, ""),
        ("DDPGLoss compiled", None, "skipped (--no-compile)"),
    ]


def test_parse_update_rows_falls_back_on_the_per_round_rates():
    text = "\n".join(
        [
            "rate | 64 | 1 | DDPGLoss eager | 100.0",  # batch 64 finished: its table wins
            "| 64 | DDPGLoss eager | 101.0 | 99.0 | 102.0 | 0.090 | 9.1 | 11% |",
            "rate | 256 | 1 | DDPGLoss eager | 80.0",  # batch 256 stopped after two rounds
            "rate | 256 | 1 | CDPPLoss eager (float32) | 20.0",
            "rate | 256 | 2 | DDPGLoss eager | 90.0",
        ]
    )
    rows = {(r.batch, r.label): r for r in table.parse_update_rows(text)}
    assert rows[64, "DDPGLoss eager"].updates_per_s == 101.0 and not rows[64, "DDPGLoss eager"].note
    assert rows[256, "DDPGLoss eager"] == table.UpdateRow(
        256, "DDPGLoss eager", 85.0, "partial: 2 rounds"
    )
    line = table.update_section(list(rows.values()), "TIMEOUT", ["CDPPLoss eager (float32)"])
    assert "| 256 | CDPPLoss eager (float32) | 20.0 (partial: 1 round) | 0.24x | 0.24x |" in line


def test_update_section_pairs_modes_and_fills_missing_rows():
    rows = [
        table.UpdateRow(256, "DDPGLoss eager", 200.0),
        table.UpdateRow(256, "DDPGLoss compiled", 400.0),
        table.UpdateRow(256, "CDPPLoss compiled (float32)", 300.0),
        table.UpdateRow(256, "TD3Loss compiled+cudagraphs", None, "skipped (CPU)"),
    ]
    lines = table.update_section(rows, "TIMEOUT after 90 s", table.update_labels())
    by_label = {line.split(" | ")[1]: line for line in lines[2:]}
    assert len(by_label) == 12
    # Against DDPG eager, and compiled against compiled.
    assert by_label["CDPPLoss compiled (float32)"].endswith("| 300.0 | 1.50x | 0.75x |")
    assert "skipped (CPU)" in by_label["TD3Loss compiled+cudagraphs"]
    assert "not in the output (stage: TIMEOUT after 90 s)" in by_label["TD3Loss eager"]
    # No rows at all: every label carries the stage's status.
    lines = table.update_section([], "FAILED (exit 1)", table.update_labels())
    assert sum("FAILED (exit 1)" in line for line in lines) == 12


def test_e2e_fps_skips_warm_up_and_survives_partial_or_missing_files(tmp_path):
    csv = tmp_path / "metrics.csv"
    csv.write_text(
        "step,key,value\n"
        "100,time/fps,5000.0\n"  # random warm-up frames
        "200,time/fps,4.0\n"  # the batch that compiled
        "200,train/loss_value,1.5\n"
        "300,time/fps,500.0\n"
        "400,time/fps,520.0\n"
        "500,time/fps,nan\n"  # left out: nan would make the median arbitrary
    )
    assert table.e2e_fps(csv, after_step=200) == table.E2E(500, 510.0, 2)
    assert table.e2e_fps(tmp_path / "absent.csv", 0) == table.E2E(0, None, 0)


def test_td3_verdict():
    assert table.td3_verdict("x\nTD3 policy-delay check: FAIL (a): b\n", "FAILED (exit 1)") == (
        "FAIL (a): b"
    )
    assert table.td3_verdict("", "not run").startswith("FAIL: no verdict")


def _fake_work(work: Path, mode: str) -> None:
    info = {"mode": mode, "device": "NVIDIA H100 80GB HBM3", "torch": "2.11.0", "cuda": "13.0"}
    info |= {"python": "3.12.3", "packages": {"torchrl": "0.15.0"}, "commit": "abc1234"}
    (work / "info.json").write_text(json.dumps(info))
    for name in table.STAGES:
        (work / f"{name}.status").write_text("ok\n")
        (work / f"{name}.seconds").write_text("10\n")
    (work / "update.status").write_text("TIMEOUT after 100 s\n")
    (work / "update.out").write_text(
        "| 256 | DDPGLoss eager | 200.0 | 1 | 1 | 0.3 | 1 | 1% |\n"
        "| 256 | CDPPLoss eager (float32) | 100.0 | 1 | 1 | 2.6 | 1 | 1% |\n"
    )
    (work / "td3.out").write_text("TD3 policy-delay check: FAIL (compile + CUDA graphs): x\n")
    for algo, fps in (("cdpp", 460.0), ("ddpg", 500.0)):
        (work / f"e2e_{algo}").mkdir()
        rows = "".join(f"{step},time/fps,{fps}\n" for step in range(1100, 2100, 100))
        (work / f"e2e_{algo}" / "metrics.csv").write_text("step,key,value\n" + rows)


def test_report_from_stage_outputs(tmp_path):
    _fake_work(tmp_path, "gpu")
    out = tmp_path / "gpu_check.md"
    assert (
        table.main(
            ["report", str(tmp_path), "--out", str(out), "--total-seconds", "250"]
            + ["--init-random-frames", "1000", "--skip-frames", "200"]
        )
        == 0
    )
    text = out.read_text()
    assert "| device | NVIDIA H100 80GB HBM3 |" in text and "| total wall time | 250 s |" in text
    assert all(label in text for label in table.update_labels())
    assert "not in the output (stage: TIMEOUT after 100 s)" in text
    assert "| cdpp | ok | 2000 | 10 | 460.0 | 8 |" in text
    assert "CDPP / DDPG end to end: **0.92x** (goal >= 0.9x: met)" in text
    assert "TD3 check: **FAIL (compile + CUDA graphs): x**" in text


def test_report_without_any_stage_output(tmp_path):
    out = tmp_path / "gpu_check.md"
    table.main(["report", str(tmp_path), "--out", str(out), "--init-random-frames", "0"])
    text = out.read_text()
    assert "unknown (info stage did not finish)" in text
    assert "not measured (a run has no data)" in text and "no verdict (stage: not run)" in text


# --- the TD3 check's verdict -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("actor", "targets", "ok"),
    [
        ([False, True] * 6, [False, True] * 6, True),  # on updates 2, 4, ...
        ([True, False] * 6, [True, False] * 6, True),  # on updates 1, 3, ... (another split)
        ([False] * 4 + [True] * 8, [False] * 4 + [True] * 8, False),  # frozen at a capture
        ([False] * 12, [False] * 12, False),
        ([False, True] * 6, [True] * 12, False),  # targets every update
    ],
)
def test_td3_judge(actor, targets, ok):
    check = load("td3_cudagraph_check")
    verdict, summary = check.judge({"critic": [True] * 12, "actor": actor, "targets": targets}, 2)
    assert verdict is ok, summary


def test_td3_judge_wants_the_critic_every_update():
    check = load("td3_cudagraph_check")
    pattern = {"critic": [True] * 11 + [False], "actor": [False, True] * 6}
    verdict, summary = check.judge(pattern | {"targets": pattern["actor"]}, 2)
    assert not verdict and "critic moved on 11/12" in summary


# --- update_speed.py: the CPU rows are those of before --device and --all-modes ----------------


def test_update_speed_legacy_contenders_unchanged():
    update_speed = load("update_speed")
    rows = update_speed.contenders(["float32", "bfloat16"], no_compile=False)
    assert [name for name, *_ in rows] == LEGACY_ROWS
    assert [name for name, *_ in update_speed.contenders(["float32"], True)] == [
        "CDPPLoss eager (float32)",
        "DDPGLoss eager",
        "TD3Loss eager",
    ]
    assert update_speed.eager_name("CDPPLoss compiled (float32)") == "CDPPLoss eager (float32)"


@pytest.mark.slow  # runs the benchmark in a subprocess (eager rows): ~9 s
def test_update_speed_cpu_run_prints_the_legacy_rows():
    args = ["--device", "cpu", "--no-compile", "--batch-sizes", "8", "--rounds", "1"]
    args += ["--seconds", "0.05", "--mc-dtypes", "float32", "--threads", "1"]
    proc = subprocess.run(
        [sys.executable, str(BENCH / "update_speed.py"), *args],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("machine: ") and lines[1].startswith("CPU flags: ")
    assert not any(line.startswith("device: ") for line in lines)  # the GPU line: CUDA only
    rows = [line.split(" | ")[1] for line in lines if re.match(r"\| 8 \| ", line)]
    assert rows == ["CDPPLoss eager (float32)", "DDPGLoss eager", "TD3Loss eager", "ratios"]
    assert "| 8 | ratios | CDPPLoss eager (float32) / DDPGLoss eager = " in proc.stdout
    assert "skipped" not in proc.stdout and "latency per environment step" in proc.stdout


@pytest.mark.slow
def test_update_speed_cudagraph_contender_runs_as_a_plain_call_without_cuda(monkeypatch):
    # Without CUDA, CudaGraphModule calls the compiled function directly: the tensor-only update
    # and its wiring run, and move the networks, as they will under a graph on a GPU. The wiring
    # is what is tested, so Dynamo and AOTAutograd trace it but Inductor generates no code (its
    # cold code generation of a whole DDPG step cost about a minute of CI; Inductor's rows are
    # the GPU check's own, and compiled == eager is tests/app/test_update.py's).
    import warnings

    import torch

    compile_with_backend(monkeypatch, "aot_eager")
    update_speed = load("update_speed")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fns = update_speed.make_mode_updates("ddpg", 4, 8, ["compiled", "compiled+cudagraphs"])
    batch = update_speed.make_batch(8, 0)
    first = fns["compiled"](batch)
    second = fns["compiled+cudagraphs"](batch)
    assert torch.isfinite(first) and torch.isfinite(second) and first != second
    assert "td_error" not in batch.keys()  # the batch is rebuilt inside the compiled update


# --- the script itself -------------------------------------------------------------------------


def run_script(tmp_path: Path, *args: str, timeout: int) -> tuple[subprocess.CompletedProcess, str]:
    out = tmp_path / "out"
    env = {**os.environ, "OUT": str(out), "PYTHON": sys.executable, "OMP_NUM_THREADS": "1"}
    env["TMPDIR"] = str(tmp_path)
    proc = subprocess.run(
        ["bash", str(BENCH / "gpu_check.sh"), *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    report = out / "gpu_check.md"
    assert report.is_file(), proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc, report.read_text()


def test_gpu_check_help():
    proc = subprocess.run(
        ["bash", str(BENCH / "gpu_check.sh"), "--help"], capture_output=True, text=True
    )
    assert proc.returncode == 0 and "--dry" in proc.stdout and "set -euo" not in proc.stdout
    proc = subprocess.run(
        ["bash", str(BENCH / "gpu_check.sh"), "--bogus"], capture_output=True, text=True
    )
    assert proc.returncode == 2


@pytest.mark.slow
def test_gpu_check_dry_run(tmp_path):
    proc, text = run_script(tmp_path, "--dry", timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:]
    assert "| mode | dry run (CPU, tiny sizes) |" in text
    update_rows = {line.split(" | ")[1]: line for line in text.splitlines() if "Loss " in line}
    assert set(table.update_labels()) <= set(update_rows)
    for label in table.update_labels():
        row = update_rows[label]
        if "cudagraphs" in label:
            assert "skipped (CPU)" in row, row
        elif "compiled" in label:
            assert "skipped (--no-compile)" in row, row
        else:  # eager rows are measured, with both ratios
            value = row.split(" | ")[2]
            assert float(value) > 0 and row.endswith("x |"), row
    for algo in ("cdpp", "ddpg"):
        row = next(line for line in text.splitlines() if line.startswith(f"| {algo} | ok | 400 |"))
        assert float(row.split(" | ")[4]) > 0, row
    assert "CDPP / DDPG end to end: **" in text and "not judged: a dry run" in text
    assert "TD3 check: **PASS (compile with aot_eager on cpu)" in text
    assert (tmp_path / "out" / "gpu_check.log").is_file()
    assert (tmp_path / "out" / "e2e_cdpp_metrics.csv").is_file()
    assert not list(tmp_path.glob("gpu_check.*"))  # the scratch folder is removed


@pytest.mark.slow
def test_gpu_check_without_a_gpu_reports_every_failed_stage(tmp_path):
    # GPU mode on a CPU machine: each stage fails on its own, and the report still comes out.
    proc, text = run_script(tmp_path, timeout=600)
    assert proc.returncode == 1
    stages = {cells(line)[0]: line for line in text.splitlines() if line.startswith("| ")}
    for name in ("td3", "e2e_cdpp", "e2e_ddpg", "update"):
        assert "FAILED (exit" in stages[name], stages[name]
    assert sum("FAILED (exit" in line for line in text.splitlines() if "Loss " in line) == 12
    assert "TD3 check: **FAIL" in text and "not measured (a run has no data)" in text
