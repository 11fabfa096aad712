"""Write one validated :class:`~umibridge.converters.base.Episode` as its own LeRobot v3 dataset.

Each episode becomes a complete, finalized LeRobot dataset inside its unit folder (the DROID
port pattern, docs/engineering.md): LeRobot's writer is append-only, so a per-episode
dataset is the smallest thing that can be written, checked and committed atomically, and the
committed units are later merged without re-encoding (:mod:`umibridge.converters.merge`).

Frames go through ``LeRobotDataset.add_frame`` in streaming mode (no PNG round-trip,
docs/engineering.md), but the encoder behind it is :class:`EpisodeVideoEncoder`, not
LeRobot's ``StreamingVideoEncoder``: same PyAV encoder, codec options, pixel format and pts, so
the mp4s are the ones LeRobot would write, with the video stats LeRobot's non-streaming
``compute_episode_stats`` computes (exact, from per-channel histograms of its frame sample) and no
dropped frame (a full queue blocks). SVT-AV1 encodes in the feeding thread, the other codecs on
one thread per camera behind a queue of :data:`QUEUE_FRAMES` frames. The decode check of every
frame (:func:`check_unit_videos`) starts at the flush, inside ``save_episode``, and its count is
used only for the same file. Every reach into LeRobot's internals (the encoder swap, the task
lookup memo, the skipped no-op ``embed_images``) is in :mod:`umibridge.lerobot_compat`, which
refuses another LeRobot release and checks each internal it reaches before the first patch. The measurements behind
each choice: docs/convert.md, "How the writer differs from LeRobot's".

LeRobot's modules are imported inside the functions: ``lerobot.datasets`` takes 6-11 s to import
on 2 cores (measured), which ``umibridge convert --help`` would pay otherwise.
"""

from __future__ import annotations

import logging
import os
import queue
import shutil
import tempfile
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np

from umibridge.converters.base import Episode, RejectedEpisode
from umibridge.converters.validate import container_frame_times
from umibridge.lerobot_compat import (
    remember_task_indices,
    rgb_encoder_config,
    skip_empty_image_embedding,
    use_streaming_encoder,
)

log = logging.getLogger(__name__)


# Encoders whose send call only hands the frame to the codec's own threads (SVT-AV1) run in the feeding
# thread; the others (x264 does its lookahead in the caller) get a thread each (see the module docstring).
INLINE_CODECS = frozenset({"libsvtav1"})
QUEUE_FRAMES = 8  # per threaded camera: enough to keep the encoder busy while the next frames decode
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # lerobot.datasets.compute_stats.DEFAULT_QUANTILES


class UnitWriteError(RuntimeError):
    """The LeRobot dataset of a unit came out inconsistent (a bug or a dropped frame, never bad input)."""


def image_stats_from_histogram(hist: np.ndarray, n_frames: int) -> dict[str, np.ndarray]:
    """LeRobot-format video stats from per-channel pixel-value counts.

    Args:
        hist: ``(3, 256)`` counts of each uint8 value per channel over every pixel of the episode.
        n_frames: frames counted (LeRobot's ``count`` for images is the number of frames).

    Returns:
        ``{min, max, mean, std, q01..q99: (3,) in pixel units 0..255, count: (1,)}``, what LeRobot's
        streaming encoder hands to ``save_episode`` (which scales to [0, 1] and reshapes to (3,1,1)).
        Quantiles are the exact inverse CDF of the discrete pixel values (LeRobot interpolates
        inside 5000 histogram bins instead).
    """
    values = np.arange(256, dtype=np.float64)
    total = hist.sum(axis=1, keepdims=True).astype(np.float64)
    mean = (hist * values).sum(axis=1) / total[:, 0]
    var = (hist * (values[None] - mean[:, None]) ** 2).sum(axis=1) / total[:, 0]
    present = hist > 0
    lo = np.argmax(present, axis=1).astype(np.float64)
    hi = 255.0 - np.argmax(present[:, ::-1], axis=1)
    cdf = np.cumsum(hist, axis=1) / total
    stats = {"min": lo, "max": hi, "mean": mean, "std": np.sqrt(np.maximum(var, 0.0))}
    for q in QUANTILES:
        stats[f"q{int(q * 100):02d}"] = np.argmax(cdf >= q - 1e-12, axis=1).astype(np.float64)
    stats["count"] = np.array([n_frames])
    return stats


def stats_frame_indices(n_frames: int) -> frozenset[int]:
    """The frames LeRobot's ``compute_episode_stats`` samples from an episode of ``n_frames``."""
    from lerobot.datasets.compute_stats import sample_indices

    return frozenset(sample_indices(n_frames))


