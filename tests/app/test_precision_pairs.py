"""benchmarks/precision_pairs.py: the paired per-seed float32 / bfloat16 table."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def pairs():
    spec = importlib.util.spec_from_file_location(
        "precision_pairs", ROOT / "benchmarks" / "precision_pairs.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _write_run(suite: Path, dtype: str, seed: int, returns: list[float], entropy: float) -> None:
    run = suite / dtype / "Pendulum-v1" / "cdpp_auto" / f"seed{seed}"
    run.mkdir(parents=True)
    rows = [(1000 * (i + 1), "eval/return", r) for i, r in enumerate(returns)]
    rows += [(1000 * (i + 1), "train/sampling_entropy", entropy) for i in range(len(returns))]
    pd.DataFrame(rows, columns=["step", "key", "value"]).to_csv(run / "metrics.csv", index=False)


def test_pairs_difference_per_seed_and_mean(tmp_path, pairs):
    # seed 0: bf16 scores 10 above fp32; seed 1: 20 above -> mean difference +15.
    _write_run(tmp_path, "float32", 0, [-900, -500, -300, -200, -100], 0.90)
    _write_run(tmp_path, "bfloat16", 0, [-890, -490, -290, -190, -90], 0.85)
    _write_run(tmp_path, "float32", 1, [-800, -400, -300, -200, -100], 0.80)
    _write_run(tmp_path, "bfloat16", 1, [-780, -380, -280, -180, -80], 0.80)
    text = pairs.main([str(tmp_path)])
    score = next(line for line in text.splitlines() if line.startswith("| score"))
    # Mean of the last 4 evals: fp32 -275 and -250, bf16 -265 and -230.
    assert "-275.0 / -265.0 / +10.0" in score
    assert "-250.0 / -230.0 / +20.0" in score
    assert "| +15.0 [" in score
    entropy = next(line for line in text.splitlines() if "sampling entropy, mean" in line)
    assert "0.900 / 0.850 / -0.050" in entropy and "0.800 / 0.800 / +0.000" in entropy
    assert "| -0.025 [" in entropy


def test_pairs_keep_only_runs_that_reached_frames(tmp_path, pairs):
    _write_run(tmp_path, "float32", 0, [-900, -500, -300, -200, -100], 0.9)
    _write_run(tmp_path, "bfloat16", 0, [-900, -500], 0.9)  # stopped at 2000 frames
    df = pairs.load_pairs(tmp_path, frames=5000)
    assert set(df["dtype"]) == {"float32"}
