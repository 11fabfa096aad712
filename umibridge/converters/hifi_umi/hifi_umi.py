"""HiFi-UMI and UMI sessions (``<task>/<session>/dataset.zarr.zip``) -> LeRobot (``manipulation_features``).

* Any ``*.zarr.zip`` under ``--src`` is a session: HiFi-UMI's ``dataset.zarr.zip`` with its optional
  ``dataset_meta.json`` sidecar, or a plain UMI replay buffer as UMI's own pipeline writes it (no
  sidecar: the task comes from the folder or zip name or ``--task``, the rate from ``--source_fps``).
* Views: HiFi-UMI has a head camera, the standard UMI rig only the two wrist cameras. ``--views auto``
  takes what the sessions hold; a dataset without a head camera has NO head feature (not a blank one).
* Episodes are split by ``meta/episode_ends`` (cumulative exclusive ends), which must agree
  with the data arrays; the JPEG-XL codec is registered before the zip is opened. A chunk the
  episode needs that is absent from the zip is rejected: zarr would read it as its fill value
  (all-zero poses).
* Only the frames an episode needs are decoded (one chunk per frame, read with the array's codec
  straight from the zip: :class:`FrameChunks`), never a whole array.
* The ~59.94 Hz capture is resampled onto ``k / fps``: poses by lerp + slerp
  (:func:`umibridge.geometry.interpolate_poses`), gripper linearly, images by nearest frame.
* robot0 = right, robot1 = left, camera roles from ``dataset_meta.json``; poses stay in the
  table-tag frame (the episode frame of UMI datasets).
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import os
import threading
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from umibridge.config import ConfigError
from umibridge.converters.base import Converter, Episode, EpisodeRef, RejectedEpisode, worst_outside
from umibridge.converters.checks import check_finite, check_increasing
from umibridge.converters.columns import manipulation_columns
from umibridge.converters.frames import decode_cameras_ahead, resize_frame
from umibridge.converters.hifi_umi.config_hifi_umi import HiFiUmiConfig, check_fps, check_roles
from umibridge.converters.names import natural_key, rel
from umibridge.converters.registry import register_converter
from umibridge.converters.resample import nearest_indices, resample_grid
from umibridge.formats.umi_zarr import gripper_width_range_m, register_jpegxl
from umibridge.geometry import interpolate_poses, pos_rotvec_to_pose
from umibridge.schema import CAMERA_ROLES, image_key, manipulation_features

META_NAME = "dataset_meta.json"
ZIP_NAME = "dataset.zarr.zip"
ZIP_SUFFIX = ".zarr.zip"
WRIST_ROLES = tuple(r for r in CAMERA_ROLES if r != "head")
_META_TYPES = {"fps": (int, float), "episodes": list, "camera_roles": dict, "robot_roles": dict,
               "task": str, "task_name": str, "scene": str, "operator": str, "session": str}


def read_session_meta(zip_path: Path) -> dict[str, Any]:
    """``dataset_meta.json`` beside a ``dataset.zarr.zip`` ({} when absent, always for other zip names).

    Raises ``bad_metadata`` for a sidecar that is not JSON, not an object, or has a field of the wrong
    type: the episodes of THAT session are rejected, the other sessions convert.
    """
    p = zip_path.parent / META_NAME
    if zip_path.name != ZIP_NAME or not p.is_file():
        return {}
    try:
        meta = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise RejectedEpisode("bad_metadata", f"{META_NAME}: {type(e).__name__}: {e}") from None
    if not isinstance(meta, dict):
        raise RejectedEpisode("bad_metadata", f"{META_NAME}: expected a JSON object, got {type(meta).__name__}")
    for key, types in _META_TYPES.items():
        value = meta.get(key)
        if value is not None and (not isinstance(value, types) or isinstance(value, bool)):
            raise RejectedEpisode("bad_metadata", f"{META_NAME}: {key!r} is {value!r}, expected {types}")
    for key in ("camera_roles", "robot_roles"):
        if not all(isinstance(v, str) for v in (meta.get(key) or {}).values()):
            raise RejectedEpisode("bad_metadata", f"{META_NAME}: {key!r} must map array names to role names")
    return meta


def session_zips(src: Path) -> list[Path]:
    """Every UMI replay buffer under ``src`` (``dataset.zarr.zip`` or ``<name>.zarr.zip``), sorted."""
    return sorted(p for p in Path(src).rglob(f"*{ZIP_SUFFIX}") if p.is_file())


def session_name(zip_path: Path, src: Path) -> str:
    """The session's name in episode ids: its folder (``<task>/<session>``), plus the zip's stem unless
    the zip is a ``dataset.zarr.zip``; a zip at the root of ``src`` is named after ``src`` or its stem.
    """
    folder = rel(zip_path.parent, src)
    parts = [] if folder == "." else [folder]
    if zip_path.name != ZIP_NAME:
        parts.append(zip_path.name[: -len(ZIP_SUFFIX)])
    return "/".join(parts) or Path(src).resolve().name


def _camera_roles(zip_path: Path, cfg: HiFiUmiConfig) -> dict[str, str] | None:
    """The session's camera roles; None when its sidecar or roles are invalid (its episodes are rejected in load)."""
    try:
        meta = read_session_meta(zip_path)
        roles = meta.get("camera_roles") or cfg.camera_roles
        check_roles(roles, meta.get("robot_roles") or cfg.robot_roles)
    except (RejectedEpisode, ConfigError):
        return None
    return roles


