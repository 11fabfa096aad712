"""The public reader of the convert stage's output: a converted dataset as LeRobot's own ``LeRobotDataset``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from umibridge.lerobot_compat import default_video_backend


def open_dataset(path: str | Path, *, episodes: list[int] | None = None,
                 delta_timestamps: dict[str, list[float]] | None = None, video_backend: str | None = None,
                 image_transforms: Any = None) -> Any:
    """The LeRobot v3 dataset at ``path`` (ours or any other), read with LeRobot's own reader.

    Args:
        path: the dataset folder (``meta/info.json`` inside).
        episodes: the episode indices to load (None: all).
        delta_timestamps: LeRobot's per-feature frame offsets, seconds.
        video_backend: ``pyav`` or ``torchcodec`` (None:
            :func:`~umibridge.lerobot_compat.default_video_backend`: torchcodec only where it can load
            FFmpeg's libraries).
        image_transforms: applied to every camera frame read (LeRobot's ``ImageTransforms``); None: raw frames.

    Returns:
        A ``lerobot.datasets.lerobot_dataset.LeRobotDataset``, repo id ``local/<folder name>``.
    """
    # imported here: `lerobot.datasets` takes 6-11 s to import on 2 cores (measured)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    path = Path(path)
    return LeRobotDataset(f"local/{path.name}", root=path, episodes=episodes, delta_timestamps=delta_timestamps,
                          video_backend=video_backend or default_video_backend(), image_transforms=image_transforms)
