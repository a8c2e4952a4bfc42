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


def _drop_losses(run_dir: Path, step: int) -> None:
    """The ``train/loss*`` rows of the batch at ``step`` gone from the run's ``metrics.csv``."""
    metrics = run_dir / "metrics.csv"
    rows = metrics.read_text().splitlines()
    kept = [r for r in rows if not (r.startswith(f"{step},") and ",train/loss" in r)]
    assert len(kept) < len(rows)
    metrics.write_text("\n".join(kept) + "\n")


def test_the_stop_and_refill_messages_are_the_apps(backfill):
    from torchrl_cdpp.app import resume
    from torchrl_cdpp.app.trainer import Trainer

    assert "stopping at frame {run.frames} with a " in inspect.getsource(Trainer.train)
    assert "refilling the replay buffer with the current policy until " in inspect.getsource(resume)
    stop = "SIGTERM: stopping at frame 400 with a checkpoint; continue with resume=/r"
    assert backfill.STOP_MESSAGE.search(stop).group(1) == "400"
    refill = (
        "note: no dump; refilling the replay buffer with the current policy until frame 500 before"
    )
    assert backfill.REFILL_MESSAGE.search(refill).group(1) == "500"


@pytest.mark.slow
def test_update_counts_agree_with_the_apps_own(tmp_path, backfill):
    # A real run's status.json counts its updates; the backfill, from metrics.csv, stdout.log and
    # the saved config alone, must count the same, and see what stops and refills changed.
    from .test_train_app import train

    run_dir, proc = train(tmp_path, "env=Pendulum-v1", "algo=ddpg", "optim.utd_ratio=0.5")
    assert proc.returncode == 0, proc.stderr[-3000:]
    own = read_status(run_dir)
    # 600 frames in batches of 100, learning after 200: four batches of 50 updates.
    assert own.status == "finished" and own.updates == own.expected_updates == 200
    (run_dir / STATUS_FILE).unlink()
    backfill.main([str(run_dir)])
    assert read_status(run_dir) == ("finished", 600, 200, 200, None)

    cfg = backfill.saved_config(run_dir)

    def count(log: str = "") -> tuple:
        return backfill.counted_updates(cfg, backfill._Metrics(run_dir), log)

    # Half an update per frame of a batch of 100 is 50 per batch, exact; 0.015 is not (1.5).
    fractional = {**cfg, "optim": {**cfg["optim"], "utd_ratio": 0.015}}
    assert backfill.counted_updates(fractional, backfill._Metrics(run_dir), "") == (None, None)
    # A run that ended at a stop after its batch's loss rows: what it carried was never made.
    assert count("SIGTERM: stopping at frame 600 with a checkpoint") == (None, None)

    # The batch at 400 without loss rows: a stop there carried its updates to the next batch...
    _drop_losses(run_dir, 400)
    assert count() == (150, 200)
    assert count("SIGTERM: stopping at frame 400 with a checkpoint") == (200, 200)
    # ... but not when it fell inside a refill that a resume at 300 began (learning from 500).
    _drop_losses(run_dir, 500)
    refill = (
        "SIGTERM: stopping at frame 300 with a checkpoint\n"
        "note: no dump; refilling the replay buffer with the current policy until frame 500\n"
        "SIGTERM: stopping at frame 400 with a checkpoint\n"
    )
    assert count(refill) == (100, 200)
    assert count(refill.replace("frame 500", "frame 300")) == (150, 200)

    # An earlier backfill's file (no counts) gets them, to its own frames; its other fields stay.
    (run_dir / STATUS_FILE).write_text(
        json.dumps(
            {
                "status": "stopped",
                "frames": 500,
                "updates": None,
                "expected_updates": None,
                "reason": "SIGTERM",
            }
        )
    )
    assert run_dir in backfill.main([str(run_dir)])
    assert read_status(run_dir) == ("stopped", 500, 100, 150, "SIGTERM")
    assert backfill.main([str(run_dir)]) == {}  # counted: left alone from now on
