"""Input checks every converter runs on an episode: each failure is a named :class:`RejectedEpisode`."""

from __future__ import annotations

from typing import Any

import numpy as np

from umibridge.converters.base import RejectedEpisode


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
