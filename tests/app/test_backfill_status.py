"""benchmarks/backfill_status.py: status.json for runs written before the app wrote it."""

from __future__ import annotations

import importlib.util
import inspect
import json
from pathlib import Path

import pytest

from torchrl_cdpp.analysis.loading import STATUS_FILE, read_status

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def backfill():
    spec = importlib.util.spec_from_file_location(
        "backfill_status", ROOT / "benchmarks" / "backfill_status.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run(suite: Path, name: str, last_eval: int, total: int = 20_000) -> Path:
    run = suite / "Pendulum-v1" / name / "seed0"
    run.mkdir(parents=True)
    (run / "config.yaml").write_text(f"collector:\n  total_frames: {total}\n")
    rows = ["step,key,value"]
    rows += [f"{step},eval/return,-200.0" for step in range(5000, last_eval + 1, 5000)]
    rows.append(f"{last_eval + 300},train/loss_value,1.5")  # a later row than the evaluation
    (run / "metrics.csv").write_text("\n".join(rows) + "\n")
    return run


def test_each_outcome_is_read_from_what_the_run_left(tmp_path, backfill):
    finished = _run(tmp_path, "finished", 20_000)
    stopped = _run(tmp_path, "stopped", 10_000)
    diverged = _run(tmp_path, "diverged", 10_000)
    message = (
        "train/loss_value is not finite at frame 10300 (a diagnostic checkpoint is in "
        ".../checkpoints/nonfinite.pt; consider ...)"
    )
    (diverged / "stdout.log").write_text(f"frames=10000 eval/return=-200.0\nerror: {message}\n")
    marked = _run(tmp_path, "marked", 5_000)
    (marked / "checkpoints").mkdir()
    (marked / "checkpoints" / "nonfinite.pt").write_bytes(b"")
    own = _run(tmp_path, "own", 10_000)
    (own / STATUS_FILE).write_text(json.dumps({"status": "running", "frames": 10_300}))

    written = backfill.main([str(tmp_path)])
    assert own not in written and read_status(own).status == "running"  # the app's file wins
    expected = {
        finished: ("finished", 20_300, None),
        stopped: ("stopped", 10_300, None),
        diverged: ("diverged", 10_300, message),
        marked: ("diverged", 5_300, "checkpoints/nonfinite.pt"),
    }
    for run, (status, frames, reason) in expected.items():
        assert read_status(run) == (status, frames, None, None, reason)
    assert backfill.main([str(tmp_path)]) == {}  # once: nothing left to write


def test_the_nonfinite_message_is_the_apps(backfill):
    from torchrl_cdpp.app.trainer import Trainer

    source = inspect.getsource(Trainer.check_finite)
    assert "{bad} is not finite at frame {self.run.frames}" in source
    assert backfill.NONFINITE_MESSAGE.search("train/loss_value is not finite at frame 21300")
    assert backfill.NONFINITE_CHECKPOINT.name in source


def test_every_run_of_a_published_suite_has_a_status(backfill):
    # The published suites' runs predate the app's status.json: the backfill gave each one, so
    # that their summaries rest on it (tests/app/test_results_page.py regenerates them).
    results = ROOT / "benchmarks" / "results"
    suites = [path.parents[1] for path in results.glob("*/analysis/summary.md")]
    runs = [run for suite in suites for run in backfill.run_dirs(suite)]
    assert len(runs) > 90
    missing = [str(run.relative_to(ROOT)) for run in runs if read_status(run) is None]
    assert not missing, (
        f"no status.json in {len(missing)} runs, e.g. {missing[:3]}: run `python benchmarks/backfill_status.py` on their suites"
    )


@pytest.mark.slow
def test_update_counts_agree_with_the_apps_own(tmp_path, backfill):
    # A real run's status.json counts its updates; the backfill, from metrics.csv and the saved
    # config alone, must count the same, and see the batches a refill left without updates.
    from .test_train_app import train

    run_dir, proc = train(tmp_path, "env=Pendulum-v1", "algo=ddpg", "optim.utd_ratio=0.5")
    assert proc.returncode == 0, proc.stderr[-3000:]
    own = read_status(run_dir)
    assert own.status == "finished" and own.updates == own.expected_updates == 200
    (run_dir / STATUS_FILE).unlink()
    backfill.main([str(run_dir)])
    assert read_status(run_dir) == ("finished", 600, 200, 200, None)

    # One learned-from batch's rows gone, as after a resume that refilled the buffer.
    metrics = run_dir / "metrics.csv"
    rows = metrics.read_text().splitlines()
    kept = [r for r in rows if not (r.startswith("500,") and ",train/loss" in r)]
    assert len(kept) < len(rows)
    metrics.write_text("\n".join(kept) + "\n")
    (run_dir / STATUS_FILE).unlink()
    backfill.main([str(run_dir)])
    assert read_status(run_dir) == ("finished", 600, 150, 200, None)

    # An earlier backfill's file (no counts) gets them; its other fields stay.
    (run_dir / STATUS_FILE).write_text(
        json.dumps(
            {
                "status": "stopped",
                "frames": 550,
                "updates": None,
                "expected_updates": None,
                "reason": "SIGTERM",
            }
        )
    )
    assert run_dir in backfill.main([str(run_dir)])
    assert read_status(run_dir) == ("stopped", 550, 150, 200, "SIGTERM")
    assert backfill.main([str(run_dir)]) == {}  # counted: left alone from now on

    # Half an update per frame of a batch of 100 is 50 per batch, exact; 0.015 is not (1.5).
    cfg = backfill.saved_config(run_dir)
    cfg["optim"]["utd_ratio"] = 0.015
    assert backfill.counted_updates(cfg, backfill._Metrics(run_dir)) == (None, None)