def file_identity(path: Path) -> tuple[int, int, int, int]:
    """Device, inode, size and mtime: unchanged by a rename, changed by any rewrite."""
    st = path.stat()
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


@dataclass(frozen=True)
class VideoCheck:
    """The decode of one finished mp4, running in the background since its encoder flushed.

    Started inside ``save_episode``, right after the flush: the decode then overlaps the parquet
    and metadata bookkeeping LeRobot does next on one core. :func:`check_unit_videos` uses its
    count only if the file it finds is the same file (:func:`file_identity`), else decodes again.
    """

    identity: tuple[int, int, int, int]
    frames: Future  # the number of frames decoded, or the decoder's exception


def _count_decoded(container) -> int:
    """Frames of an open mp4 decoded to the end, then closed. One codec thread: the cameras decode in parallel."""
    with container:
        return len(container_frame_times(container, decode=True, threads=1))


def start_video_check(path: Path, pool: ThreadPoolExecutor) -> VideoCheck | None:
    """Open a finished mp4 and start decoding it on ``pool`` (:func:`_count_decoded`).

    Opened here, before returning: LeRobot moves each file and deletes its folder right after. A file
    that cannot be opened gets no check (None): :func:`check_unit_videos` then decodes the committed
    file itself and reports it there, as a :class:`UnitWriteError`.
    """
    try:
        identity, container = file_identity(path), av.open(str(path))
    except Exception as e:  # noqa: BLE001 - see the docstring
        log.debug("no early decode of %s: %r", path, e)
        return None
    return VideoCheck(identity, pool.submit(_count_decoded, container))


@dataclass(frozen=True)
class WrittenEpisode:
    """What :func:`write_episode_dataset` wrote: the frame count and the decode checks it started."""

    n_frames: int
    video_checks: dict[str, VideoCheck]


class _CameraEncoder:
    """One camera of one episode: PyAV encoder -> temporary mp4, fed by the writer or an :class:`_EncoderThread`."""

    def __init__(self, path: Path, fps: int, vcodec: str, pix_fmt: str, options: dict[str, str],
                 stats_frames: frozenset[int] | None) -> None:
        self.path, self.fps, self.vcodec, self.pix_fmt, self.options = path, fps, vcodec, pix_fmt, options
        self.stats_frames = stats_frames  # None: every frame
        self.hist = np.zeros((3, 256), dtype=np.int64)
        self.count = self.stats_count = 0
        self.container = self.stream = self.shape = None

    def encode(self, img: np.ndarray) -> None:
        from lerobot.datasets.compute_stats import auto_downsample_height_width

        if self.container is not None and img.shape != self.shape:  # PyAV would silently rescale it
            raise UnitWriteError(f"frame {self.count} is {img.shape}, the episode's first was {self.shape}")
        if self.container is None:
            self.shape = img.shape
            # x264 prints its banner and stats at INFO for every file: keep warnings and errors only.
            av.logging.set_level(av.logging.WARNING)
            self.container = av.open(str(self.path), "w", options={"movflags": "faststart"})  # as LeRobot 0.7
            self.stream = self.container.add_stream(self.vcodec, self.fps, options=self.options)
            self.stream.pix_fmt, self.stream.height, self.stream.width = self.pix_fmt, img.shape[0], img.shape[1]
            self.stream.time_base = Fraction(1, self.fps)
        frame = av.VideoFrame.from_ndarray(img, format="rgb24")  # what LeRobot's PIL detour yields
        frame.pts, frame.time_base = self.count, Fraction(1, self.fps)
        self.container.mux(self.stream.encode(frame))
        if self.stats_frames is None or self.count in self.stats_frames:
            # LeRobot's own downsampling (a strided view; channel-first in, so transposed both ways)
            px = np.ascontiguousarray(auto_downsample_height_width(img.transpose(2, 0, 1)).transpose(1, 2, 0))
            for c in range(3):  # cv2.calcHist: 0.2 ms per 224x224 frame, np.bincount 0.66 ms (measured)
                self.hist[c] += cv2.calcHist([px], [c], None, [256], [0, 256]).ravel().astype(np.int64)
            self.stats_count += 1
        self.count += 1

    def close(self, flush: bool) -> None:
        if self.container is None:
            return
        try:
            if flush:
                self.container.mux(self.stream.encode())
        finally:
            self.container.close()
            self.container = None


