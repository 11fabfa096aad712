"""PNG figure of the activity filter: the per-arm displacement histogram."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from umibridge.plotting import pyplot, save_png


def plot_activity_histogram(path: Path, displacements: list[float], threshold: float, delta_s: float) -> str:
    """Histogram of per-arm mean displacement over the LAM interval (log x), with the threshold."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.2))
    values = np.maximum(np.asarray(displacements, dtype=float), 1e-6)
    bins = (
        np.logspace(np.log10(values.min()) - 0.1, np.log10(max(values.max(), threshold)) + 0.1, 30)
        if len(values)
        else 10
    )
    ax.hist(values, bins=bins, color="#70ad47", edgecolor="white")
    ax.set_xscale("log")
    ax.axvline(threshold, color="#c00000", linestyle="--", label=f"threshold {threshold:g} m")
    ax.set_xlabel(f"mean translational displacement over {delta_s:g} s (m)")
    ax.set_ylabel("arm trajectories")
    ax.legend()
    return save_png(fig, path)
