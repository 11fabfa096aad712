"""Camera frames decoded once, at the policy's image size, and read instead of the videos while training.

On CPU, reading a batch is most of a Stage 2 update: each sample decodes its three 224-px h264
frames (53-59 % of the training loop, docs/policy.md "Trainer"), and the policy then shrinks them to
its own size (64 px for the tiny SmolVLA). The store decodes every frame of an episode once, applies
the policy's own resize (:class:`PolicyImageResize`: LeRobot's ``resize_with_pad`` for SmolVLA,
``resize_with_pad_torch`` for π0.5, called as the policy calls it) and keeps the float32 result,
one ``.npy`` per camera and episode, memory-mapped when read. The policy receives frames already at
its size and skips its resize, so a batch is the same to the last bit with and without the store
(tested: the losses and weights of two updates match exactly).

Layout: ``<root>/<dataset>-<fingerprint>/<resize tag>/<camera>/episode_<N>.npy`` and a manifest
``store.json`` beside the cameras. The fingerprint hashes the dataset's ``meta/info.json`` and
episode table and its videos' sizes and modification times (:func:`dataset_fingerprint`), so a
re-converted dataset gets a new folder and a stale frame is never read. Each episode file is
written atomically; a killed build rebuilds only the missing ones; concurrent builders (two study
runs starting together) take a file lock and build each file once.

Size: ``4 * 3 * H * W`` bytes per frame and camera (48 KiB at 64 px; the ``stage2`` world's 55 robot
and 30 UMI training episodes, 3 cameras: 5.5 GB, built in 152 s on one core). At SmolVLA's real
512 px it would be 3 MiB a frame: the store is for small policies on CPU, where decoding dominates;
GPU runs decode in workers.
Image augmentation (``data.image_transforms``) acts on the dataset's frames before the policy's
resize, so it cannot be replayed from the store: the two are refused together.
"""

from __future__ import annotations

import functools
import hashlib
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from umibridge import __version__
from umibridge.config import ConfigError, InputError
from umibridge.io import arrow_values, atomic_path, atomic_write_json, read_json, sha256_tree, waiting_lock

log = logging.getLogger(__name__)

CODE_VERSION = f"umibridge.frame_store/{__version__}/v1"
MANIFEST = "store.json"
DECODE_BLOCK = 32
"""frames decoded and resized at a time while building: bounds the build's memory (32 frames of 224 px float32 =
19 MB), whatever the episode's length."""


class FrameStoreError(InputError):
    """The store cannot serve a frame (an episode not built, a timestamp off the frame grid) or cannot be built."""


@dataclass(frozen=True)
class PolicyImageResize:
    """The resize a LeRobot VLA applies to each camera frame, replayed once per frame by the store.

    Attributes:
        convention: ``smolvla`` (LeRobot's ``resize_with_pad``: padding on the left and top, value 0) or
            ``pi05`` (``resize_with_pad_torch``: centred padding, clamped to [0, 1], on channels-last frames).
        height: the policy's image height.
        width: the policy's image width.
    """

    convention: str
    height: int
    width: int

    def __post_init__(self) -> None:
        if self.convention not in ("smolvla", "pi05"):
            raise ConfigError(f"frame store: no resize convention {self.convention!r} (smolvla or pi05)")
        if self.height < 1 or self.width < 1:
            raise ConfigError(f"frame store: bad image size {self.height}x{self.width}")

    @classmethod
    def of_policy(cls, policy_config: Any) -> PolicyImageResize:
        """The resize of a LeRobot policy config (``SmolVLAConfig`` or ``PI05Config``).

        Raises:
            ConfigError: another policy type, or a SmolVLA that does not resize (nothing to store).
        """
        kind = getattr(policy_config, "type", None)
        if kind == "smolvla":
            if policy_config.resize_imgs_with_padding is None:
                raise ConfigError("frame_store: this SmolVLA keeps the dataset's image size "
                                  "(resize_imgs_with_padding None); the store only holds resized frames")
            width, height = policy_config.resize_imgs_with_padding  # SmolVLA stores (width, height)
            return cls("smolvla", int(height), int(width))
        if kind == "pi05":
            height, width = policy_config.image_resolution
            return cls("pi05", int(height), int(width))
        raise ConfigError(f"frame_store supports the smolvla and pi05 policies, not {kind!r}")

    @property
    def tag(self) -> str:
        """Folder name of this resize in the store."""
        return f"{self.convention}_{self.height}x{self.width}"

    def __call__(self, frames: torch.Tensor) -> torch.Tensor:
        """``(N, C, H, W)`` float frames in [0, 1] -> ``(N, C, height, width)`` float32, as the policy computes them."""
        from lerobot.policies.common.vla_utils import resize_with_pad, resize_with_pad_torch

        if self.convention == "smolvla":  # modeling_smolvla.prepare_images
            return resize_with_pad(frames, self.height, self.width, pad_value=0)
        # modeling_pi05._preprocess_images: channels-last, then resize_with_pad_torch (which permutes back itself)
        channels_last = frames.permute(0, 2, 3, 1)
        if tuple(channels_last.shape[1:3]) == (self.height, self.width):
            return frames  # pi0.5 skips the resize at its own size
        return resize_with_pad_torch(channels_last, self.height, self.width).permute(0, 3, 1, 2)