@functools.lru_cache(maxsize=4096)
def _zip_has(path: str, size: int, mtime_ns: int, member: str) -> bool | None:
    """Whether the zip holds ``member`` (None when the zip cannot be read); keyed by size and mtime."""
    try:
        with zipfile.ZipFile(path) as zf:
            return member in zf.NameToInfo
    except (OSError, zipfile.BadZipFile):
        return None


def session_has_head(zip_path: Path, cfg: HiFiUmiConfig) -> bool | None:
    """Whether the session holds its head camera's array.

    None: the zip is unreadable, or its ``dataset_meta.json`` is malformed or maps an array to a role
    that does not exist (``"camera2_rgb": "tail"``); that session's units are rejected in ``load`` and do
    not take part in the tree's head-camera decision (:func:`camera_views`).
    """
    roles = _camera_roles(zip_path, cfg)
    if roles is None:
        return None
    head = [key for key, role in roles.items() if role == "head"]
    if not head:
        return False
    st = zip_path.stat()
    return _zip_has(str(zip_path), st.st_size, st.st_mtime_ns, f"data/{head[0]}/.zarray")


def camera_views(cfg: HiFiUmiConfig) -> tuple[str, ...]:
    """The camera roles the dataset holds: all three, or the wrists only (standard UMI rig).

    ``auto`` takes the sessions' own: a tree where some sessions have a head camera and others do not is a
    :class:`ConfigError` (one dataset has one schema), naming ``--views all`` / ``--views wrists``. Sessions
    whose roles are invalid or whose zip is unreadable are left out of that decision (their episodes are
    rejected one by one).
    """
    if cfg.views != "auto":
        return CAMERA_ROLES if cfg.views == "all" else WRIST_ROLES
    has = {rel(zp, cfg.src): session_has_head(zp, cfg) for zp in session_zips(cfg.src)}
    with_head = sorted(k for k, v in has.items() if v is True)
    without = sorted(k for k, v in has.items() if v is False)
    if with_head and without:
        raise ConfigError(
            f"{len(with_head)} sessions have a head camera ({', '.join(with_head[:3])}...) and {len(without)} do "
            f"not ({', '.join(without[:3])}...): pass --views all (reject the sessions without one) or --views "
            "wrists (convert the wrist cameras of every session)")
    return WRIST_ROLES if without else CAMERA_ROLES


