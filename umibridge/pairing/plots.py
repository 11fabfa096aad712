"""PNG figures of the pairing and activity stages (matplotlib, Agg backend, atomic writes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from umibridge.io import atomic_path


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> str:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    _figure().close(fig)
    return str(path)


def plot_confidence_histogram(path: Path, confidences: list[float], threshold: float) -> str:
    """Histogram of the confidence of every assigned candidate, with the acceptance threshold."""
    plt = _figure()
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.hist(np.asarray(confidences, dtype=float), bins=np.linspace(0, 1, 26), color="#4472c4", edgecolor="white")
    ax.axvline(threshold, color="#c00000", linestyle="--", label=f"threshold {threshold:.2f}")
    ax.set_xlabel("confidence")
    ax.set_ylabel("assigned candidates")
    ax.set_title(f"ego-UMI match confidence (n={len(confidences)})")
    ax.legend(loc="upper left")
    return _save(fig, Path(path))


def plot_alignment(path: Path, cost: np.ndarray, warp_path: np.ndarray, title: str) -> str:
    """One DTW warping path drawn over its cost matrix."""
    plt = _figure()
    fig, ax = plt.subplots(figsize=(5, 4.2))
    im = ax.imshow(cost, origin="lower", aspect="auto", cmap="viridis")
    ax.plot(warp_path[:, 1], warp_path[:, 0], color="white", linewidth=1.2)
    ax.set_xlabel("UMI step")
    ax.set_ylabel("ego step")
    ax.set_title(title, fontsize=8)
    fig.colorbar(im, ax=ax, label="squared distance")
    return _save(fig, Path(path))


def plot_activity_histogram(path: Path, displacements: list[float], threshold: float, delta_s: float) -> str:
    """Histogram of per-arm mean displacement over the LAM interval (log x), with the threshold."""
    plt = _figure()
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
    return _save(fig, Path(path))
