"""Paired per-seed differences between ``algo.mc_dtype=bfloat16`` and ``float32`` runs.

Reads a suite written by ``benchmarks/precision_equivalence.sh`` (``<suite>/float32/`` and
``<suite>/bfloat16/``, each a run_suite.py results tree) and prints one markdown table per task:
for every seed the float32 and bfloat16 values of each quantity and their difference
(bfloat16 minus float32), then the mean difference over seeds with a 95% t interval, next to
the spread between float32 seeds (the scale a difference should be read against: two runs of
the same seed part ways at the first rounding difference, so a pair differs about as much as
two seeds do once training has moved on).

    python benchmarks/precision_pairs.py benchmarks/results/precision_pendulum15k
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from torchrl_cdpp.analysis.loading import load_suite
from torchrl_cdpp.analysis.report import markdown_table
from torchrl_cdpp.analysis.statistics import run_scores

DTYPES = ("float32", "bfloat16")
#: (metrics key, label, what to take of its curve): the quantities compared per seed.
QUANTITIES = (
    ("eval/return", "score (mean of last 4 evals)", "score"),
    ("eval/return", "mean eval return over the run", "mean"),
    ("train/sampling_entropy", "sampling entropy, mean over the run", "mean"),
    ("train/sampling_entropy", "sampling entropy, last 20% of steps", "tail"),
    ("train/mellowmax_entropy", "Mellowmax entropy, mean over the run", "mean"),
    ("train/mellowmax_entropy", "Mellowmax entropy, last 20% of steps", "tail"),
    ("train/kl_term", "kl_term, mean over the run", "mean"),
)


def load_pairs(suite: Path, frames: int | None = None) -> pd.DataFrame:
    """Both precisions' runs as one DataFrame with a ``dtype`` column (complete runs only)."""
    parts = []
    for dtype in DTYPES:
        df = load_suite(suite / dtype)
        if frames is not None:
            last = df[df["key"] == "eval/return"].groupby(["task", "seed"])["step"].max()
            done = [run for run, step in last.items() if step >= frames]
            df = df[df.set_index(["task", "seed"]).index.isin(done)]
        parts.append(df.assign(dtype=dtype))
    return pd.concat(parts, ignore_index=True)


def per_run(df: pd.DataFrame, key: str, how: str) -> pd.Series:
    """One value per (dtype, seed) of ``key``'s curve: ``score``, ``mean`` or ``tail``."""
    rows = df[df["key"] == key]
    if how == "score":
        out = {}
        for dtype, part in rows.groupby("dtype"):
            for (_, seed), value in run_scores(part.assign(algo="run")).items():
                out[(dtype, seed)] = value
        return pd.Series(out)
    if how == "tail":
        cut = rows.groupby(["dtype", "seed"])["step"].transform("max") * 0.8
        rows = rows[rows["step"] >= cut]
    return rows.groupby(["dtype", "seed"])["value"].mean()


def pair_table(df: pd.DataFrame) -> str:
    """Markdown: per seed float32 / bfloat16 / difference, mean difference with its t CI."""
    seeds = sorted(df["seed"].unique())
    header = ["quantity", *[f"seed {s}: fp32 / bf16 / diff" for s in seeds]]
    header += ["mean diff [95% t CI]", "fp32 between-seed std"]
    rows = []
    for key, label, how in QUANTITIES:
        values = per_run(df, key, how)
        if values.empty:
            continue
        cells, diffs = [label], []
        for seed in seeds:
            a, b = values.get(("float32", seed)), values.get(("bfloat16", seed))
            if a is None or b is None:
                cells.append("-")
                continue
            diffs.append(b - a)
            cells.append(f"{_num(a)} / {_num(b)} / {_num(b - a, signed=True)}")
        cells.append(_mean_ci(np.array(diffs)))
        fp32 = np.array([values[("float32", s)] for s in seeds if ("float32", s) in values])
        cells.append(_num(fp32.std(ddof=1)) if len(fp32) > 1 else "-")
        rows.append(cells)
    return markdown_table(header, rows)


def _mean_ci(diffs: np.ndarray) -> str:
    if len(diffs) == 0:
        return "-"
    mean = diffs.mean()
    if len(diffs) < 2 or np.ptp(diffs) == 0:
        return _num(mean, signed=True)
    half = stats.t.ppf(0.975, len(diffs) - 1) * diffs.std(ddof=1) / np.sqrt(len(diffs))
    scale = max(abs(mean), half)
    low, high = (_num(v, signed=True, scale=scale) for v in (mean - half, mean + half))
    return f"{_num(mean, signed=True, scale=scale)} [{low}, {high}]"


def _num(value: float, signed: bool = False, scale: float | None = None) -> str:
    """One decimal for values of 10 and more (returns), three below (entropies)."""
    digits = 1 if abs(value if scale is None else scale) >= 10 else 3
    return f"{value:+.{digits}f}" if signed else f"{value:.{digits}f}"


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("suite", type=Path)
    parser.add_argument("--frames", type=int, default=None, help="only runs that reached it")
    args = parser.parse_args(argv)
    df = load_pairs(args.suite, args.frames)
    out = []
    for task, part in df.groupby("task"):
        out.append(f"### {task}\n\n{pair_table(part)}\n")
    text = "\n".join(out)
    print(text)
    return text


if __name__ == "__main__":
    main()
