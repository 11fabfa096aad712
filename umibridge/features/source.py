"""Reading the frames of a LeRobot v3 dataset straight from its mp4 files, and hashing their content.

LeRobot's own reader decodes per item with a keyframe seek (docs/engineering.md, "Performance anchors"); a whole
episode decoded sequentially is one seek and a linear pass. Frame ``i`` of episode ``e`` is the
frame whose presentation time is ``from_timestamp(e) + i / fps`` (the episode row's
``videos/<key>/from_timestamp``), the same rule LeRobot applies with the same tolerance, so row
``i`` here is exactly LeRobot's item for that row (tests/test_features.py checks it against
``LeRobotDataset(..., video_backend="pyav")``).

Only json, pyarrow and PyAV are needed: no lerobot import.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np

from umibridge.io import atomic_write_json, read_json, read_jsonl
from umibridge.schema import IDENTITY_PATH

LEROBOT_TOLERANCE_S = 1e-4  # LeRobotDataset's default tolerance_s for matching decoded frame times


class FeatureSourceError(ValueError):
    """The dataset cannot be read as a LeRobot v3 video dataset (missing meta, camera, file...)."""


class FrameAlignmentError(FeatureSourceError):
    """Decoded frame times do not match the episode's rows (missing, duplicated or shifted frames)."""


@dataclass(frozen=True)
class EpisodeVideo:
    """Where one episode's frames of one camera live.

    Attributes:
        episode_index: LeRobot episode index.
        length: number of rows (frames) of the episode.
        video_path: the mp4 holding the episode (shared with other episodes).
        from_timestamp: start of the episode inside that mp4, seconds.
        to_timestamp: end of the episode inside that mp4, seconds.
        fps: dataset fps.
    """

    episode_index: int
    length: int
    video_path: Path
    from_timestamp: float
    to_timestamp: float
    fps: float

    def kept_frames(self, stride: int) -> np.ndarray:
        """LeRobot ``frame_index`` values kept at temporal ``stride`` (0, stride, 2*stride, ...)."""
        return np.arange(0, self.length, stride, dtype=np.int64)


@dataclass(frozen=True)
class DatasetVideos:
    """The video side of one LeRobot v3 dataset (from ``meta/info.json`` and ``meta/episodes``)."""

    root: Path
    name: str
    fps: float
    cameras: tuple[str, ...]  # camera roles, e.g. ("head", "left_wrist")
    episodes: dict[str, tuple[EpisodeVideo, ...]]  # camera -> episodes in episode order
    resolution: dict[str, tuple[int, int]]  # camera -> (height, width)

    @classmethod
    def open(cls, root: str | Path) -> DatasetVideos:
        """Read a dataset's metadata (no frames are decoded)."""
        # pyarrow here, not at the top: the shard engine imports this module for decode_episode, and
        # benchmarks/device_features.sh runs the engine on a bare GPU box that may not have pyarrow
        import pyarrow.parquet as pq

        root = Path(root)
        info_path = root / "meta" / "info.json"
        if not info_path.is_file():
            raise FeatureSourceError(f"{root}: not a LeRobot dataset (no meta/info.json)")
        info = read_json(info_path)
        video_keys = sorted(k for k, f in info["features"].items() if f.get("dtype") == "video")
        prefix = "observation.images."
        cameras = tuple(k.removeprefix(prefix) for k in video_keys if k.startswith(prefix))
        if not cameras:
            raise FeatureSourceError(f"{root}: no observation.images.* video features")
        files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            raise FeatureSourceError(f"{root}: no meta/episodes parquet (was the dataset finalized?)")
        cols = ["episode_index", "length"]
        for cam in cameras:
            cols += [
                f"videos/{prefix}{cam}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
            ]
        rows: list[dict] = []
        for f in files:
            rows += pq.read_table(f, columns=cols).to_pylist()
        rows.sort(key=lambda r: r["episode_index"])
        fps = float(info["fps"])
        episodes = {}
        resolution = {}
        for cam in cameras:
            key = prefix + cam
            shape = info["features"][key]["shape"]
            resolution[cam] = (int(shape[0]), int(shape[1]))
            episodes[cam] = tuple(
                EpisodeVideo(
                    episode_index=int(r["episode_index"]),
                    length=int(r["length"]),
                    video_path=root
                    / info["video_path"].format(
                        video_key=key,
                        chunk_index=r[f"videos/{key}/chunk_index"],
                        file_index=r[f"videos/{key}/file_index"],
                    ),
                    from_timestamp=float(r[f"videos/{key}/from_timestamp"]),
                    to_timestamp=float(r[f"videos/{key}/to_timestamp"]),
                    fps=fps,
                )
                for r in rows
            )
        return cls(root=root, name=root.name, fps=fps, cameras=cameras, episodes=episodes, resolution=resolution)

    def stride(self, keep_fps: float | None) -> int:
        """Temporal stride for ``keep_fps`` frames per second kept (None: every frame).

        Raises:
            FeatureSourceError: ``keep_fps`` does not divide the dataset fps (strided rows must stay
                exact LeRobot rows, so no resampling).
        """
        if keep_fps is None:
            return 1
        stride = self.fps / keep_fps
        if keep_fps <= 0 or keep_fps > self.fps or abs(stride - round(stride)) > 1e-6:
            raise FeatureSourceError(f"{self.name}: keep_fps {keep_fps} must divide the dataset fps {self.fps}")
        return int(round(stride))

    def episode_hashes(self, camera: str, memo_path: Path | None = None) -> dict[int, str]:
        """Content hash of each episode of ``camera``: its row, its video packets and its source identity.

        Packets (compressed bytes + pts) are demuxed, not decoded, and assigned to the episode whose
        time span holds them, so editing one episode inside a shared mp4 changes that episode's hash
        only. Results are memoised per video file by (size, mtime) in ``memo_path``.
        """
        memo = read_json(memo_path) if memo_path is not None and memo_path.is_file() else {}
        identity = {int(r["episode_index"]): r for r in read_jsonl(self.root / IDENTITY_PATH) if "episode_index" in r}
        by_file: dict[Path, list[EpisodeVideo]] = {}
        for ep in self.episodes[camera]:
            by_file.setdefault(ep.video_path, []).append(ep)
        out: dict[int, str] = {}
        for path, eps in by_file.items():
            if not path.is_file():
                raise FeatureSourceError(f"{self.name}/{camera}: missing video file {path}")
            st = path.stat()
            spans = [[e.episode_index, e.from_timestamp, e.to_timestamp] for e in eps]
            tag = hashlib.sha256(json.dumps([st.st_size, st.st_mtime_ns, spans]).encode()).hexdigest()
            rel = str(path.relative_to(self.root))
            if memo.get(rel, {}).get("tag") != tag:
                memo[rel] = {"tag": tag, "episodes": _packet_hashes(path, eps)}
            for e in eps:
                row = [e.episode_index, e.length, e.from_timestamp, e.to_timestamp, e.fps, self.resolution[camera]]
                blob = json.dumps(
                    [row, memo[rel]["episodes"][str(e.episode_index)], identity.get(e.episode_index)],
                    sort_keys=True,
                    default=str,
                )
                out[e.episode_index] = hashlib.sha256(blob.encode()).hexdigest()
        if memo_path is not None:
            atomic_write_json(memo_path, memo)
        return out