def _identity(path: Path) -> tuple[str, int, int, int]:
    """Cache key of an open zip: the file's path, size and mtime, and this process.

    The process id, because a forked worker shares its parent's file offsets: it opens its own handles.
    """
    try:
        st = path.stat()
    except OSError as e:
        raise RejectedEpisode("unreadable_input", f"{path.name}: {type(e).__name__}: {e}") from None
    return str(path), st.st_size, st.st_mtime_ns, os.getpid()


def open_replay_buffer(zip_path: Path):
    """Open a UMI zarr zip read-only, codecs registered; raises ``unreadable_input``/``missing_key``.

    The group is shared by the session's episodes in this process (see :func:`_open_group`).
    """
    return _open_group(*_identity(Path(zip_path)))


@functools.lru_cache(maxsize=2)
def _open_group(path: str, size: int, mtime_ns: int, pid: int):
    # Opening parses the zip's central directory, one entry per frame chunk: 0.1 s for 3 x 2,400 frames
    # (measured), and it was done once per EPISODE, i.e. quadratic in the session's length. The
    # arguments after ``path`` only key the cache (:func:`_identity`).
    register_jpegxl()
    name = Path(path).name
    try:
        store = zarr.storage.ZipStore(path, mode="r")
        return zarr.open_group(store, mode="r")
    except FileNotFoundError as e:  # zarr reports a zip without group metadata this way
        raise RejectedEpisode("missing_key", f"{name}: {e}") from None
    except Exception as e:  # noqa: BLE001 - BadZipFile, OSError, zarr errors: all mean "cannot read this zip"
        raise RejectedEpisode("unreadable_input", f"{name}: {type(e).__name__}: {e}") from None


class SharedZip:
    """A zip opened once per process and read by several threads.

    ``ZipFile`` reads share one file handle under its lock, but ``ZipFile.open`` counts its readers
    outside that lock; whole member reads go through our own lock instead (a stored chunk is a
    ~10 kB copy; the JPEG-XL decode runs outside it).
    """

    def __init__(self, path: str) -> None:
        self._zip = zipfile.ZipFile(path)
        self._lock = threading.Lock()

    def has(self, name: str) -> bool:
        """Whether member ``name`` is in the zip (the central directory is read at open)."""
        return name in self._zip.NameToInfo

    def read(self, name: str) -> bytes:
        """The bytes of member ``name`` (``KeyError`` when absent, as ``ZipFile.read``)."""
        with self._lock:
            return self._zip.read(name)


@functools.lru_cache(maxsize=2)
def _shared_zip(path: str, size: int, mtime_ns: int, pid: int) -> SharedZip:
    return SharedZip(path)  # keyed like _open_group


def _array(root, key: str):
    try:
        return root[key]
    except KeyError:
        raise RejectedEpisode("missing_key", f"zarr array {key!r} not found") from None


