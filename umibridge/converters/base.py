"""What every converter shares: the episode unit, the named rejection, the config base and the registry.

A converter is three small functions behind :class:`Converter`:

* ``discover(cfg)`` lists the episodes of a raw tree as :class:`EpisodeRef` units of work (cheap:
  file names and headers only);
* ``load(ref, cfg)`` checks ONE episode completely (keys, shapes, dtypes, finite values,
  strictly increasing timestamps, equal stream lengths) and returns an :class:`Episode` whose
  numeric columns are in memory and whose images are a lazy, streaming iterator, or raises
  :class:`RejectedEpisode` with a named reason;
* ``features(cfg)`` declares the LeRobot schema without touching any file.

The writer (:mod:`umibridge.converters.writer`) turns an :class:`Episode` into a LeRobot dataset
and the pipeline (:mod:`umibridge.converters.pipeline`) schedules, resumes and aggregates.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from umibridge.config import ConfigError, unknown_choice
from umibridge.executors import EXECUTORS
from umibridge.geometry import pack_arm, pose_to_pose9d, relative_to_previous

REJECTION_REASONS: frozenset[str] = frozenset(
    {
        "nan_pose",  # NaN/Inf in a pose, joint or gripper stream
        "non_monotonic_timestamps",  # a stream's timestamps do not strictly increase
        "stream_length_mismatch",  # streams of one episode disagree on length or time coverage
        "truncated_hdf5",  # h5py cannot open or read the file
        "mp4_unreadable",  # the container cannot be opened or decoded (e.g. no moov atom)
        "mp4_missing",  # an EgoDex hdf5 without its paired mp4
        "missing_key",  # a required group / array / attribute is absent
        "episode_ends_mismatch",  # UMI meta/episode_ends disagrees with the data arrays
        "bad_shape",  # an array's shape or dtype differs from the documented layout
        "image_unreadable",  # a stored JPEG / JPEG-XL frame does not decode
        "kinematics_config_mismatch",  # the Marvin file names a kinematics config we do not have
        "too_short",  # fewer than 2 frames after resampling (no action can be formed)
        "bad_metadata",  # a metadata sidecar is not JSON, has a field of the wrong type, or an implausible fps
        "unreadable_input",  # any other read failure of the raw input (message in `detail`)
        "joint_out_of_limits",  # a joint angle outside the kinematics config's limits
        "non_rigid_transform",  # a 4x4 transform whose rotation block is not a rotation (scale, shear, mirror)
        "bad_intrinsics",  # a camera matrix of the wrong shape, non-finite or with a non-positive focal length
        "bad_fps",  # a frame rate that is not finite or outside PLAUSIBLE_FPS
        "fps_mismatch",  # two files of one episode disagree on the frame rate
        "hdf5_missing",  # an EgoDex mp4 without its paired hdf5
    }
)


class RejectedEpisode(Exception):
    """An episode that fails input validation; recorded in ``exclusions.jsonl``, the rest convert.

    Args:
        reason: one of :data:`REJECTION_REASONS`.
        detail: a human-readable explanation (which key, which frame, which values).
    """

    def __init__(self, reason: str, detail: str) -> None:
        if reason not in REJECTION_REASONS:
            raise ValueError(f"unknown rejection reason {reason!r}")
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class EpisodeRef:
    """One unit of work: an episode and the files that define its content.

    Attributes:
        episode_id: the identity shared with the ground-truth sidecar (e.g. ``egodex:part1/pour/3``).
        source_file: the primary raw file, relative to the converter's ``src``.
        input_files: every file whose bytes define this episode, relative to ``src`` (hashed
            into the completion manifest).
        index_in_file: episode number inside a multi-episode file (UMI), else None.
    """

    episode_id: str
    source_file: str
    input_files: tuple[str, ...]
    index_in_file: int | None = None


@dataclass
class Episode:
    """A validated episode ready to be written.

    Attributes:
        ref: the unit it came from.
        task: the language instruction (LeRobot ``task`` column).
        identity: source identity for ``meta/umibridge/episodes.jsonl`` (task_name, scene,
            operator, session, plus source-specific extras).
        columns: non-video features, each ``(n_frames, D)`` float32.
        images: a callable returning a fresh iterator of ``{feature_key: HxWx3 uint8}`` dicts, one
            per output frame; it decodes lazily so memory stays bounded by a few frames.
    """

    ref: EpisodeRef
    task: str
    identity: dict[str, Any]
    columns: dict[str, np.ndarray]
    images: Callable[[], Iterator[dict[str, np.ndarray]]]

    @property
    def n_frames(self) -> int:
        """Number of output frames."""
        return int(next(iter(self.columns.values())).shape[0])


# Fields that say WHERE and HOW FAST to run, not WHAT to produce: excluded from the config hash,
# so changing them never invalidates finished work.
RUN_FIELDS = frozenset(
    {"src", "out", "staging", "workers", "tasks", "executor", "report", "slurm_partition", "slurm_time",
     "slurm_cpus_per_task", "slurm_mem_per_cpu", "encoder_threads", "overwrite", "keep_units"}
)
VCODECS = ("libsvtav1", "h264", "hevc", "h264_nvenc", "hevc_nvenc", "auto")


@dataclass
class ConvertConfig:
    """Options shared by every converter (each source extends it beside its reader).

    Attributes:
        src: the source's raw tree (e.g. ``RAW/egodex``).
        out: the LeRobot dataset to write (replaced atomically when finished).
        fps: output frame rate; streams are resampled onto ``k / fps`` (integer: LeRobot's rule).
        resolution: output frame size ``HxW`` (or one number for square frames).
        vcodec: LeRobot video codec: ``libsvtav1`` (LeRobot's default, smallest files) or ``h264``
            / ``hevc`` for datasets decoded on NVDEC GPUs (docs/engineering.md, "Performance anchors").
        workers: parallel conversion processes (datatrove local executor).
        tasks: number of datatrove shards (default: 1 for one worker, else ``4 * workers``; at most one per
            episode).
        executor: ``local``, ``slurm`` or ``ray`` (datatrove executors).
        staging: folder of per-episode units and manifests (default: ``.<out name>.staging`` beside out).
        repo_id: the repo id recorded in the dataset (and used by ``publish``).
        encoder_threads: threads per video encoder (None: the cores one rank has, see
            ``pipeline.default_encoder_threads``; the codec's default for one local worker). The
            thread count changes the bitstream, so the resolved count is part of the units' config hash.
        report: demo report to update (``umibridge.report``).
        overwrite: allow a run to replace an existing dataset with one of fewer episodes (without it,
            such a run is refused and the old dataset stays).
        keep_units: keep each unit's one-episode dataset in staging after the assembly (only their
            small manifests are kept otherwise): an added or changed episode then re-converts only
            itself, at the cost of the staging holding a second copy of the dataset.
    """

    src: Path = Path("raw")
    out: Path = Path("datasets/out")
    fps: int = 30
    resolution: str = "224x224"
    vcodec: str = "libsvtav1"
    workers: int = 1
    tasks: int | None = None
    executor: str = "local"
    staging: Path | None = None
    repo_id: str | None = None
    encoder_threads: int | None = None
    report: Path | None = None
    slurm_partition: str | None = None
    slurm_time: str = "08:00:00"
    slurm_cpus_per_task: int = 4
    slurm_mem_per_cpu: str = "1950M"
    overwrite: bool = False
    keep_units: bool = False

    def __post_init__(self) -> None:
        self.src, self.out = Path(self.src), Path(self.out)
        if not isinstance(self.fps, int) or self.fps <= 0:
            raise ConfigError(f"fps must be a positive integer (LeRobot stores integer fps), got {self.fps!r}")
        self.hw  # noqa: B018 - parse the resolution now to fail before any I/O
        if self.vcodec not in VCODECS:
            raise unknown_choice("vcodec", self.vcodec, VCODECS)
        if self.executor not in EXECUTORS:
            raise unknown_choice("executor", self.executor, EXECUTORS)
        if self.workers < 1:
            raise ConfigError(f"workers must be >= 1, got {self.workers}")

    @property
    def hw(self) -> tuple[int, int]:
        """The output ``(height, width)``."""
        text = str(self.resolution).lower().replace(" ", "")
        try:
            parts = [int(p) for p in text.split("x")]
        except ValueError:
            raise ConfigError(f"resolution must look like 224x224 or 224, got {self.resolution!r}") from None
        if len(parts) == 1:
            parts = parts * 2
        if len(parts) != 2 or min(parts) < 16 or any(p % 2 for p in parts):
            raise ConfigError(f"resolution must be two even sizes >= 16 (HxW), got {self.resolution!r}")
        return parts[0], parts[1]

    @property
    def staging_dir(self) -> Path:
        """Where per-episode units and datatrove logs live (kept between runs: it is the resume state)."""
        return Path(self.staging) if self.staging else self.out.with_name(f".{self.out.name}.staging")

    def content_fields(self) -> dict[str, Any]:
        """The fields that change the output: the config hash is computed from these only."""
        d = {k: v for k, v in dataclasses.asdict(self).items() if k not in RUN_FIELDS}
        d["resolution"] = list(self.hw)
        return d


class Converter:
    """Base class of a registered converter (see the module docstring)."""

    name: ClassVar[str] = ""
    version: ClassVar[str] = "0"
    config_class: ClassVar[type[ConvertConfig]] = ConvertConfig
    robot_type: ClassVar[str] = ""
    card_kind: ClassVar[str] = ""

    def features(self, cfg: ConvertConfig) -> dict[str, dict[str, Any]]:
        """The LeRobot ``features`` dict this converter writes."""
        raise NotImplementedError

    def discover(self, cfg: ConvertConfig) -> list[EpisodeRef]:
        """Every episode under ``cfg.src``, sorted by episode id."""
        raise NotImplementedError

    def load(self, ref: EpisodeRef, cfg: ConvertConfig) -> Episode:
        """Validate and prepare one episode; raises :class:`RejectedEpisode`."""
        raise NotImplementedError

    def config_extras(self, cfg: ConvertConfig) -> dict[str, Any]:
        """Extra content identity (e.g. the sha256 of a kinematics config) for the config hash."""
        return {}


CONVERTERS: dict[str, type[Converter]] = {}
# The built-in readers by module name: the contract imports none of them (each imports this module),
# and only the one asked for is loaded.
BUILTIN_CONVERTERS = {
    "egodex": "umibridge.converters.egodex.egodex",
    "hifi_umi": "umibridge.converters.hifi_umi.hifi_umi",
    "marvin": "umibridge.converters.marvin.marvin",
}
ALIASES = {"hifi-umi": "hifi_umi", "umi": "hifi_umi", "marvin-teleop": "marvin", "marvin_teleop": "marvin"}


def register_converter(cls: type[Converter]) -> type[Converter]:
    """Class decorator: make a converter available by ``cls.name`` (CLI, ``convert_all``)."""
    if not cls.name or cls.name in CONVERTERS:
        raise ValueError(f"converter name {cls.name!r} is empty or already registered")
    CONVERTERS[cls.name] = cls
    return cls


def get_converter(name: str) -> Converter:
    """An instance of the converter registered as ``name`` (``hifi-umi`` and ``hifi_umi`` both work)."""
    key = ALIASES.get(name, name)
    if key not in CONVERTERS and key in BUILTIN_CONVERTERS:
        importlib.import_module(BUILTIN_CONVERTERS[key])  # registers itself (@register_converter)
    if key not in CONVERTERS:
        raise unknown_choice("source", name, sorted(set(CONVERTERS) | set(BUILTIN_CONVERTERS)))
    return CONVERTERS[key]()


# ----------------------------------------------------------------------------- shared checks
def check_finite(name: str, arr: np.ndarray, reason: str = "nan_pose") -> None:
    """Raise :class:`RejectedEpisode` naming the first non-finite row of ``arr``."""
    a = np.asarray(arr)
    if a.dtype.kind in "fc":
        bad = ~np.isfinite(a.reshape(len(a), -1)).all(axis=1) if a.ndim else ~np.isfinite(a)
        if np.any(bad):
            raise RejectedEpisode(reason, f"{name}: non-finite values at rows {np.flatnonzero(bad)[:5].tolist()}")


RIGID_ATOL = 1e-2
"""Largest ``|R^T R - I|`` entry accepted as a rotation: float32 poses are orthonormal to ~1e-6; a
1 % scale error gives 2e-2, so scaled, sheared or mirrored transforms are caught with room to spare."""

PLAUSIBLE_FPS = (1.0, 1000.0)
"""Frame rates a recording can declare; outside this an ``fps`` field is a corrupt header, not a camera."""


def check_rigid(name: str, T: np.ndarray, atol: float = RIGID_ATOL) -> None:
    """Raise ``non_rigid_transform`` unless every ``(..., 4, 4)`` transform is a rotation + translation.

    The rotation block must be orthonormal within ``atol`` with determinant +1, and the last row
    ``[0, 0, 0, 1]``; the message names the first failing transform and how far off it is.
    """
    T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
    R = T[:, :3, :3]
    ortho = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    row = np.abs(T[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1)
    bad = (ortho > atol) | (det <= 0) | (row > atol)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise RejectedEpisode("non_rigid_transform",
                              f"{name}[{i}] is not a rigid transform: |R^T R - I| = {ortho[i]:.3g} (tolerance {atol}), "
                              f"det R = {det[i]:.3g}, last row {T[i, 3].round(4).tolist()} "
                              f"({int(bad.sum())} of {len(T)} transforms)")


def check_intrinsics(name: str, K: Any) -> None:
    """Raise ``bad_intrinsics`` unless ``K`` is a finite 3x3 pinhole matrix with positive focal lengths."""
    K = np.asarray(K)
    if K.shape != (3, 3) or K.dtype.kind not in "fi":
        raise RejectedEpisode("bad_intrinsics", f"{name}: expected a (3, 3) float matrix, got {K.dtype} {K.shape}")
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise RejectedEpisode("bad_intrinsics", f"{name}: expected finite [[fx,s,cx],[0,fy,cy],[0,0,1]] with "
                                                f"fx, fy > 0, got {K.round(4).tolist()}")


def check_fps(name: str, fps: float) -> None:
    """Raise ``bad_fps`` unless ``fps`` is finite and inside :data:`PLAUSIBLE_FPS`."""
    lo, hi = PLAUSIBLE_FPS
    if not (np.isfinite(fps) and lo <= fps <= hi):
        raise RejectedEpisode("bad_fps", f"{name} = {fps}, expected a frame rate in [{lo:g}, {hi:g}] Hz")


def check_increasing(name: str, t: np.ndarray) -> None:
    """Raise ``non_monotonic_timestamps`` unless ``t`` strictly increases."""
    t = np.asarray(t)
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.flatnonzero(d <= 0)[0])
        raise RejectedEpisode("non_monotonic_timestamps", f"{name}: t[{i + 1}]={t[i + 1]} <= t[{i}]={t[i]}")


def check_shape(name: str, arr: Any, shape: tuple[int | None, ...], kinds: str = "f") -> None:
    """Raise ``bad_shape`` unless ``arr`` has ``shape`` (None = any) and a dtype of kind in ``kinds``."""
    s = tuple(arr.shape)
    if len(s) != len(shape) or any(e is not None and e != g for e, g in zip(shape, s, strict=True)):
        raise RejectedEpisode("bad_shape", f"{name}: shape {s}, expected {shape}")
    if np.dtype(arr.dtype).kind not in kinds:
        raise RejectedEpisode("bad_shape", f"{name}: dtype {arr.dtype}, expected kind {kinds!r}")


def resample_grid(duration_s: float, fps: int) -> np.ndarray:
    """Output times ``k / fps`` covering ``[0, duration_s]`` (the last one not past the end)."""
    n = int(np.floor(duration_s * fps + 1e-6)) + 1
    return np.arange(n, dtype=np.float64) / fps


def nearest_indices(src_t: np.ndarray, query_t: np.ndarray) -> np.ndarray:
    """Index of the nearest ``src_t`` sample for each query time (images: nearest frame)."""
    src_t = np.asarray(src_t, dtype=np.float64)
    j = np.clip(np.searchsorted(src_t, query_t), 1, len(src_t) - 1)
    left_closer = (query_t - src_t[j - 1]) <= (src_t[j] - query_t)
    return np.where(left_closer, j - 1, j).astype(np.int64)


def manipulation_columns(T: dict[str, np.ndarray], gripper: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``observation.state``, ``observation.ee_pose`` and ``action`` from absolute poses (schema.py).

    Args:
        T: per arm ("left", "right") ``(N, 4, 4)`` absolute end-effector poses in the episode frame.
        gripper: per arm ``(N,)`` absolute opening, metres.
    """
    from umibridge.geometry import ARM_ORDER

    state, action, ee = [], [], []
    for arm in ARM_ORDER:
        Ta, g = np.asarray(T[arm], dtype=np.float64), np.asarray(gripper[arm], dtype=np.float64)
        rel = relative_to_previous(Ta)  # rel[t] = inv(T[t-1]) @ T[t]
        state.append(pack_arm(rel, g))
        nxt = np.concatenate([rel[1:], np.eye(4)[None]])  # action t: t -> t+1; the last row holds still (schema.py)
        g_next = np.concatenate([g[1:], g[-1:]])
        action.append(pack_arm(nxt, g_next))
        ee.append(pose_to_pose9d(Ta))
    return {
        "observation.state": np.concatenate(state, -1).astype(np.float32),
        "observation.ee_pose": np.concatenate(ee, -1).astype(np.float32),
        "action": np.concatenate(action, -1).astype(np.float32),
    }


DECODE_BLOCK = 16  # output frames per camera decoded per task: 2 blocks in flight = 32 frames per camera in memory


def decode_cameras_ahead(
    source_index: dict[str, np.ndarray], decode: Callable[[str, list[int]], list[np.ndarray]],
    block: int = DECODE_BLOCK,
) -> Iterator[dict[str, np.ndarray]]:
    """Per-frame ``{camera: image}`` dicts, decoding each camera on its own thread one block ahead.

    JPEG-XL (imagecodecs) and JPEG (OpenCV) decoders release the GIL, so the cameras decode in
    parallel while the caller hands the previous block to the encoders: on 2 cores, 90 JPEG-XL
    frames decode in 0.058 s on 3 threads against 0.102 s on one (measured), and with the decode
    on the caller's thread a one-worker HiFi-UMI conversion was bound by that one thread (67% of
    its samples). A source frame picked several times in a block (resampling to a higher rate, a
    camera slower than the output) is decoded once.

    Args:
        source_index: camera name -> source frame of each output frame (equal lengths); the names
            are the keys of every yielded dict.
        decode: ``decode(camera, indices)`` returns the images of the distinct, sorted source
            ``indices``; it must be thread-safe across cameras (two blocks of one camera may run at once).
        block: output frames per decode task.

    Raises:
        Whatever ``decode`` raises (e.g. ``RejectedEpisode``), at the block where it happened.
    """
    from concurrent.futures import ThreadPoolExecutor

    cameras = list(source_index)
    n_frames = len(source_index[cameras[0]]) if cameras else 0
    if n_frames <= 0:
        return

    def decode_block(cam: str, start: int) -> list[np.ndarray]:
        uniq, inverse = np.unique(source_index[cam][start:start + block], return_inverse=True)
        images = decode(cam, uniq.tolist())
        return [images[j] for j in inverse]

    with ThreadPoolExecutor(max_workers=len(cameras), thread_name_prefix="umibridge-decode") as pool:

        def submit(start: int) -> dict[str, Any]:
            return {cam: pool.submit(decode_block, cam, start) for cam in cameras}

        pending = submit(0)
        for start in range(0, n_frames, block):
            current, pending = pending, (submit(start + block) if start + block < n_frames else None)
            frames = {cam: future.result() for cam, future in current.items()}
            for j in range(min(block, n_frames - start)):
                yield {cam: frames[cam][j] for cam in cameras}


def resize_frame(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Centre-crop to the target aspect ratio, then area-resize (documented crop policy: no stretching)."""
    import cv2

    h, w = img.shape[:2]
    th, tw = hw
    if (h, w) == (th, tw):
        return np.ascontiguousarray(img)
    # Crop the longer side so the aspect matches: a 1920x1080 EgoDex frame keeps its central 1080x1080.
    if w * th > h * tw:
        cw = int(round(h * tw / th))
        x0 = (w - cw) // 2
        img = img[:, x0 : x0 + cw]
    elif w * th < h * tw:
        ch = int(round(w * th / tw))
        y0 = (h - ch) // 2
        img = img[y0 : y0 + ch]
    interp = cv2.INTER_AREA if img.shape[0] > th else cv2.INTER_LINEAR
    return np.ascontiguousarray(cv2.resize(img, (tw, th), interpolation=interp))


def video_frame_to_rgb(frame, hw: tuple[int, int]) -> np.ndarray:
    """A decoded PyAV frame as ``(H, W, 3)`` uint8 RGB at ``hw``, with :func:`resize_frame`'s crop policy.

    The frame is scaled in its own pixel format (yuv420p for mp4) to the smallest size that covers
    ``hw``, converted to RGB at that size, then centre-cropped. Converting the full frame to RGB and
    area-resizing it afterwards cost 4.3 ms per 1920x1080 frame against 0.7 ms (0.8 against 0.3 ms
    at 640x360; measured), with the same colours: converting after an RGB-space scale instead was
    1 level further off in red and blue. Scaling before cropping moves the crop edge by under one
    output pixel.
    """
    th, tw = hw
    h, w = frame.height, frame.width
    if (h, w) != (th, tw):
        scale = max(th / h, tw / w)
        sh, sw = max(th, int(round(h * scale))), max(tw, int(round(w * scale)))
        frame = frame.reformat(width=sw, height=sh, interpolation="AREA" if scale < 1 else "BILINEAR")
    img = frame.to_ndarray(format="rgb24")
    y0, x0 = (img.shape[0] - th) // 2, (img.shape[1] - tw) // 2
    return np.ascontiguousarray(img[y0 : y0 + th, x0 : x0 + tw])


def rel(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` as a POSIX string."""
    return Path(os.path.relpath(path, root)).as_posix()


def parse_session_name(session_name: str | None) -> dict[str, str | None]:
    """``"<operator>/<scene>/<session>"`` -> parts; anything else -> nulls (pairing treats them as unknown)."""
    parts = str(session_name).split("/") if session_name else []
    if len(parts) == 3 and all(parts):
        return {"operator": parts[0], "scene": parts[1], "session": parts[2]}
    return {"operator": None, "scene": None, "session": None}



def natural_key(text: str) -> list[Any]:
    """Sort key that orders ``.../2`` before ``.../10`` (episode indices follow raw numbering)."""
    import re

    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text)]


def attr_str(attrs: Any, key: str) -> str | None:
    """An HDF5 attribute as ``str`` (EgoDex attributes may be bytes), or None when absent/empty."""
    if key not in attrs:
        return None
    v = attrs[key]
    if isinstance(v, bytes):
        v = v.decode("utf-8", errors="replace")
    elif isinstance(v, np.ndarray) and v.shape == ():
        v = v.item()
        v = v.decode("utf-8", errors="replace") if isinstance(v, bytes) else v
    v = str(v).strip()
    return v or None
