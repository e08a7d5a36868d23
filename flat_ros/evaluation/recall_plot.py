"""The PNG of the rotation-robustness benchmark: registration recall against the angle of the ground-truth rotation.

Drawn on a ``matplotlib.figure.Figure`` and saved with the Agg renderer (no pyplot, no display), one line per method
through the centres of the angle bins; an empty bin leaves a gap.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

from matplotlib.figure import Figure

from flat_ros.evaluation.metrics import BinRecall


def plot_recall_by_angle(bins_by_method: Mapping[str, Sequence[BinRecall]], path: str | Path, title: str) -> Path:
    """Write the recall of each method per angle bin to ``path`` (PNG) and return the path."""
    if not bins_by_method:
        raise ValueError("no method to plot")
    figure = Figure(figsize=(7, 4.5))
    axes = figure.subplots()
    edges: list[float] = []
    for method, bins in bins_by_method.items():
        centres = [(b.low + b.high) / 2 for b in bins]
        recalls = [float("nan") if b.recall is None else 100 * b.recall for b in bins]
        axes.plot(centres, recalls, "o-", label=method)
        edges = sorted({*edges, *(b.low for b in bins), *(b.high for b in bins)})
    for edge in edges:
        axes.axvline(edge, color="0.85", linewidth=0.8, zorder=0)
    axes.set_xlim(edges[0], edges[-1])
    axes.set_ylim(-3, 103)
    axes.set_xlabel("angle of the ground-truth rotation (deg; bins between the grey lines)")
    axes.set_ylabel("registration recall (%)")
    axes.set_title(title)
    axes.legend(loc="lower left")
    path = Path(path)
    figure.savefig(path, dpi=110, bbox_inches="tight")
    return path
