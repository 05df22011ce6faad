"""Shared pieces of the PNGs (training curves of `cha train ...`, benchmark plots): a headless
figure that saves itself and running means of per-step losses."""
from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np


def pyplot():
    """matplotlib.pyplot on the headless Agg backend (imported on first use: it is slow to import)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


@contextmanager
def saved_figure(path: str | Path, rows: int = 1, columns: int = 1, dpi: int = 110, **subplots) -> Iterator:
    """Yields (figure, axes) of plt.subplots(rows, columns, **subplots); on exit lays it out and
    writes the PNG `path` (folders created). The figure is closed either way."""
    plt = pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure, axes = plt.subplots(rows, columns, **subplots)
    try:
        yield figure, axes
        figure.tight_layout()
        figure.savefig(path, dpi=dpi)
    finally:
        plt.close(figure)


@contextmanager
def loss_axes(path: str | Path, title: str, ylabel: str, legend_loc: str = "best") -> Iterator:
    """Yields the axis of an 8×4.5 in figure; on exit labels it, adds the legend and writes `path`
    (folders created)."""
    with saved_figure(path, figsize=(8, 4.5)) as (_, axis):
        yield axis
        axis.set_xlabel("step")
        axis.set_ylabel(ylabel)
        axis.set_title(title)
        axis.legend(loc=legend_loc)


def plot_running_mean(axis, steps: np.ndarray, values: np.ndarray, label: str, max_window: int = 100,
                      raw: bool = True, **style) -> None:
    """Per-step values (grey, if `raw`) and their running mean over min(max_window, n / 10) steps;
    steps, values (n,)."""
    steps, values = np.asarray(steps), np.asarray(values, dtype=float)
    if raw:
        axis.plot(steps, values, color="0.75", linewidth=0.6, label=f"{label} per step")
    window = max(1, min(max_window, len(values) // 10))
    if len(values) >= window > 0:
        mean = np.convolve(values, np.ones(window) / window, mode="valid")
        axis.plot(steps[window - 1:], mean, label=f"{label} (mean of {window})", **style)