def check_chunks_stored(zf: SharedZip, arr, start: int, end: int) -> None:
    """Every chunk holding rows ``[start, end)`` of ``arr`` is in the zip; else ``missing_key``.

    Why: zarr reads an absent chunk as the array's fill value, so a chunk dropped from the zip would
    convert as all-zero poses. (Our writer and UMI's zarr 2 store every chunk, even all-zero ones.)
    """
    grid = [math.ceil(s / c) for s, c in zip(arr.shape, arr.chunks, strict=True)]
    c0 = arr.chunks[0]
    for coords in itertools.product(range(start // c0, math.ceil(end / c0)), *(range(g) for g in grid[1:])):
        key = f"{arr.path}/{arr.metadata.encode_chunk_key(coords)}"
        if not zf.has(key):
            raise RejectedEpisode("missing_key", f"{arr.path}: chunk {key.rsplit('/', 1)[1]} (rows from "
                                  f"{coords[0] * c0}) is not in the zip")


@register_converter
class HiFiUmiConverter(Converter):
    """HiFi-UMI bimanual gripper demos with a head camera."""

    name = "hifi_umi"
    # 5: gripper widths range-checked, a session with an unknown camera role rejected alone (valid sessions
    # convert as in 4; the bump re-checks units committed under 4); 4: plain UMI replay buffers (no sidecar,
    # wrist views only, chunked lowdim); 3: video stats over LeRobot's frame sample (writer.EpisodeVideoEncoder);
    # 2: exact stats
    version = "5"
    config_class = HiFiUmiConfig
    robot_type = "hifi_umi"
    card_kind = "hifi_umi"

    def features(self, cfg: HiFiUmiConfig) -> dict:  # noqa: D102
        return manipulation_features(cfg.hw, cameras=camera_views(cfg))

    def config_extras(self, cfg: HiFiUmiConfig) -> dict[str, Any]:  # noqa: D102 - the views ``auto`` resolved to
        return {"camera_views": list(camera_views(cfg))}

    def discover(self, cfg: HiFiUmiConfig) -> list[EpisodeRef]:  # noqa: D102
        camera_views(cfg)  # a tree mixing sessions with and without a head camera fails here, before any work
        refs = []
        for zp in session_zips(cfg.src):
            name = session_name(zp, cfg.src)
            meta = zp.parent / META_NAME
            sidecar = zp.name == ZIP_NAME and meta.is_file()
            files = (rel(zp, cfg.src), *((rel(meta, cfg.src),) if sidecar else ()))
            n = self._episode_count(zp)
            for k in range(max(n, 1)):
                refs.append(EpisodeRef(f"hifi_umi:{name}#{k}", files[0], files, index_in_file=k))
        return sorted(refs, key=lambda r: natural_key(r.episode_id))

    @staticmethod
    def _episode_count(zip_path: Path) -> int:
        try:  # a malformed sidecar: count from episode_ends, and every episode of it is rejected in load
            meta = read_session_meta(zip_path)
        except RejectedEpisode:
            meta = {}
        if isinstance(meta.get("episodes"), list) and meta["episodes"]:
            return len(meta["episodes"])
        try:  # no sidecar list: read the (tiny) episode_ends array's shape; an unreadable zip becomes one rejected unit
            return int(_array(open_replay_buffer(zip_path), "meta/episode_ends").shape[0])
        except RejectedEpisode:
            return 1

    def load(self, ref: EpisodeRef, cfg: HiFiUmiConfig) -> Episode:  # noqa: D102
        zip_path = Path(cfg.src) / ref.source_file
        meta = read_session_meta(zip_path)
        cam_roles = meta.get("camera_roles") or cfg.camera_roles
        robot_roles = meta.get("robot_roles") or cfg.robot_roles
        try:
            check_roles(cam_roles, robot_roles)
            src_fps = check_fps(meta["fps"], f"{META_NAME} fps") if meta.get("fps") is not None else cfg.source_fps
        except ConfigError as e:
            raise RejectedEpisode("bad_metadata", f"{META_NAME}: {e}") from None
        views = camera_views(cfg)
        if "head" in views and "head" not in cam_roles.values():
            raise RejectedEpisode("missing_key", f"no head camera in camera_roles {cam_roles} (--views wrists "
                                  "converts the wrist cameras only)")
        root = open_replay_buffer(zip_path)
        cams = {role: _array(root, f"data/{key}") for key, role in cam_roles.items() if role in views}
        low = {arm: {q: _array(root, f"data/{robot}_{q}") for q in ("eef_pos", "eef_rot_axis_angle", "gripper_width")}
               for robot, arm in robot_roles.items()}
        ends = np.asarray(_array(root, "meta/episode_ends")[:], dtype=np.int64)
        lengths = {f"camera {r}": a.shape[0] for r, a in cams.items()}
        lengths |= {f"{arm} {q}": a.shape[0] for arm, d in low.items() for q, a in d.items()}
        n_total = max(lengths.values())
        if len(set(lengths.values())) != 1:
            raise RejectedEpisode("stream_length_mismatch", f"data arrays disagree on length: {lengths}")
        listed = meta.get("episodes")
        if (len(ends) == 0 or ends[0] <= 0 or np.any(np.diff(ends) <= 0) or ends[-1] != n_total
                or (isinstance(listed, list) and listed and len(listed) != len(ends))):
            raise RejectedEpisode("episode_ends_mismatch",
                                  f"episode_ends {ends[:6].tolist()}... (E={len(ends)}) vs {n_total} frames"
                                  + (f" and {len(listed)} listed episodes" if isinstance(listed, list) else ""))
        k = ref.index_in_file
        if k is None or k >= len(ends):
            raise RejectedEpisode("episode_ends_mismatch", f"episode {k} not in episode_ends (E={len(ends)})")
        start, end = (int(ends[k - 1]) if k else 0), int(ends[k])
        for role, a in cams.items():
            if a.ndim != 4 or a.shape[3] != 3 or a.dtype != np.uint8:
                raise RejectedEpisode("bad_shape", f"camera {role}: {a.dtype} {a.shape}, expected uint8 (N,H,W,3)")

        zf = _shared_zip(*_identity(zip_path))
        T, grip = {}, {}
        for arm, d in low.items():
            for a in d.values():
                check_chunks_stored(zf, a, start, end)
            pos, rv, g = (np.asarray(d[q][start:end], dtype=np.float64) for q in ("eef_pos", "eef_rot_axis_angle",
                                                                                  "gripper_width"))
            if pos.shape != (end - start, 3) or rv.shape != (end - start, 3) or g.reshape(len(g), -1).shape[1] != 1:
                raise RejectedEpisode("bad_shape", f"{arm}: eef_pos {pos.shape}, rotvec {rv.shape}, gripper {g.shape}")
            for name, a in (("eef_pos", pos), ("eef_rot_axis_angle", rv), ("gripper_width", g)):
                check_finite(f"{arm} {name}", a)
            check_gripper_range(f"{arm} {d['gripper_width'].path}", g.reshape(-1), start)
            T[arm], grip[arm] = pos_rotvec_to_pose(pos, rv), g.reshape(-1)
        n = end - start
        if "data/timestamp" in root:
            check_chunks_stored(zf, root["data/timestamp"], start, end)
            src_t = np.asarray(root["data/timestamp"][start:end], dtype=np.float64)
            check_finite("timestamp", src_t, reason="non_monotonic_timestamps")
            check_increasing("timestamp", src_t)
            src_t = src_t - src_t[0]
        else:
            src_t = np.arange(n) / src_fps
        t_out = resample_grid(src_t[-1], cfg.fps)
        if len(t_out) < 2:
            raise RejectedEpisode("too_short", f"{n} source frames give {len(t_out)} frames at {cfg.fps} fps")
        idx = nearest_indices(src_t, t_out) + start
        chunks = {role: FrameChunks(zip_path, a) for role, a in cams.items()}
        T_out = {arm: interpolate_poses(src_t, T[arm], t_out) for arm in T}
        g_out = {arm: np.interp(t_out, src_t, grip[arm]) for arm in grip}
        labels = {k2: meta.get(k2) for k2 in ("task_name", "scene", "operator", "session")}
        labels["task_name"] = labels["task_name"] or session_name(zip_path, cfg.src).split("/")[0]
        take = None
        if isinstance(listed, list) and k < len(listed) and isinstance(listed[k], dict):
            take = listed[k].get("take")
        identity = {**labels, "episode_in_file": k, "take": take, "source_fps": src_fps, "source_frames": n,
                    "source_frame_range": [start, end]}
        task = meta.get("task") or cfg.task or labels["task_name"].replace("_", " ")
        return Episode(ref=ref, task=task, identity=identity, columns=manipulation_columns(T_out, g_out),
                       images=lambda: _frames(chunks, zip_path, idx, cfg.hw))


def check_gripper_range(name: str, width_m: np.ndarray, start: int) -> None:
    """Raise ``gripper_out_of_range`` naming the worst width outside the UMI gripper's opening range.

    The range is :func:`~umibridge.formats.umi_zarr.gripper_width_range_m` (0..0.09 m and 0.01 m of
    slack): a width in millimetres (a unit mix-up) or a diverged marker track would be written as is.
    """
    lo, hi = gripper_width_range_m()
    if (worst := worst_outside(width_m, lo, hi)) is not None:
        (i,), n_out = worst
        raise RejectedEpisode("gripper_out_of_range",
                              f"{name}[{start + i}] = {width_m[i]:g} m (frame {i} of the episode), the gripper "
                              f"opens [{lo:g}, {hi:g}] m ({n_out} frames out of range)")


class FrameChunks:
    """Read frames of one zarr image array whose chunks are single frames, decoding each chunk with
    the array's own codec straight from the zip.

    Why: zarr 3's async read path costs ~1 ms per chunk on top of the ~0.8 ms JPEG-XL decode of a
    224x224 frame (measured: 60 frames 0.050 s through the codec, 0.087-0.125 s through zarr); the
    decoded arrays are identical (same bytes, same numcodecs codec). Only plain layouts take this
    path (zarr v2, C order, chunks ``(1, H, W, 3)``, no filters); anything else falls back to zarr's
    ``oindex``. A missing frame chunk is rejected as ``image_unreadable`` (zarr would silently
    return fill values for it).
    """

    def __init__(self, zip_path: Path, arr) -> None:
        m = arr.metadata
        self.arr, self.zip_path, self.shape = arr, zip_path, tuple(arr.shape[1:])
        self.direct = (getattr(m, "zarr_format", None) == 2 and not m.filters and m.order == "C"
                       and tuple(m.chunks) == (1, *self.shape) and m.compressor is not None)
        sep = getattr(m, "dimension_separator", ".") or "."
        self.key = f"{arr.path}/{{}}" + sep.join(["", *("0" * len(self.shape))])

    def read(self, zf: SharedZip, indices: list[int]) -> list[np.ndarray]:
        """Decoded ``(H, W, 3)`` frames at ``indices``."""
        if not self.direct:
            for i in indices:
                check_chunks_stored(zf, self.arr, i, i + 1)
            return list(np.asarray(self.arr.oindex[indices]))
        codec = self.arr.metadata.compressor
        out = []
        for i in indices:
            try:
                raw = zf.read(self.key.format(i))
            except KeyError:
                raise RejectedEpisode("image_unreadable", f"{self.arr.path}: frame chunk {i} is missing") from None
            out.append(np.asarray(codec.decode(raw), dtype=np.uint8).reshape(self.shape))
        return out


def _frames(cams: dict[str, FrameChunks], zip_path: Path, idx: np.ndarray, hw: tuple[int, int]
            ) -> Iterator[dict[str, np.ndarray]]:
    """Decode the needed frames from the session's :class:`SharedZip`, a thread per camera (decode_cameras_ahead)."""
    roles = {image_key(role): role for role in cams}
    zf = _shared_zip(*_identity(zip_path))

    def decode(key: str, indices: list[int]) -> list[np.ndarray]:
        role = roles[key]
        try:
            raw = cams[role].read(zf, indices)
        except RejectedEpisode:
            raise
        except Exception as e:  # noqa: BLE001 - a corrupt chunk is the input's fault
            raise RejectedEpisode("image_unreadable", f"camera {role} frames {indices[:3]}...: "
                                  f"{type(e).__name__}: {e}") from None
        return [resize_frame(img, hw) for img in raw]

    yield from decode_cameras_ahead(dict.fromkeys(roles, idx), decode)
