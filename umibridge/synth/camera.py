"""Camera models of the synthetic world: pinhole (head cameras) and Kannala-Brandt fisheye (wrists).

Poses are camera-to-frame 4x4 transforms with OpenCV camera axes (x right, y down, z forward).
The fisheye model is OpenCV's ``cv2.fisheye`` (equidistant Kannala-Brandt, 4 coefficients):
``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``, with theta measured
from the optical axis through ``atan2`` so points beyond 90 degrees still project (as a GoPro
sees them); for points in front of the camera it equals ``cv2.fisheye.projectPoints``.

:class:`SensorLook` is what one camera does to its image after the optics: blur, exposure, white
balance, auto-exposure drift and sensor noise (the ``study`` world's view-specific nuisances).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """Camera-to-frame pose (OpenCV axes) at ``eye`` looking at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


@dataclass
class PinholeCamera:
    """Undistorted pinhole camera of ``width`` x ``height`` pixels with intrinsic ``K``."""

    K: np.ndarray
    width: int
    height: int
    near: float = 0.02

    model = "pinhole"

    @property
    def dist(self) -> np.ndarray:
        """Zero distortion (4,)."""
        return np.zeros(4)

    def project(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (M,2) of camera-frame points (M,3) and a mask of points that project validly."""
        z = P[:, 2]
        valid = z > self.near
        zs = np.where(valid, z, 1.0)
        uv = np.stack([self.K[0, 0] * P[:, 0] / zs + self.K[0, 2], self.K[1, 1] * P[:, 1] / zs + self.K[1, 2]], 1)
        return uv, valid


@dataclass
class FisheyeCamera:
    """Kannala-Brandt fisheye (``cv2.fisheye``) with intrinsic ``K`` and coefficients ``D`` (k1..k4)."""

    K: np.ndarray
    D: np.ndarray
    width: int
    height: int
    max_theta: float = 1.9  # rad (109 deg): the wrist GoPro's image circle reaches past 90 deg

    model = "fisheye_kb4"

    @property
    def dist(self) -> np.ndarray:
        """The four KB coefficients."""
        return np.asarray(self.D, float)

    def project(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (M,2) of camera-frame points (M,3) and a mask of points inside ``max_theta``."""
        rho = np.hypot(P[:, 0], P[:, 1])
        theta = np.arctan2(rho, P[:, 2])
        k1, k2, k3, k4 = self.D
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        scale = np.where(rho > 1e-9, theta_d / np.maximum(rho, 1e-9), 0.0)
        uv = np.stack([self.K[0, 0] * scale * P[:, 0] + self.K[0, 2], self.K[1, 1] * scale * P[:, 1] + self.K[1, 2]], 1)
        return uv, (theta < self.max_theta) & (np.linalg.norm(P, axis=1) > 1e-3)


def head_camera(width: int = 224, height: int = 224, hfov_deg: float = 90.0) -> PinholeCamera:
    """A square pinhole head camera with horizontal field of view ``hfov_deg``."""
    f = (width / 2) / np.tan(np.deg2rad(hfov_deg) / 2)
    return PinholeCamera(np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]]), width, height)


def wrist_fisheye(size: int = 224) -> FisheyeCamera:
    """The wrist GoPro at ``size`` px: ~72 px/rad, so the 224 px frame spans ~180 deg diagonally."""
    f = 72.0 * size / 224
    return FisheyeCamera(np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]]),
                         np.array([0.04, -0.012, 0.002, 0.0]), size, size)


@dataclass(frozen=True)
class SensorLook:
    """One camera's image pipeline for one episode: blur, exposure (with drift), white balance and noise.

    Applied in that order to the rendered frame (optics, then gain, then sensor noise). The noise of
    frame ``i`` is drawn from ``(seed, i)`` (``cv2.setRNGSeed``), so a frame's bytes depend on nothing
    but the look and ``i``.
    """

    gain: float = 1.0
    """exposure multiplier (2 ** stops)."""
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """per-channel (RGB) gain."""
    drift: float = 0.0
    """auto-exposure drift: the gain times ``1 + drift * sin(2 pi drift_hz t + drift_phase)``."""
    drift_hz: float = 0.0
    drift_phase: float = 0.0
    blur: float = 0.0
    """Gaussian blur sigma (px); 0: none."""
    noise: float = 0.0
    """per-pixel Gaussian noise std (8-bit levels); 0: none."""
    seed: int = 0

    def gain_at(self, t: np.ndarray | float) -> np.ndarray:
        """The exposure gain at episode times ``t`` (s), white balance excluded."""
        t = np.asarray(t, float)
        return self.gain * (1.0 + self.drift * np.sin(2 * np.pi * self.drift_hz * t + self.drift_phase))

    def apply(self, img: np.ndarray, t: float, frame: int) -> np.ndarray:
        """``img`` (H,W,3) uint8 as this camera records it at time ``t`` (frame ``frame``)."""
        x = img.astype(np.float32)
        if self.blur > 0:
            x = cv2.GaussianBlur(x, (0, 0), self.blur)
        x *= (float(self.gain_at(t)) * np.asarray(self.white_balance, np.float32)).astype(np.float32)
        if self.noise > 0:  # OpenCV's (thread-local) generator: twice as fast as numpy's here
            noise = np.empty_like(x)
            cv2.setRNGSeed((self.seed * 1_000_003 + frame) % (1 << 31))
            cv2.randn(noise, 0.0, self.noise)
            x += noise
        return (np.clip(x, 0, 255, out=x) + 0.5).astype(np.uint8)

    def record(self) -> dict:
        """The look as plain JSON values (ground truth)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}
