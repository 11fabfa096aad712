"""Pose mathematics shared by every stage (numpy for data, torch for losses).

Conventions (docs/conventions.md is the long form):

* Poses are 4x4 homogeneous matrices ``T`` mapping points of the child frame into the parent
  frame; batches carry leading dimensions ``(..., 4, 4)``.
* Rotation vectors are axis * angle (radians); quaternions are scalar-LAST ``(x, y, z, w)``,
  as ``scipy.spatial.transform.Rotation`` uses.
* The 6-D rotation is the FIRST TWO ROWS of R, flattened row-major, exactly UMI's
  ``mat_to_rot6d`` (``diffusion_policy/common/pose_repr_util.py``). Some EgoDex ports use the
  first two COLUMNS; never mix the two (docs/formats/public_sources.md, "UMI").
* UMI's "relative" representation: forward ``inv(T_base) @ T``, backward ``T_base @ T_rel``.
* Per-arm 10-D vector ``[dp(3), r6d(6), g(1)]``; bimanual 20-D = ``[left(10), right(10)]``
  (LEFT FIRST, see :data:`ARM_ORDER`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ARM_ORDER: tuple[str, str] = ("left", "right")
"""Order of the arms in every bimanual vector of the toolkit: left first, then right."""

ARM_DIM = 10
BIMANUAL_DIM = 2 * ARM_DIM
IDENTITY_ROT6D = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])

_EPS = 1e-12


@dataclass(frozen=True)
class ArmSlices:
    """Named slices of one arm's 10-D block inside a 10-D or 20-D vector."""

    pos: slice
    rot6d: slice
    gripper: slice
    all: slice


def arm_slices(arm: str) -> ArmSlices:
    """Slices of ``arm`` ("left" or "right") inside a 20-D bimanual vector.

    Args:
        arm: one of :data:`ARM_ORDER`.

    Returns:
        The position, rot6d, gripper and whole-block slices.
    """
    if arm not in ARM_ORDER:
        raise ValueError(f"unknown arm {arm!r}; expected one of {ARM_ORDER}")
    o = ARM_ORDER.index(arm) * ARM_DIM
    return ArmSlices(slice(o, o + 3), slice(o + 3, o + 9), slice(o + 9, o + 10), slice(o, o + ARM_DIM))


# ----------------------------------------------------------------------------- rotations
def skew(v: np.ndarray) -> np.ndarray:
    """Batched cross-product matrix ``[v]_x`` of shape ``(..., 3, 3)``."""
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, batched, with a Taylor expansion near zero angle."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    theta = np.linalg.norm(rotvec, axis=-1)[..., None, None]
    K = skew(rotvec)
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a * K + b * (K @ K)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix to unit quaternion ``(x, y, z, w)`` with ``w >= 0`` (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    tr = np.trace(R, axis1=1, axis2=2)
    # Pick the numerically largest of w, x, y, z as the pivot for each matrix.
    cand = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], -1)
    pivot = np.argmax(cand, -1)
    q = np.empty((R.shape[0], 4))
    for k in range(4):
        m = pivot == k
        if not m.any():
            continue
        r = R[m]
        if k == 0:
            s = np.sqrt(np.maximum(1.0 + tr[m], _EPS)) * 2
            q[m] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s,
                             (r[:, 1, 0] - r[:, 0, 1]) / s, 0.25 * s], -1)
        else:
            i = k - 1
            j, l = (i + 1) % 3, (i + 2) % 3
            s = np.sqrt(np.maximum(1.0 + r[:, i, i] - r[:, j, j] - r[:, l, l], _EPS)) * 2
            out = np.empty((r.shape[0], 4))
            out[:, i] = 0.25 * s
            out[:, j] = (r[:, j, i] + r[:, i, j]) / s
            out[:, l] = (r[:, l, i] + r[:, i, l]) / s
            out[:, 3] = (r[:, l, j] - r[:, j, l]) / s
            q[m] = out
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return q.reshape(*batch, 4)


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Quaternion ``(x, y, z, w)`` (any norm > 0) to rotation matrix."""
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_to_rotvec(quat: np.ndarray) -> np.ndarray:
    """Quaternion ``(x, y, z, w)`` to rotation vector with angle in ``[0, pi]``."""
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = q * np.where(q[..., 3:4] < 0, -1.0, 1.0)
    s = np.linalg.norm(q[..., :3], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:4])
    small = s < 1e-8
    scale = np.where(small, 2.0 / np.maximum(q[..., 3:4], _EPS), angle / np.where(small, 1.0, s))
    return q[..., :3] * scale


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrix to rotation vector (via the quaternion; stable near 0 and pi)."""
    return quat_to_rotvec(matrix_to_quat(R))


def matrix_to_rot6d(R: np.ndarray) -> np.ndarray:
    """First two ROWS of R, flattened row-major (UMI ``mat_to_rot6d``): shape ``(..., 6)``."""
    R = np.asarray(R)
    return R[..., :2, :].reshape(*R.shape[:-2], 6)


def rot6d_to_matrix(d6: np.ndarray) -> np.ndarray:
    """Gram-Schmidt inverse of :func:`matrix_to_rot6d`: rows ``b1, b2, b3 = b1 x b2``."""
    d6 = np.asarray(d6, dtype=np.float64)
    a1, a2 = d6[..., :3], d6[..., 3:6]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), _EPS)
    a2 = a2 - (b1 * a2).sum(-1, keepdims=True) * b1
    b2 = a2 / np.maximum(np.linalg.norm(a2, axis=-1, keepdims=True), _EPS)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-2)