def dataset_fingerprint(root: Path, cameras: Sequence[str]) -> str:
    """Hash of what a stored frame depends on: the contents of info.json and of the episode table (each episode's
    video file and time span), and each camera video's size and modification time.

    The videos are not read: at terabytes that would cost every training start minutes, and a rewritten video
    has a new modification time.
    """
    digest = hashlib.sha256(sha256_tree([root / "meta/info.json",
                                         *sorted((root / "meta/episodes").rglob("*.parquet"))]).encode())
    for camera in cameras:
        for video in sorted((root / "videos" / camera).rglob("*.mp4")):
            stat = video.stat()
            digest.update(f"{video.relative_to(root)}:{stat.st_size}:{stat.st_mtime_ns}".encode())
    return digest.hexdigest()[:16]


class FrameStore:
    """The stored frames of one LeRobot dataset at one policy resize.

    Args:
        root: the store's top folder (several datasets and resizes can share it).
        dataset: the LeRobot dataset (LeRobot's ``LeRobotDataset``, opened on all its episodes: rows are addressed
            by their dataset-wide index, as :class:`~umibridge.policy.data.Stage2Dataset` opens it).
        cameras: the video keys to store (``observation.images.<name>``).
        resize: the policy's resize.
    """

    def __init__(self, root: str | Path, dataset: Any, cameras: Sequence[str], resize: PolicyImageResize) -> None:
        missing = sorted(set(cameras) - set(dataset.meta.video_keys))
        if missing:
            raise FrameStoreError(f"frame store: {dataset.root} has no video cameras {missing}")
        self.dataset, self.cameras, self.resize = dataset, tuple(cameras), resize
        self.fps = float(dataset.meta.fps)
        fingerprint = dataset_fingerprint(Path(dataset.root), self.cameras)
        self.folder = Path(root) / f"{Path(dataset.root).name}-{fingerprint}" / resize.tag
        self._open: dict[tuple[str, int], np.ndarray] = {}
        self._manifest = {"code_version": CODE_VERSION, "dataset": str(dataset.root), "fingerprint": fingerprint,
                          "resize": {"convention": resize.convention, "height": resize.height, "width": resize.width},
                          "fps": self.fps}

    def path(self, camera: str, episode: int) -> Path:
        """The file of one camera's frames in one episode."""
        return self.folder / camera / f"episode_{episode:06d}.npy"

    def missing(self, episodes: Sequence[int]) -> list[int]:
        """The episodes of ``episodes`` with a camera not stored yet."""
        return [ep for ep in episodes if not all(self.path(cam, ep).is_file() for cam in self.cameras)]

    def ensure(self, episodes: Sequence[int]) -> int:
        """Build the missing episodes (under a file lock); returns how many this call built.

        Memory: :data:`DECODE_BLOCK` decoded frames at the dataset's size, and one camera-episode at the policy's
        (a 600-frame episode at 64 px: 29 MB). A kill leaves whole episode files only.
        """
        if not self.missing(episodes):
            return 0
        self.folder.mkdir(parents=True, exist_ok=True)
        with waiting_lock(self.folder / ".lock"):
            todo = self.missing(episodes)  # another process may have built them while this one waited
            per_frame = 4 * 3 * self.resize.height * self.resize.width * len(self.cameras)
            frames = sum(int(self.dataset.meta.episodes[ep]["length"]) for ep in todo)
            log.info("frame store %s: decoding %d episodes (%d frames, %.2f GB)", self.folder, len(todo), frames,
                     frames * per_frame / 1e9)
            for ep in tqdm(todo, desc=f"frame store {Path(self.dataset.root).name}", unit="episode",
                           disable=not todo):
                self._build_episode(ep)
            done = sorted(set(read_json(self.folder / MANIFEST).get("episodes", []) if
                              (self.folder / MANIFEST).is_file() else []) | set(todo))
            atomic_write_json(self.folder / MANIFEST, {**self._manifest, "cameras": list(self.cameras),
                                                       "episodes": done})
        return len(todo)

    def _build_episode(self, episode: int) -> None:
        from umibridge.lerobot_compat import decode_dataset_videos

        row = self.dataset.meta.episodes[episode]
        start, stop = int(row["dataset_from_index"]), int(row["dataset_to_index"])
        table = self.dataset.hf_dataset.data.slice(start, stop - start)
        # the timestamps LeRobot's reader decodes for these rows (float32 in the table, as its items carry them)
        timestamps = [float(t) for t in arrow_values(table.column("timestamp"))]
        for camera in self.cameras:
            target = self.path(camera, episode)
            if target.is_file():
                continue
            blocks = []
            for i in range(0, len(timestamps), DECODE_BLOCK):
                decoded = decode_dataset_videos(self.dataset, episode, {camera: timestamps[i:i + DECODE_BLOCK]})
                blocks.append(self.resize(decoded[camera].reshape(-1, *decoded[camera].shape[-3:])).numpy())
            target.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(target) as tmp, open(tmp, "wb") as f:
                np.save(f, np.concatenate(blocks).astype(np.float32, copy=False))

    def frames(self, camera: str, episode: int) -> np.ndarray:
        """``(T, C, H, W)`` float32 frames of one camera in one episode, memory-mapped.

        Raises:
            FrameStoreError: the episode is not stored.
        """
        key = (camera, episode)
        if key not in self._open:
            path = self.path(camera, episode)
            if not path.is_file():
                raise FrameStoreError(f"frame store {self.folder}: episode {episode} of {camera} is not built")
            self._open[key] = np.load(path, mmap_mode="r")
        return self._open[key]

    def reader(self, tolerance_s: float) -> Callable[[str, int, list[float]], torch.Tensor]:
        """A picklable ``read(camera, episode, timestamps)`` for :func:`~umibridge.lerobot_compat.read_cameras_from`:
        :meth:`read` at the dataset's timestamp tolerance.
        """
        return functools.partial(self.read, tolerance_s=tolerance_s)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_open": {}}  # a DataLoader worker maps the files itself, not a copy of them

    def read(self, camera: str, episode: int, timestamps: Sequence[float], tolerance_s: float) -> torch.Tensor:
        """The stored frames at episode ``timestamps`` (seconds): ``(T, C, H, W)``, as LeRobot's decoder returns.

        Raises:
            FrameStoreError: a timestamp is not on the episode's frame grid (within ``tolerance_s``) or past its end.
        """
        frames = self.frames(camera, episode)
        index = np.rint(np.asarray(timestamps, dtype=np.float64) * self.fps).astype(np.int64)
        off = np.abs(index / self.fps - np.asarray(timestamps)) > tolerance_s
        if off.any() or (index < 0).any() or (index >= len(frames)).any():
            raise FrameStoreError(f"frame store {self.folder}: episode {episode} of {camera} has no frame at "
                                  f"{list(timestamps)} s ({len(frames)} frames at {self.fps} fps)")
        return torch.from_numpy(np.array(frames[index]))
