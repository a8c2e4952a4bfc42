"""The learning-curve figure of a run, from its ``metrics.csv``."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["plot_learning_curve"]


def plot_learning_curve(
    metrics_csv: str | os.PathLike, out_png: str | os.PathLike, title: str = ""
) -> Path:
    """Plots ``eval/return`` (and ``train/return`` when present) against environment steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    df = pd.read_csv(metrics_csv)
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, style in (("train/return", {"alpha": 0.4}), ("eval/return", {"marker": "o"})):
        rows = df[df["key"] == key]
        if len(rows):
            ax.plot(rows["step"], rows["value"], label=key, **style)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend()
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png
