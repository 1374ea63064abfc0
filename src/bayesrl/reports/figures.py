"""Thesis-style figures from a results summary."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; no display on the machines this runs on
import matplotlib.pyplot as plt

from bayesrl.utils import atomic_path


def plot_learning_curves(summary: Mapping[str, Any], path: Path | str) -> Path:
    """Interquartile-mean learning curve per algorithm with the IQM's stratified-bootstrap
    95% interval as a band (thesis figs. 5.4–5.8 plot means; :mod:`bayesrl.reports.statistics`
    says why the IQM). Summaries written before the IQM existed plot their mean.

    Args:
        summary: the ``summary.json`` content (``algorithms.<name>.curve`` points).
        path: where to write the PNG.
    """
    fig, ax = plt.subplots(figsize=(7.0, 4.5), dpi=110)
    for name, stats in summary["algorithms"].items():
        curve = stats["curve"]
        if not curve:
            continue
        x = [p["x"] for p in curve]
        centre = [p.get("iqm", p["mean"]) for p in curve]
        (line,) = ax.plot(x, centre, label=f"{name} ({len(stats['runs'])} runs)", lw=1.8)
        ax.fill_between(
            x,
            [p["ci95_low"] for p in curve],
            [p["ci95_high"] for p in curve],
            color=line.get_color(),
            alpha=0.18,
            lw=0,
        )
    config = summary.get("config", {})
    env = f" — {config['env']}" if "env" in config else ""
    ax.set_title(f"{summary['experiment']}{env}")
    ax.set_xlabel(summary["x_label"])
    iqm = any("iqm" in p for stats in summary["algorithms"].values() for p in stats["curve"])
    ax.set_ylabel(summary["value_label"] + (" (IQM, 95% CI)" if iqm else ""))
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(frameon=False, fontsize=8)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    return path
