"""EgoDex clips (``<part>/<task>/<i>.hdf5`` + ``<i>.mp4``) -> LeRobot, schema :func:`umibridge.schema.egodex_features`.

* Video: decoded frame by frame (PyAV), area-scaled in YUV to cover the output, converted to RGB
  and centre-cropped (:func:`~umibridge.converters.frames.video_frame_to_rgb`; a 1920x1080 clip
  keeps its central 1080x1080), so no whole mp4 is ever in memory.
* Poses: wrists (and optionally fingertips) in the CAMERA frame ``inv(T_camera) @ T_joint``;
  the camera pose relative to the clip's first camera frame (the ARKit world origin differs
  per session, docs/formats/public_sources.md). rot6d = first two ROWS.
* Language: ``llm_description`` / ``llm_description2`` chosen by ``which_llm_description`` for
  reversible tasks, else ``llm_description``, else the older ``description``, else the task name.
* No ``action`` column: EgoDex has no action labels.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import av
import h5py
import numpy as np

from umibridge.converters.base import Converter, Episode, EpisodeRef, RejectedEpisode
from umibridge.converters.checks import check_finite, check_intrinsics, check_rigid, check_shape
from umibridge.converters.egodex.config_egodex import EgoDexConfig
from umibridge.converters.frames import video_frame_to_rgb
from umibridge.converters.names import attr_str, natural_key, parse_session_name, rel
from umibridge.converters.registry import register_converter
from umibridge.converters.resample import nearest_indices, resample_grid
from umibridge.formats.egodex import FINGERTIPS
from umibridge.geometry import interpolate_poses, pose_inv, pose_to_pose9d
from umibridge.io import PARTIAL_SUFFIX
from umibridge.schema import HAND_ORDER, egodex_features, image_key


def task_text(attrs, task_folder: str) -> str:
    """The language instruction, following Apple's loader with the documented fallbacks."""
    if attr_str(attrs, "llm_type") == "reversible":
        which = attr_str(attrs, "which_llm_description") or "1"
        text = attr_str(attrs, "llm_description" if which == "1" else "llm_description2")
        if text:
            return text
    for key in ("llm_description", "description", "task"):
        if text := attr_str(attrs, key):
            return text
    return task_folder.replace("_", " ")


def probe_mp4(path: Path) -> tuple[int, float | None]:
    """``(frame count, fps)`` of an mp4 from its index; raises ``mp4_unreadable`` (e.g. no moov atom)."""
    try:
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            n = int(s.frames) or sum(1 for p in c.demux(s) if p.size > 0)
            return n, float(s.average_rate) if s.average_rate else None
    except (av.error.FFmpegError, OSError, IndexError) as e:
        raise RejectedEpisode("mp4_unreadable", f"{path.name}: {type(e).__name__}: {e}") from None


# Sources up to this size decode on one thread. At 640x360 a conversion ran 7% faster than with FFmpeg's
# frame threads (3.64 against 3.91 s, 5 alternating runs, 2 cores): the decode (0.65 ms per frame) is far
# cheaper than the 224x224 encode (1.9 ms), so its threads only added overhead. At 1920x1080 (EgoDex's
# size) one thread takes 11.3 ms per frame and frame threads 7.0 ms, so large sources keep them.
SINGLE_THREAD_DECODE_PIXELS = 500_000

FPS_MISMATCH_TOLERANCE = 0.005
"""Relative gap between the mp4's rate and the poses' rate still taken as one rate (29.97 against 30 is 0.1 %)."""


