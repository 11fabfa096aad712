"""HiFi-UMI ``dataset.zarr.zip`` writer (UMI's ReplayBuffer layout, zarr v2 in a zip store).

Layout (docs/formats/raw_layouts.md, docs/formats/public_sources.md "UMI"): ``data/camera{i}_rgb``
uint8 (N,H,W,3) in one JPEG-XL chunk per frame, ``data/robot{k}_*`` low-dimensional arrays in
the table-tag frame, ``meta/episode_ends`` int64. UMI's index convention: robot0/camera0 = RIGHT,
robot1/camera1 = LEFT, camera2 = the HiFi-UMI head camera. Fps, task and camera roles live in
``dataset_meta.json`` beside the zip (UMI keeps them out of the zarr).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np

from umibridge.io import PartialPath, atomic_write_json

UMI_FPS = 60000.0 / 1001.0  # GoPro 59.94 fps
CAMERA_ROLES = {"camera0_rgb": "right_wrist", "camera1_rgb": "left_wrist", "camera2_rgb": "head"}
ROBOT_ROLES = {"robot0": "right", "robot1": "left"}
GRIPPER_MAX_WIDTH_M = 0.09
"""Widest opening of the UMI gripper (the handheld HiFi-UMI gripper and the Marvin's end tools alike), metres."""
GRIPPER_RANGE_SLACK_M = 0.01
"""How far outside ``0..GRIPPER_MAX_WIDTH_M`` a width may read before it is not a gripper's (calibration noise)."""


def gripper_width_range_m(max_width_m: float = GRIPPER_MAX_WIDTH_M,
                          slack_m: float = GRIPPER_RANGE_SLACK_M) -> tuple[float, float]:
    """The widths a UMI gripper can report, metres: ``[-slack, max_width + slack]``."""
    return -slack_m, max_width_m + slack_m


LOWDIM_KEYS = {
    "eef_pos": (3, np.float32),
    "eef_rot_axis_angle": (3, np.float32),
    "gripper_width": (1, np.float32),
    "demo_start_pose": (6, np.float64),
    "demo_end_pose": (6, np.float64),
}
META_FORMAT = "umibridge.hifi_umi_meta"
STORE_EVERY_CHUNK = {"write_empty_chunks": True}
"""zarr 3 skips a chunk equal to the fill value (an all-black frame, a closed gripper); zarr 2, which UMI
uses, stores it. Readers reject an absent chunk (it would read as zeros), so every chunk is written."""


@functools.cache
def register_jpegxl() -> None:
    """Register imagecodecs' numcodecs (``imagecodecs_jpegxl``) once per process; needed to read too.

    ``verbose=False``: a forked worker inherits its parent's registry, and imagecodecs would log one
    "already registered" warning per codec (~100 lines) in every worker.
    """
    from imagecodecs.numcodecs import register_codecs

    register_codecs(verbose=False)


def jpegxl_codec(effort: int | None = 3):
    """UMI's ``Jpegxl(level=99)`` codec, lossy as UMI's vendored class is (``lossless=False`` must be explicit).

    ``effort=3`` encodes ~3x faster than the default at 39.9 dB PSNR (verified_apis.md section 1).
    """
    from imagecodecs.numcodecs import Jpegxl

    register_jpegxl()
    kwargs: dict[str, Any] = {"level": 99, "lossless": False, "numthreads": 1}
    if effort is not None:
        kwargs["effort"] = effort
    return Jpegxl(**kwargs)


class UmiZarrWriter:
    """Stream episodes into a ``dataset.zarr.zip``, writing every image chunk exactly once.

    The total frame count must be known up front (zarr arrays are created once, since rewriting
    zip entries duplicates them). Low-dimensional arrays are small and written at :meth:`close`.
    The zip is built as ``<name>.partial`` and renamed into place only when complete.

    Args:
        path: destination ``dataset.zarr.zip``.
        total_frames: sum of the episode lengths to come.
        n_cameras: number of ``camera{i}_rgb`` arrays (3 for HiFi-UMI: right, left wrist, head).
        n_robots: number of ``robot{k}`` groups (2).
        image_size: (height, width) of every camera.
        effort: JPEG-XL effort (``None`` = the codec default).
    """

    def __init__(self, path: str | Path, total_frames: int, n_cameras: int = 3, n_robots: int = 2,
                 image_size: tuple[int, int] = (224, 224), effort: int | None = 3) -> None:
        import zarr

        self.path = Path(path)
        self.total = int(total_frames)
        self.n_robots = n_robots
        self._partial = PartialPath(self.path)
        self._store = zarr.storage.ZipStore(self._partial.tmp, mode="w")
        root = zarr.open_group(self._store, mode="w", zarr_format=2)
        self._data, self._meta = root.require_group("data"), root.require_group("meta")
        h, w = image_size
        codec = jpegxl_codec(effort)
        self._cams = [
            self._data.create_array(f"camera{i}_rgb", shape=(self.total, h, w, 3), chunks=(1, h, w, 3),
                                    dtype="uint8", compressors=codec, config=STORE_EVERY_CHUNK)
            for i in range(n_cameras)
        ]
        self._lowdim: dict[str, list[np.ndarray]] = {}
        self._ends: list[int] = []
        self._cursor = 0
        self._buffer: list[list[np.ndarray]] = []
        self._flushed = 0

    BLOCK = 32  # frames per zarr write: one call encodes 32 chunks concurrently (each chunk still written once)

    def write_frame(self, images: list[np.ndarray]) -> None:
        """Append frame ``cursor`` of every camera (RGB uint8, camera order camera0, camera1, ...)."""
        if self._cursor >= self.total:
            raise ValueError("more frames than total_frames")
        if len(images) != len(self._cams):
            raise ValueError(f"expected {len(self._cams)} camera images, got {len(images)}")
        self._buffer.append(images)
        self._cursor += 1
        if len(self._buffer) >= self.BLOCK:
            self._flush()

    def _flush(self) -> None:
        if not self._buffer:
            return
        a, b = self._flushed, self._flushed + len(self._buffer)
        for k, cam in enumerate(self._cams):
            cam[a:b] = np.stack([imgs[k] for imgs in self._buffer])
        self._flushed, self._buffer = b, []

    def end_episode(self, lowdim: dict[str, np.ndarray]) -> None:
        """Close the current episode; ``lowdim`` maps ``robot{k}_<key>`` to its (n, d) array."""
        self._flush()
        start = self._ends[-1] if self._ends else 0
        n = self._cursor - start
        expected = {f"robot{k}_{key}" for k in range(self.n_robots) for key in LOWDIM_KEYS}
        if set(lowdim) != expected:
            raise ValueError(f"lowdim keys differ from the UMI layout: {sorted(expected ^ set(lowdim))}")
        for name, arr in lowdim.items():
            d, dtype = LOWDIM_KEYS[name.split("_", 1)[1]]
            arr = np.asarray(arr, dtype=dtype).reshape(n, d)
            self._lowdim.setdefault(name, []).append(arr)
        self._ends.append(self._cursor)

    def close(self) -> None:
        """Write the low-dimensional arrays and ``meta/episode_ends``, then publish the zip."""
        if self._cursor != self.total or not self._ends or self._ends[-1] != self.total:
            self.abort()
            raise ValueError(f"wrote {self._cursor} of {self.total} frames in closed episodes")
        for name in sorted(self._lowdim):
            arr = np.concatenate(self._lowdim[name])
            self._data.create_array(name, data=arr, chunks=arr.shape, compressors=None, config=STORE_EVERY_CHUNK)
        self._meta.create_array("episode_ends", data=np.asarray(self._ends, dtype=np.int64), compressors=None,
                                config=STORE_EVERY_CHUNK)
        self._store.close()
        self._partial.commit()

    def abort(self) -> None:
        """Drop the partial zip."""
        self._store.close()
        self._partial.discard()

    def __enter__(self) -> UmiZarrWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_umi_meta(path: str | Path, *, task: str, task_name: str, scene: str, operator: str, session: str,
                   episodes: list[dict[str, Any]], fps: float = UMI_FPS) -> None:
    """Write ``dataset_meta.json`` (fps, camera/robot roles, task and session labels)."""
    atomic_write_json(path, {
        "format": META_FORMAT, "schema_version": 1, "fps": fps,
        "camera_roles": CAMERA_ROLES, "robot_roles": ROBOT_ROLES,
        "task": task, "task_name": task_name, "scene": scene, "operator": operator, "session": session,
        "episodes": episodes,
    })