class _EncoderThread(threading.Thread):
    """Feeds one :class:`_CameraEncoder` from a bounded queue on its own thread (blocks, never drops)."""

    def __init__(self, camera: _CameraEncoder) -> None:
        super().__init__(daemon=True)
        self.camera = camera
        self.frames: queue.Queue = queue.Queue(maxsize=QUEUE_FRAMES)
        self.error: BaseException | None = None
        self.cancelled = False
        self.start()

    def run(self) -> None:
        while (img := self.frames.get()) is not None:  # drain to the sentinel, so the feeder never blocks
            if self.error is None and not self.cancelled:
                try:
                    self.camera.encode(img)
                except BaseException as e:  # noqa: BLE001 - re-raised in the feeding thread by put/stop
                    self.error = e

    def put(self, img: np.ndarray) -> None:
        if self.error is not None:
            raise self.error
        self.frames.put(img)

    def stop(self, cancel: bool = False) -> None:
        self.cancelled = cancel
        self.frames.put(None)
        self.join()
        if self.error is not None and not cancel:
            raise self.error


class EpisodeVideoEncoder:
    """Drop-in for LeRobot's ``StreamingVideoEncoder`` (same interface, see the module docstring).

    Args:
        fps: output frame rate.
        rgb_encoder: LeRobot's ``RGBEncoderConfig`` (codec, pixel format, GOP, CRF, preset), the one the
            dataset is created with (:func:`~umibridge.lerobot_compat.rgb_encoder_config`).
        encoder_threads: threads per encoder (None: the codec's default, as LeRobot).
        n_frames: the episode's length, known up front: the stats come from LeRobot's sample of
            its frames (:func:`stats_frame_indices`). None: from every frame.
    """

    def __init__(self, fps: int, rgb_encoder: Any, encoder_threads: int | None = None,
                 n_frames: int | None = None) -> None:
        # SVT-AV1 logs its whole configuration (~25 lines) to stderr for every encoder, i.e. three times
        # per episode, bypassing FFmpeg's log level; its own variable keeps errors only unless set.
        os.environ.setdefault("SVT_LOG", "1")
        self.fps, self.vcodec, self.pix_fmt = fps, rgb_encoder.vcodec, rgb_encoder.pix_fmt
        # LeRobot's own translation of the config, threads included (SVT-AV1: lp= in svtav1-params)
        self.options = rgb_encoder.get_codec_options(encoder_threads, as_strings=True)
        self.stats_frames = None if n_frames is None else stats_frame_indices(n_frames)
        self._cams: dict[str, _CameraEncoder] = {}
        self._threads: dict[str, _EncoderThread] = {}
        self.video_checks: dict[str, VideoCheck] = {}  # of the last finished episode

    def start_episode(self, video_keys: list[str], temp_dir: Path, depth_video_keys: list[str] | None = None) -> None:
        """Open one encoder per camera (lazily, at its first frame), each in its own folder under ``temp_dir``.

        One folder per camera because ``save_episode`` deletes the folder of each mp4 it moves in.

        Raises:
            UnitWriteError: ``depth_video_keys`` is not empty (no source of ours records depth).
        """
        if depth_video_keys:
            raise UnitWriteError(f"depth cameras are not supported by umibridge's writer: {depth_video_keys}")
        self.cancel_episode()
        self.video_checks = {}  # never the previous episode's
        for key in video_keys:
            folder = Path(tempfile.mkdtemp(dir=temp_dir, prefix="encode-"))
            self._cams[key] = _CameraEncoder(folder / f"{key.replace('/', '_')}.mp4", self.fps, self.vcodec,
                                             self.pix_fmt, self.options, self.stats_frames)
            if self.vcodec not in INLINE_CODECS:
                self._threads[key] = _EncoderThread(self._cams[key])

    def feed_frame(self, video_key: str, image: np.ndarray) -> None:
        """Encode one ``(H, W, 3)`` uint8 frame, or queue it for its camera's thread (blocks while full)."""
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise UnitWriteError(f"{video_key}: expected (H, W, 3) uint8 frames, got {image.dtype} {image.shape}")
        image = np.ascontiguousarray(image)
        try:
            if (thread := self._threads.get(video_key)) is not None:
                thread.put(image)
            else:
                self._cams[video_key].encode(image)
        except Exception as e:  # an FFmpeg or file-system error, a frame size that changes mid-episode
            raise UnitWriteError(f"encoder of {video_key} failed: {e!r}") from e

    def finish_episode(self) -> dict[str, tuple[Path, dict[str, np.ndarray] | None]]:
        """Flush every camera; returns ``{key: (mp4 path, stats)}`` as LeRobot's encoder does.

        The cameras flush in parallel, a thread each, and each camera's decode check
        (:attr:`video_checks`) starts as soon as its own file is closed: a flush drains the codec's
        pipeline, mostly waiting on its own threads, and one camera after another left a core idle.
        """
        checks = ThreadPoolExecutor(max_workers=max(1, len(self._cams)), thread_name_prefix="umibridge-unit-video")
        try:
            with ThreadPoolExecutor(max_workers=max(1, len(self._cams)), thread_name_prefix="umibridge-flush") as pool:
                flushes = {key: pool.submit(self._flush_camera, key, checks) for key in self._cams}
            for future in flushes.values():
                if (error := future.exception()) is not None:
                    raise error
        except BaseException:
            self.cancel_episode()
            raise
        finally:
            checks.shutdown(wait=False)
        out = {k: (c.path, image_stats_from_histogram(c.hist, c.stats_count) if c.stats_count >= 2 else None)
               for k, c in self._cams.items()}
        self._cams = {}
        self.video_checks = {k: check for k, f in flushes.items() if (check := f.result()) is not None}
        return out

    def _flush_camera(self, key: str, checks: ThreadPoolExecutor) -> VideoCheck | None:
        """Flush and close one camera's file, then start its decode check on ``checks``."""
        cam = self._cams[key]
        try:
            if (thread := self._threads.pop(key, None)) is not None:
                thread.stop()
            cam.close(flush=True)
        except Exception as e:
            raise UnitWriteError(f"encoder of {key} failed at the flush: {e!r}") from e
        return start_video_check(cam.path, checks)

    def cancel_episode(self) -> None:
        """Close the current episode's encoders without flushing and delete their partial files."""
        for key, cam in self._cams.items():
            try:
                if (thread := self._threads.pop(key, None)) is not None:
                    thread.stop(cancel=True)
                cam.close(flush=False)
            except Exception as e:  # noqa: BLE001 - cleanup after a failure; the partial file goes anyway
                log.warning("closing the encoder of %s: %r", key, e)
            finally:
                shutil.rmtree(cam.path.parent, ignore_errors=True)
        self._cams = {}

    def close(self) -> None:
        """Cancel anything in flight (LeRobot calls this from ``finalize``)."""
        self.cancel_episode()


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
) -> WrittenEpisode:
    """Write ``episode`` as a one-episode LeRobot dataset at ``root`` (which must not exist).

    Returns:
        The frames written and the decode of its videos, started (finish with :func:`check_unit_videos`).

    Raises:
        RejectedEpisode: the images stream failed mid-episode (decode error, short stream).
        UnitWriteError: LeRobot's output does not hold the expected frames.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    skip_empty_image_embedding()
    n = episode.n_frames
    video_keys = [k for k, f in features.items() if f["dtype"] == "video"]
    rgb_encoder = rgb_encoder_config(vcodec)
    ds = LeRobotDataset.create(
        repo_id=repo_id, fps=fps, features=features, root=root, robot_type=robot_type, use_videos=True,
        rgb_encoder=rgb_encoder, encoder_threads=encoder_threads, streaming_encoding=True,
    )
    encoder = EpisodeVideoEncoder(fps, rgb_encoder, encoder_threads, n_frames=n)  # module docstring
    use_streaming_encoder(ds, encoder)
    remember_task_indices(ds)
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
    return WrittenEpisode(n, encoder.video_checks)


def check_unit_videos(root: Path, n_frames: int, started: dict[str, VideoCheck] | None = None) -> None:
    """Each camera's mp4 of a one-episode unit decodes to exactly ``n_frames`` frames (cameras in parallel).

    Args:
        root: the unit's dataset.
        n_frames: its rows.
        started: decodes already running (:func:`start_video_check`), used where the file is the same.

    Raises:
        UnitWriteError: a video is short, long or does not decode (the encoder's output, never the input's fault).
    """
    started = started or {}

    def count(mp4: Path) -> tuple[Path, int | str]:
        check = started.get(mp4.relative_to(root / "videos").parts[0])
        try:
            if check is not None and check.identity == file_identity(mp4):
                return mp4, check.frames.result()
            return mp4, _count_decoded(av.open(str(mp4)))
        except Exception as e:  # noqa: BLE001 - reported below with the file's name
            return mp4, f"{type(e).__name__}: {e}"

    files = sorted((root / "videos").rglob("*.mp4"))
    with ThreadPoolExecutor(max_workers=max(1, len(files)), thread_name_prefix="umibridge-unit-video") as pool:
        for mp4, got in pool.map(count, files):
            if isinstance(got, str):
                raise UnitWriteError(f"{mp4}: does not decode: {got}")
            if got != n_frames:
                raise UnitWriteError(f"{mp4}: {got} video frames for {n_frames} rows (dropped or extra frames)")
