"""Reader of the synthetic world's ground-truth sidecar (``RAW/ground_truth``, docs/formats/raw_layouts.md).

``index.json`` has one row per episode (source, id, path, labels, idle arms, frame count, rate and
its ``arrays/*.npz``); ``pairs.json`` one row per true ego-UMI pair, whose per-ego-frame UMI frame
lives in ``pairs.npz``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from umibridge.config import InputError
from umibridge.io import read_json

GROUND_TRUTH_DIR = "ground_truth"


class GroundTruthError(InputError, ValueError):
    """A folder is not a synthetic world's ground truth (missing ``index.json`` / ``pairs.json``)."""


@dataclass(frozen=True)
class GroundTruth:
    """The ground truth of one synthetic world.

    Attributes:
        root: the ``ground_truth`` folder.
        episodes: ``index.json``'s rows, in the world's job order.
        pairs: ``pairs.json``'s rows (``ego``, ``umi``, ``take``, ``speed_ratio``, ``ego_to_umi_frame``).
    """

    root: Path
    episodes: list[dict[str, Any]]
    pairs: list[dict[str, Any]]

    def episode(self, episode_id: str) -> dict[str, Any]:
        """The ``index.json`` row of ``episode_id``; ``KeyError`` naming it when absent."""
        for row in self.episodes:
            if row["episode_id"] == episode_id:
                return row
        raise KeyError(f"no episode {episode_id!r} in {self.root}")

    def arrays(self, episode: str | dict[str, Any]) -> dict[str, np.ndarray]:
        """The episode's ground-truth arrays (poses, gripper widths, times ...), by id or ``index.json`` row."""
        row = self.episode(episode) if isinstance(episode, str) else episode
        with np.load(self.root / row["arrays"], allow_pickle=False) as z:
            return dict(z)

    def ego_to_umi_frame(self, pair: dict[str, Any]) -> np.ndarray:
        """Per EgoDex frame of ``pair``, the true (fractional) UMI frame."""
        name, _, key = pair["ego_to_umi_frame"].partition(":")
        with np.load(self.root / name, allow_pickle=False) as z:
            return z[key]


def read_ground_truth(path: str | Path) -> GroundTruth:
    """Read the ground truth of the world at ``path`` (the RAW folder or its ``ground_truth`` folder).

    Raises:
        GroundTruthError: ``index.json`` or ``pairs.json`` is missing.
    """
    path = Path(path)
    root = path / GROUND_TRUTH_DIR if (path / GROUND_TRUTH_DIR).is_dir() else path
    missing = [name for name in ("index.json", "pairs.json") if not (root / name).is_file()]
    if missing:
        raise GroundTruthError(f"{root} is not a synthetic world's ground truth: it lacks {', '.join(missing)}")
    return GroundTruth(root, read_json(root / "index.json"), read_json(root / "pairs.json"))