def decode_frames(path: Path, wanted: np.ndarray, hw: tuple[int, int], key: str) -> Iterator[dict[str, np.ndarray]]:
    """Yield ``{key: frame}`` for each source index in the non-decreasing ``wanted`` (streaming decode)."""
    k, m = 0, len(wanted)
    try:
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            if s.codec_context.width * s.codec_context.height > SINGLE_THREAD_DECODE_PIXELS:
                s.thread_type = "AUTO"  # frame threads: decoding a 1080p frame costs several encodes
            else:
                s.codec_context.thread_count = 1
            for i, fr in enumerate(c.decode(s)):
                if k >= m:
                    break
                if wanted[k] != i:
                    continue
                img = video_frame_to_rgb(fr, hw)
                while k < m and wanted[k] == i:
                    yield {key: img}
                    k += 1
    except av.error.FFmpegError as e:
        raise RejectedEpisode("mp4_unreadable", f"{path.name}: decode failed at frame {k}: {e}") from None
    if k < m:
        raise RejectedEpisode("stream_length_mismatch", f"{path.name}: video ended before source frame {wanted[k]}")


@register_converter
class EgoDexConverter(Converter):
    """EgoDex hdf5 + mp4 clips."""

    name = "egodex"
    version = "5"  # 5: rigid transforms, intrinsic, fps, orphans checked; 4: video stats over a frame sample
    config_class = EgoDexConfig
    robot_type = "egodex_hands"
    card_kind = "egodex"

    def features(self, cfg: EgoDexConfig) -> dict:  # noqa: D102
        return egodex_features(cfg.hw, fingertips=cfg.fingertips)

    def discover(self, cfg: EgoDexConfig) -> list[EpisodeRef]:  # noqa: D102
        # Pair by stem, extensions in any case, so a lone ``7.mp4`` or ``8.HDF5`` becomes a unit that
        # load() rejects by name instead of a file nobody ever mentions. Unfinished writes (``.partial``) are not clips.
        clips: dict[Path, dict[str, Path]] = {}
        for p in sorted(Path(cfg.src).rglob("*")):
            kind = p.suffix.lower()
            partial = any(part.endswith(PARTIAL_SUFFIX) for part in p.relative_to(cfg.src).parts)
            if kind in (".hdf5", ".mp4") and not partial and p.is_file():
                clips.setdefault(p.with_suffix(""), {}).setdefault(kind, p)
        refs = []
        for stem, files in clips.items():
            primary = files.get(".hdf5", files.get(".mp4"))
            names = tuple(rel(files[k], cfg.src) for k in (".hdf5", ".mp4") if k in files)
            refs.append(EpisodeRef(f"egodex:{rel(stem, cfg.src)}", rel(primary, cfg.src), names))
        return sorted(refs, key=lambda r: natural_key(r.episode_id))

    def load(self, ref: EpisodeRef, cfg: EgoDexConfig) -> Episode:  # noqa: D102
        h5_path = Path(cfg.src) / ref.source_file
        if h5_path.suffix.lower() == ".mp4":
            raise RejectedEpisode("hdf5_missing", f"{h5_path.name} has no {h5_path.stem}.hdf5 beside it")
        mp4 = Path(cfg.src) / ref.input_files[1] if len(ref.input_files) > 1 else h5_path.with_suffix(".mp4")
        if not mp4.is_file():
            raise RejectedEpisode("mp4_missing", f"{mp4.name} not found beside {h5_path.name}")
        joints = list(HAND_ORDER) + ([t for h in HAND_ORDER for t in FINGERTIPS[h[:-4]]] if cfg.fingertips else [])
        try:
            with h5py.File(h5_path, "r") as f:
                missing = [f"transforms/{j}" for j in ["camera", *joints] if f"transforms/{j}" not in f]
                if missing:
                    raise RejectedEpisode("missing_key", f"{h5_path.name}: {missing[:4]}")
                if "camera/intrinsic" not in f:
                    raise RejectedEpisode("missing_key", f"{h5_path.name}: camera/intrinsic")
                intrinsic = f["camera/intrinsic"][()]
                attrs = dict(f.attrs)
                T = {j: f[f"transforms/{j}"][()] for j in ["camera", *joints]}
                has_conf = all(f"confidences/{h}" in f for h in HAND_ORDER)
                conf = {h: f[f"confidences/{h}"][()] for h in HAND_ORDER} if has_conf else None
        except OSError as e:
            raise RejectedEpisode("truncated_hdf5", f"{h5_path.name}: {e}") from None
        n = len(T["camera"])
        for j, a in T.items():
            if len(a) != n:
                raise RejectedEpisode("stream_length_mismatch", f"transforms/{j} has {len(a)} rows, camera {n}")
            check_shape(f"transforms/{j}", a, (n, 4, 4))
            check_finite(f"transforms/{j}", a)
            check_rigid(f"transforms/{j}", a)
        check_intrinsics("camera/intrinsic", intrinsic)
        if conf is not None:
            for h, a in conf.items():
                if a.shape != (n,):
                    raise RejectedEpisode("stream_length_mismatch",
                                          f"confidences/{h} has shape {a.shape}, expected ({n},)")
                check_finite(f"confidences/{h}", a, reason="nan_pose")
        n_video, video_fps = probe_mp4(mp4)
        # The hdf5 has no clock: pose row i belongs to video frame i at the format's rate (source_fps).
        if video_fps and abs(video_fps - cfg.source_fps) > FPS_MISMATCH_TOLERANCE * cfg.source_fps:
            raise RejectedEpisode("fps_mismatch", f"{mp4.name} plays at {video_fps:g} fps; the hdf5's poses are one "
                                                  f"per frame at {cfg.source_fps:g} Hz")
        if n_video != n:
            raise RejectedEpisode("stream_length_mismatch", f"{mp4.name} has {n_video} frames, hdf5 {n} poses")
        if n < 2:
            raise RejectedEpisode("too_short", f"{n} frames")

        src_fps = video_fps or cfg.source_fps
        src_t = np.arange(n) / src_fps
        if abs(src_fps - cfg.fps) < 1e-3:
            t_out, idx = src_t, np.arange(n)
            Ti = {j: np.asarray(a, dtype=np.float64) for j, a in T.items()}
        else:  # resample: slerp/lerp poses, nearest frame for the image
            t_out = resample_grid(src_t[-1], cfg.fps)
            idx = nearest_indices(src_t, t_out)
            Ti = {j: interpolate_poses(src_t, np.asarray(a, dtype=np.float64), t_out) for j, a in T.items()}
        cam_inv = pose_inv(Ti["camera"])
        cols = {
            "observation.hand_pose": np.concatenate([pose_to_pose9d(cam_inv @ Ti[h]) for h in HAND_ORDER], -1),
            "observation.camera_pose": pose_to_pose9d(pose_inv(Ti["camera"][0])[None] @ Ti["camera"]),
            "observation.hand_confidence": (
                np.stack([np.interp(t_out, src_t, conf[h]) for h in HAND_ORDER], -1) if conf is not None
                else np.ones((len(t_out), 2))
            ),
        }
        if cfg.fingertips:
            tips = [(cam_inv @ Ti[t])[:, :3, 3] for h in HAND_ORDER for t in FINGERTIPS[h[:-4]]]
            cols["observation.fingertips"] = np.concatenate(tips, -1)
        cols = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in cols.items()}

        task_folder = Path(ref.source_file).parent.name
        session_name = attr_str(attrs, "session_name")
        identity = {
            "task_name": attr_str(attrs, "task") or task_folder, **parse_session_name(session_name),
            "session_name": session_name, "environment": attr_str(attrs, "environment"),
            "object": attr_str(attrs, "object"), "part": Path(ref.source_file).parts[0],
            "confidence_present": conf is not None, "source_fps": src_fps, "source_frames": n,
        }
        key = image_key("head")
        return Episode(ref=ref, task=task_text(attrs, task_folder), identity=identity, columns=cols,
                       images=lambda: decode_frames(mp4, idx, cfg.hw, key))