def _packet_hashes(path: Path, eps: list[EpisodeVideo]) -> dict[str, str]:
    half = 0.5 / eps[0].fps
    spans = sorted((e.from_timestamp - half, e.to_timestamp - half, e.episode_index) for e in eps)
    hashes = {e.episode_index: hashlib.sha256() for e in eps}
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        extradata = bytes(stream.codec_context.extradata or b"")
        for h in hashes.values():
            h.update(stream.codec_context.name.encode() + extradata)
        for packet in container.demux(stream):
            if packet.pts is None or packet.size == 0:
                continue
            t = float(packet.pts * stream.time_base)
            for lo, hi, ep in spans:
                if lo <= t < hi:
                    hashes[ep].update(str(packet.pts).encode() + bytes(packet))
                    break
    return {str(k): h.hexdigest() for k, h in hashes.items()}


def decode_episode(
    ep: EpisodeVideo, stride: int = 1, chunk: int = 64, tolerance_s: float = LEROBOT_TOLERANCE_S
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Decode one episode sequentially; yields ``(frame_indices, frames uint8 (n, H, W, 3))`` chunks.

    Raises:
        FrameAlignmentError: a kept row has no frame within ``tolerance_s`` of its timestamp.
    """
    wanted = ep.kept_frames(stride)
    found = 0
    idx_buf: list[int] = []
    frame_buf: list[np.ndarray] = []
    with av.open(str(ep.video_path)) as container:
        stream = container.streams.video[0]
        # No FFmpeg frame threading (thread_type="AUTO"): its worker threads call PyAV's log callback,
        # which needs the GIL, and deadlocked the decode thread against the model thread here. Parallelism
        # comes from several decode threads, one episode each.
        container.seek(max(0, math.floor(ep.from_timestamp / stream.time_base)), stream=stream, backward=True)
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            rel = float(frame.pts * stream.time_base) - ep.from_timestamp
            i = round(rel * ep.fps)
            if i < 0:
                continue
            if i >= ep.length:
                break
            if i % stride or i < wanted[found]:  # between kept rows, or a duplicate of the last one
                continue
            if i != wanted[found] or abs(rel - i / ep.fps) > tolerance_s:
                raise FrameAlignmentError(
                    f"{ep.video_path.name} episode {ep.episode_index}: expected frame {wanted[found]}, "
                    f"decoded t={rel:.6f}s (frame {i})"
                )
            idx_buf.append(i)
            frame_buf.append(frame.to_ndarray(format="rgb24"))
            found += 1
            if len(idx_buf) == chunk:
                yield np.asarray(idx_buf, np.int64), np.stack(frame_buf)
                idx_buf, frame_buf = [], []
            if found == len(wanted):
                break
    if idx_buf:
        yield np.asarray(idx_buf, np.int64), np.stack(frame_buf)
    if found != len(wanted):
        raise FrameAlignmentError(
            f"{ep.video_path.name} episode {ep.episode_index}: decoded {found} of {len(wanted)} kept frames"
        )
