"""A ``dataset.zarr.zip`` written the way the UMI project's own code writes one (not by our writer).

The call sequence follows UMI's ``scripts_slam_pipeline/07_generate_replay_buffer.py`` and its
``ReplayBuffer`` (``create_empty_zarr`` -> ``add_episode(data, compressors=None)`` per episode ->
``require_dataset`` per camera -> a per-frame image write -> ``save_to_store`` into a ``ZipStore``),
so the result has what that writer produces and ours does not: low-dimensional arrays chunked by the
FIRST episode's length (several chunks, a partial last one), ``meta/episode_ends`` rechunked as it
grows, float64 ``robot{k}_demo_start_pose``/``_demo_end_pose``, an empty root ``.zattrs``, and for the
standard rig only ``camera0_rgb``/``camera1_rgb``.

UMI pins zarr 2.16; this runs the same calls through zarr 3's v2 format. The calls that differ:

* ``zarr.group(store=zarr.MemoryStore())`` -> ``zarr.open_group(MemoryStore(), mode="w", zarr_format=2)``;
* ``group.zeros(name, ..., compressor=None)`` / ``require_dataset(..., compressor=JpegXl(level=99,
  numthreads=1))`` -> ``create_array`` / ``require_array`` with ``compressors=`` and ``fill_value=0``,
  and ``write_empty_chunks`` on (zarr 2 stores every chunk it is given; zarr 3 would skip all-zero ones);
* UMI's vendored ``JpegXl(level=99)`` is lossy; imagecodecs' own ``Jpegxl`` needs ``lossless=False`` for that;
* ``rechunk_recompress_array`` (``group.move`` + ``zarr.copy``) -> read, delete, create with the new chunks;
* ``zarr.copy_store(MemoryStore -> ZipStore)`` -> copying every key (zarr 3 has no ``copy_store``).
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
from test_convert_world import frame_image, smooth_poses

from umibridge.formats.umi_zarr import register_jpegxl
from umibridge.geometry import pose_to_pos_rotvec

UMI_RATE = 60000 / 1001
EVERY_CHUNK = {"write_empty_chunks": True}


def _time_chunks(shape: tuple[int, ...], dtype, target_bytes: float = 2e6) -> tuple[int, ...]:
    """UMI's default chunking of a (T, ...) low-dimensional array: whole rows, about 2 MB per chunk."""
    row = np.dtype(dtype).itemsize * math.prod(shape[1:])
    return (min(shape[0], math.ceil(target_bytes / row)), *shape[1:])


class OfficialStyleReplayBuffer:
    """The zarr calls of UMI's ``ReplayBuffer`` (zarr backend) that ``07_generate_replay_buffer.py`` uses."""

    def __init__(self) -> None:
        import zarr

        self.root = zarr.open_group(zarr.storage.MemoryStore(), mode="w", zarr_format=2)
        self.data = self.root.require_group("data")
        self.meta = self.root.require_group("meta")
        self.meta.create_array("episode_ends", shape=(0,), chunks=(1,), dtype=np.int64, compressors=None,
                               fill_value=0, config=EVERY_CHUNK)

    @property
    def n_steps(self) -> int:
        ends = self.meta["episode_ends"]
        return int(ends[-1]) if ends.shape[0] else 0

    def add_episode(self, episode: dict[str, np.ndarray]) -> None:
        n = len(next(iter(episode.values())))
        new_len = self.n_steps + n
        for key, value in episode.items():
            shape = (new_len, *value.shape[1:])
            if key not in self.data:  # created with the chunks of THIS (the first) episode
                arr = self.data.create_array(key, shape=shape, chunks=_time_chunks(value.shape, value.dtype),
                                             dtype=value.dtype, compressors=None, fill_value=0, config=EVERY_CHUNK)
            else:
                arr = self.data[key]
                arr.resize(shape)
            arr[-n:] = value
        ends = self.meta["episode_ends"]
        ends.resize((ends.shape[0] + 1,))
        ends[-1] = new_len
        if ends.chunks[0] < ends.shape[0]:  # UMI's rechunk_recompress_array(meta, 'episode_ends', 1.5 x length)
            values = ends[:]
            del self.meta["episode_ends"]
            self.meta.create_array("episode_ends", data=values, chunks=(int(len(values) * 1.5),), compressors=None,
                                   fill_value=0, config=EVERY_CHUNK)

    def require_camera(self, name: str, hw: tuple[int, int]):
        from imagecodecs.numcodecs import Jpegxl

        register_jpegxl()
        return self.data.require_array(name, shape=(self.n_steps, *hw, 3), chunks=(1, *hw, 3), dtype=np.uint8,
                                       compressors=Jpegxl(level=99, lossless=False, numthreads=1), fill_value=0,
                                       config=EVERY_CHUNK)

    def save_to_zip(self, path: Path) -> None:
        import zarr
        from zarr.core.buffer import default_buffer_prototype

        async def copy() -> None:
            dst = await zarr.storage.ZipStore.open(path, mode="w")
            async for key in self.root.store.list():
                await dst.set(key, await self.root.store.get(key, prototype=default_buffer_prototype()))
            dst.close()

        asyncio.run(copy())


def write_official_umi_zip(path: Path, lengths=(30, 26, 28), n_cameras: int = 2, hw=(32, 32), seed: int = 0
                           ) -> dict:
    """Write ``path`` as UMI's 07 script would for ``len(lengths)`` demos of a bimanual rig.

    Returns the ground truth: per episode ``{"T": {arm: (n,4,4)}, "g": {arm: (n,)}}`` (robot0 = right).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    rb = OfficialStyleReplayBuffer()
    truth = []
    for e, n in enumerate(lengths):
        t = np.arange(n) / UMI_RATE
        T = {"right": smooth_poses(n, t, seed + 10 * e), "left": smooth_poses(n, t, seed + 10 * e + 1)}
        g = {"right": 0.05 + 0.02 * np.sin(t), "left": 0.06 + 0.01 * np.cos(t)}
        episode = {}
        for k, arm in enumerate(("right", "left")):
            pos, rv = pose_to_pos_rotvec(T[arm])
            eef_pose = np.concatenate([pos, rv], axis=1)  # float64, as UMI's tcp_pose
            episode[f"robot{k}_eef_pos"] = pos.astype(np.float32)
            episode[f"robot{k}_eef_rot_axis_angle"] = rv.astype(np.float32)
            episode[f"robot{k}_gripper_width"] = g[arm][:, None].astype(np.float32)
            episode[f"robot{k}_demo_start_pose"] = np.repeat(eef_pose[:1], n, axis=0)
            episode[f"robot{k}_demo_end_pose"] = np.repeat(eef_pose[-1:], n, axis=0)
        rb.add_episode(episode)
        truth.append({"T": T, "g": g})
    for c in range(n_cameras):
        cam = rb.require_camera(f"camera{c}_rgb", hw)
        for i in range(rb.n_steps):  # one chunk per frame, each written once
            cam[i] = frame_image(*hw, i, c)
    rb.save_to_zip(path)
    return {"episodes": truth}
