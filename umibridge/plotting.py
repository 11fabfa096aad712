"""PNG figures for the stages' results: matplotlib on the Agg backend, written atomically."""

from __future__ import annotations

from pathlib import Path

from umibridge.io import atomic_path


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (no display needed).

    Imported on first use: ``matplotlib.pyplot`` took 1.0 s to import on the 2-core box, which a
    stage's ``--help`` would otherwise pay.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_png(fig, path: str | Path) -> str:
    """Write ``fig`` to ``path`` as PNG (atomically), close it, and return the path as a string."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    pyplot().close(fig)
    return str(path)
