"""Read side of the activity filter: per-episode, per-arm (or per-hand) activity masks.

``umibridge filter`` writes ``<filter>/masks.parquet`` with one row per ``(dataset, episode_index,
arm)`` and a boolean ``active``; an idle arm is excluded from Stage 1 for the whole episode.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from umibridge.geometry import ARM_ORDER

MASKS_FILE = "masks.parquet"


class ActivityMaskError(LookupError):
    """No masks file, or an episode the masks do not cover."""


class ActivityMasks:
    """``masks[dataset, episode_index] -> (2,) bool`` in :data:`ARM_ORDER` (left, right).

    Args:
        path: the ``umibridge filter`` output folder (or its ``masks.parquet``).
    """

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        file = path / MASKS_FILE if path.is_dir() else path
        if not file.is_file():
            raise ActivityMaskError(f"{file} not found (run `umibridge filter` first)")
        table = pq.read_table(file, columns=["dataset", "episode_index", "arm", "active"]).to_pydict()
        self._masks: dict[tuple[str, int], np.ndarray] = {}
        for ds, ep, arm, active in zip(table["dataset"], table["episode_index"], table["arm"], table["active"],
                                       strict=True):
            m = self._masks.setdefault((str(ds), int(ep)), np.zeros(len(ARM_ORDER), dtype=bool))
            m[ARM_ORDER.index(arm)] = bool(active)

    def datasets(self) -> list[str]:
        """Datasets the masks cover."""
        return sorted({d for d, _ in self._masks})

    def covers(self, dataset: str, episode_index: int) -> bool:
        """Whether the filter scored this episode."""
        return (dataset, int(episode_index)) in self._masks

    def __call__(self, dataset: str, episode_index: int) -> np.ndarray:
        """The ``(2,)`` boolean activity of (left, right) in one episode.

        Raises:
            ActivityMaskError: the filter did not score this episode.
        """
        try:
            return self._masks[(dataset, int(episode_index))]
        except KeyError:
            raise ActivityMaskError(
                f"no activity mask for {dataset} episode {episode_index}; re-run `umibridge filter`"
            ) from None
