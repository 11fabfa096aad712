"""EgoDex episode writer: ``<i>.hdf5`` (poses, intrinsics, language) + ``<i>.mp4`` (30 fps video).

Field for field as docs/formats/public_sources.md (EgoDex) and docs/formats/raw_layouts.md: 69 float32
``transforms/<joint>`` (N,4,4) in the per-session ARKit world frame (``camera`` + 68 joints),
optional ``confidences/<joint>`` (N,), ``camera/intrinsic`` (3,3) and the ``llm_*`` attributes.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from umibridge.io import PARTIAL_SUFFIX, atomic_path

EGODEX_FPS = 30.0
REAL_RESOLUTION = (1920, 1080)
REAL_INTRINSIC = np.array([[736.6339, 0.0, 960.0], [0.0, 736.6339, 540.0], [0.0, 0.0, 1.0]], dtype=np.float32)
"""Apple's constant Vision Pro intrinsic for 1920x1080 (``get_camera_intrinsics``, formats.md 1.3)."""

_FINGER_PARTS = ("Metacarpal", "Knuckle", "IntermediateBase", "IntermediateTip", "Tip")
_THUMB_PARTS = ("Knuckle", "IntermediateBase", "IntermediateTip", "Tip")


def hand_joint_names(side: str) -> list[str]:
    """The 28 joints of one side (4 arm + 24 finger), Apple's ``skeleton_tfs.py`` order."""
    names = [f"{side}Shoulder", f"{side}Arm", f"{side}Forearm", f"{side}Hand"]
    names += [f"{side}Thumb{p}" for p in _THUMB_PARTS]
    for finger in ("Index", "Middle", "Ring", "Little"):
        names += [f"{side}{finger}Finger{p}" for p in _FINGER_PARTS]
    return names


BODY_JOINTS: list[str] = ["hip"] + [f"spine{i}" for i in range(1, 8)] + [f"neck{i}" for i in range(1, 5)]
EGODEX_JOINTS: list[str] = hand_joint_names("left") + hand_joint_names("right") + BODY_JOINTS
"""The 68 EgoDex joints (formats.md 1.4); with ``camera`` they are the 69 transforms."""
FINGERTIPS = {
    side: [f"{side}ThumbTip"] + [f"{side}{f}FingerTip" for f in ("Index", "Middle", "Ring", "Little")]
    for side in ("left", "right")
}
assert len(EGODEX_JOINTS) == 68


def scaled_intrinsic(width: int, height: int) -> np.ndarray:
    """Apple's intrinsic scaled to a smaller frame (same field of view, principal point = centre)."""
    s = width / REAL_RESOLUTION[0]
    if abs(height / REAL_RESOLUTION[1] - s) > 1e-6:
        raise ValueError(f"frame {width}x{height} is not 16:9")
    K = REAL_INTRINSIC.copy()
    K[0, 0] = K[1, 1] = REAL_INTRINSIC[0, 0] * s
    K[0, 2], K[1, 2] = width / 2.0, height / 2.0
    return K


def write_egodex_mp4(path: str | Path, frames: Iterable[np.ndarray], fps: float = EGODEX_FPS) -> int:
    """Encode RGB uint8 frames to an mp4v ``.mp4`` atomically; returns the frame count.

    OpenCV picks the container from the file extension, so the temporary file is
    ``<name>.partial/video.mp4`` (a ``.partial`` folder, which ``remove_orphan_partials`` cleans).
    """
    import cv2

    path = Path(path)
    tmp_dir = path.with_name(path.name + PARTIAL_SUFFIX)
    shutil.rmtree(tmp_dir, ignore_errors=True)
    tmp_dir.mkdir(parents=True)
    tmp = tmp_dir / "video.mp4"
    writer, n = None, 0
    try:
        for frame in frames:
            if writer is None:
                h, w = frame.shape[:2]
                writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
                if not writer.isOpened():
                    raise RuntimeError(f"OpenCV could not open an mp4v writer for {tmp}")
            writer.write(np.ascontiguousarray(frame[..., ::-1]))
            n += 1
        if writer is None:
            raise ValueError("no frames to write")
        writer.release()
        writer = None
        os.replace(tmp, path)
    finally:
        if writer is not None:
            writer.release()
        shutil.rmtree(tmp_dir, ignore_errors=True)
    return n


def write_egodex_hdf5(
    path: str | Path,
    transforms: Mapping[str, np.ndarray],
    intrinsic: np.ndarray,
    attrs: Mapping[str, str],
    confidences: Mapping[str, np.ndarray] | None = None,
) -> None:
    """Write an EgoDex pose file atomically.

    Args:
        path: the ``<i>.hdf5`` path.
        transforms: ``camera`` + the 68 :data:`EGODEX_JOINTS`, each (N,4,4) child-to-world, metres.
        intrinsic: (3,3) pinhole intrinsic of the mp4 frames.
        attrs: root attributes (``llm_type``, ``llm_description``... or the old ``description``).
        confidences: optional per-joint (N,) in [0, 1] (68 entries, no ``camera``); ``None`` omits the group.
    """
    import h5py

    expected = {"camera", *EGODEX_JOINTS}
    if set(transforms) != expected:
        raise ValueError(f"transforms must hold exactly camera + 68 joints; diff {sorted(expected ^ set(transforms))}")
    n = len(transforms["camera"])
    with atomic_path(path) as tmp, h5py.File(tmp, "w", track_order=True) as f:
        f.create_dataset("camera/intrinsic", data=np.asarray(intrinsic, dtype=np.float32))
        for name in ["camera", *EGODEX_JOINTS]:
            arr = np.asarray(transforms[name], dtype=np.float32)
            if arr.shape != (n, 4, 4):
                raise ValueError(f"transforms/{name} has shape {arr.shape}, expected {(n, 4, 4)}")
            f.create_dataset(f"transforms/{name}", data=arr)
        if confidences is not None:
            for name in EGODEX_JOINTS:
                f.create_dataset(f"confidences/{name}", data=np.asarray(confidences[name], dtype=np.float32))
        for k, v in attrs.items():
            f.attrs[k] = v
