"""PNG figures of the pairing stage: the confidence histogram and one warping path."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from umibridge.plotting import pyplot, save_png


def plot_confidence_histogram(path: Path, confidences: list[float], threshold: float) -> str:
    """Histogram of the confidence of every assigned candidate, with the acceptance threshold."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.hist(np.asarray(confidences, dtype=float), bins=np.linspace(0, 1, 26), color="#4472c4", edgecolor="white")
    ax.axvline(threshold, color="#c00000", linestyle="--", label=f"threshold {threshold:.2f}")
    ax.set_xlabel("confidence")
    ax.set_ylabel("assigned candidates")
    ax.set_title(f"ego-UMI match confidence (n={len(confidences)})")
    ax.legend(loc="upper left")
    return save_png(fig, path)


def plot_alignment(path: Path, cost: np.ndarray, warp_path: np.ndarray, title: str) -> str:
    """One DTW warping path drawn over its cost matrix."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 4.2))
    im = ax.imshow(cost, origin="lower", aspect="auto", cmap="viridis")
    ax.plot(warp_path[:, 1], warp_path[:, 0], color="white", linewidth=1.2)
    ax.set_xlabel("UMI step")
    ax.set_ylabel("ego step")
    ax.set_title(title, fontsize=8)
    fig.colorbar(im, ax=ax, label="squared distance")
    return save_png(fig, path)