# ----------------------------------------------------------------------------- poses
def make_pose(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Assemble ``(..., 4, 4)`` poses from rotations ``(..., 3, 3)`` and positions ``(..., 3)``."""
    R = np.asarray(R, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    batch = np.broadcast_shapes(R.shape[:-2], p.shape[:-1])
    T = np.zeros((*batch, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def pose_inv(T: np.ndarray) -> np.ndarray:
    """Closed-form inverse of rigid transforms: ``[R^T, -R^T p]``."""
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_pose(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def pos_rotvec_to_pose(pos: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """UMI's ``pose_to_mat`` on ``[pos, rotvec]`` halves."""
    return make_pose(rotvec_to_matrix(rotvec), pos)


def pose_to_pos_rotvec(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pos_rotvec_to_pose`."""
    T = np.asarray(T, dtype=np.float64)
    return T[..., :3, 3].copy(), matrix_to_rotvec(T[..., :3, :3])


def pose_to_pose9d(T: np.ndarray) -> np.ndarray:
    """``[xyz(3), rot6d(6)]`` (UMI ``mat_to_pose10d`` without the gripper)."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[..., :3, 3], matrix_to_rot6d(T[..., :3, :3])], -1)


def pose9d_to_pose(v: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose_to_pose9d` (Gram-Schmidt on the rotation part)."""
    v = np.asarray(v, dtype=np.float64)
    return make_pose(rot6d_to_matrix(v[..., 3:9]), v[..., :3])


def relative_forward(T: np.ndarray, T_base: np.ndarray) -> np.ndarray:
    """UMI "relative" forward: ``inv(T_base) @ T`` (pose of T in the frame of T_base)."""
    return pose_inv(T_base) @ np.asarray(T, dtype=np.float64)


def relative_backward(T_rel: np.ndarray, T_base: np.ndarray) -> np.ndarray:
    """UMI "relative" backward (inference): ``T_base @ T_rel``."""
    return np.asarray(T_base, dtype=np.float64) @ np.asarray(T_rel, dtype=np.float64)


def relative_to_previous(T: np.ndarray) -> np.ndarray:
    """State representation: ``inv(T[t-1]) @ T[t]`` along axis 0, identity at t = 0.

    Args:
        T: ``(N, 4, 4)`` absolute poses of one arm over an episode.

    Returns:
        ``(N, 4, 4)`` relative poses; row 0 is the identity (no previous frame).
    """
    T = np.asarray(T, dtype=np.float64)
    out = np.empty_like(T)
    out[0] = np.eye(4)
    out[1:] = relative_forward(T[1:], T[:-1])
    return out


def integrate_relative(T0: np.ndarray, T_rel: np.ndarray) -> np.ndarray:
    """Inverse of :func:`relative_to_previous` given the first absolute pose."""
    out = np.empty_like(np.asarray(T_rel, dtype=np.float64))
    out[0] = T0
    for t in range(1, len(out)):
        out[t] = out[t - 1] @ T_rel[t]
    return out


def pack_arm(T_rel: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """Per-arm 10-D ``[dp(3), r6d(6), g(1)]`` from relative poses and absolute gripper widths."""
    g = np.asarray(gripper, dtype=np.float64)
    if g.ndim == np.ndim(T_rel) - 2:
        g = g[..., None]
    return np.concatenate([pose_to_pose9d(T_rel), g], -1)


def unpack_arm(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pack_arm`: ``(T_rel (..., 4, 4), gripper (...,))``."""
    v = np.asarray(v, dtype=np.float64)
    return pose9d_to_pose(v[..., :9]), v[..., 9]


def pack_bimanual(per_arm: dict[str, np.ndarray]) -> np.ndarray:
    """Concatenate per-arm 10-D blocks in :data:`ARM_ORDER` (left, right)."""
    missing = set(ARM_ORDER) - set(per_arm)
    if missing:
        raise KeyError(f"pack_bimanual needs both arms; missing {sorted(missing)}")
    return np.concatenate([np.asarray(per_arm[a]) for a in ARM_ORDER], -1)


def unpack_bimanual(v: np.ndarray) -> dict[str, np.ndarray]:
    """Split a 20-D vector into ``{"left": 10-D, "right": 10-D}``."""
    v = np.asarray(v)
    if v.shape[-1] != BIMANUAL_DIM:
        raise ValueError(f"expected last dim {BIMANUAL_DIM}, got {v.shape[-1]}")
    return {a: v[..., arm_slices(a).all] for a in ARM_ORDER}


def geodesic_distance_np(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """SO(3) geodesic angle (radians, in [0, pi]) between rotation batches (numpy)."""
    R = np.swapaxes(np.asarray(R1, dtype=np.float64), -1, -2) @ np.asarray(R2, dtype=np.float64)
    q = matrix_to_quat(R)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., :3], axis=-1), np.abs(q[..., 3]))


def slerp_rotations(times: np.ndarray, rotations: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Spherical interpolation of rotation matrices sampled at ``times`` onto ``query`` times.

    Query times outside ``[times[0], times[-1]]`` are clamped to the ends.
    """
    from scipy.spatial.transform import Rotation, Slerp

    q = np.clip(np.asarray(query, dtype=np.float64), times[0], times[-1])
    return Slerp(np.asarray(times, dtype=np.float64), Rotation.from_matrix(rotations))(q).as_matrix()


def interpolate_poses(times: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Linear position + slerp rotation interpolation of ``(N, 4, 4)`` poses (clamped ends)."""
    q = np.clip(np.asarray(query, dtype=np.float64), times[0], times[-1])
    pos = np.stack([np.interp(q, times, poses[:, k, 3]) for k in range(3)], -1)
    return make_pose(slerp_rotations(times, poses[:, :3, :3], q), pos)
