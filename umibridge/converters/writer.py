"""Write one validated :class:`~umibridge.converters.base.Episode` as its own LeRobot v3 dataset.

Each episode becomes a complete, finalized LeRobot dataset inside its unit folder (the DROID
port pattern, research/anchors.md E.1): LeRobot's writer is append-only, so a per-episode
dataset is the smallest thing that can be written, checked and committed atomically, and
``aggregate_datasets`` later concatenates the committed units without re-encoding.

Frames go through ``LeRobotDataset.add_frame`` with ``streaming_encoding=True``: they are fed
to one PyAV encoder thread per camera instead of a PNG round-trip (research/lerobot.md 1.4).
LeRobot DROPS frames when an encoder queue stays full for 0.1 s, so the queue holds a whole
episode (``n_frames + 1``): no frame can be dropped and memory stays bounded by one episode of
output-resolution frames. The written video is re-counted afterwards anyway.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from umibridge.converters.base import Episode, RejectedEpisode

log = logging.getLogger(__name__)


class UnitWriteError(RuntimeError):
    """The LeRobot dataset of a unit came out inconsistent (a bug or a dropped frame, never bad input)."""


def write_episode_dataset(
    episode: Episode,
    root: Path,
    *,
    repo_id: str,
    fps: int,
    features: dict[str, dict[str, Any]],
    robot_type: str,
    vcodec: str,
    encoder_threads: int | None = None,
) -> int:
    """Write ``episode`` as a one-episode LeRobot dataset at ``root`` (which must not exist).

    Returns:
        The number of frames written.

    Raises:
        RejectedEpisode: the images stream failed mid-episode (decode error, short stream).
        UnitWriteError: LeRobot's output does not hold the expected frames.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    n = episode.n_frames
    video_keys = [k for k, f in features.items() if f["dtype"] == "video"]
    ds = LeRobotDataset.create(
        repo_id=repo_id, fps=fps, features=features, root=root, robot_type=robot_type, use_videos=True,
        vcodec=vcodec, streaming_encoding=True, encoder_queue_maxsize=n + 1, encoder_threads=encoder_threads,
    )
    try:
        count = 0
        for i, images in enumerate(episode.images()):
            if i >= n:
                raise RejectedEpisode("stream_length_mismatch", f"image stream yields more than {n} frames")
            frame = {k: episode.columns[k][i] for k in episode.columns}
            for k in video_keys:
                frame[k] = images[k]
            frame["task"] = episode.task
            ds.add_frame(frame)
            count += 1
        if count != n:
            raise RejectedEpisode("stream_length_mismatch", f"image stream ended after {count} of {n} frames")
        ds.save_episode()
    except BaseException:
        ds.clear_episode_buffer()
        raise
    finally:
        ds.finalize()
    if ds.meta.total_frames != n or ds.meta.total_episodes != 1:
        raise UnitWriteError(f"{root}: wrote {ds.meta.total_frames} frames / {ds.meta.total_episodes} episodes, "
                             f"expected {n} / 1")
    return n


def frame_count_by_demux(path: Path) -> int:
    """Number of video packets carrying a frame (no decoding: cheap enough to run on every unit)."""
    import av

    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        return sum(1 for p in c.demux(stream) if p.size > 0)


def check_unit_videos(root: Path, n_frames: int) -> None:
    """Each camera's mp4 of a one-episode unit holds exactly ``n_frames`` frames."""
    for mp4 in sorted((root / "videos").rglob("*.mp4")):
        got = frame_count_by_demux(mp4)
        if got != n_frames:
            raise UnitWriteError(f"{mp4}: {got} video frames for {n_frames} rows (dropped or extra frames)")


def as_float32_rows(x: np.ndarray) -> np.ndarray:
    """``(N, D)`` C-contiguous float32 (LeRobot checks dtype and shape exactly)."""
    return np.ascontiguousarray(np.asarray(x, dtype=np.float32).reshape(len(x), -1))
