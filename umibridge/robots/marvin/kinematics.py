"""Marvin CCS-M6 bimanual kinematics in SI units, on the real vendor SDK (``pymarvin``).

The SDK speaks degrees and millimetres in each arm's own base frame; everything here speaks
radians and metres in the robot BODY frame (x forward, y left, z up, origin between the
shoulders). Arm "A" (SDK serial 0) is the LEFT arm and "B" (serial 1) the RIGHT arm
(docs/formats/public_sources.md, "Arms").

Mounting (documented in docs/formats/marvin_teleop.md): the shoulder joints sit at
y = +/-0.2145 m (the SDK's bundled interference model ``CordDef_CCSM6.Cord``), and each
base z axis points laterally outwards, consistent with the gravity vectors of the
kinematics config (left ``0, 9.81, 0``: base +y is down; right ``0, -9.81, 0``).
"""

from __future__ import annotations

import importlib.resources
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymarvin import FX_InvKineSolvePara, Marvin_Kine

from umibridge.geometry import ARM_ORDER, make_pose, pose_inv, rotvec_to_matrix

ARM_SERIAL = {"left": 0, "right": 1}
KINEMATICS_CONFIG_ENV = "UMIBRIDGE_MARVIN_CFG"
PACKAGED_KINEMATICS_CONFIG = "ccs_m6.MvKDCfg"
SHOULDER_OFFSET_M = 0.2145


def packaged_kinematics_config() -> Path:
    """The vendor's ``ccs_m6.MvKDCfg`` shipped inside the package (``vendor/``, with its LICENSE and NOTICE)."""
    resource = importlib.resources.files(__package__) / "vendor" / PACKAGED_KINEMATICS_CONFIG
    # pymarvin's C++ reader needs a path on disk; a setuptools wheel installs as plain files.
    return Path(str(resource))


def default_kinematics_config() -> Path:
    """``$UMIBRIDGE_MARVIN_CFG`` when set, else the packaged CCS-M6 config.

    Raises:
        KinematicsConfigError: ``$UMIBRIDGE_MARVIN_CFG`` names a file that does not exist.
    """
    env = os.environ.get(KINEMATICS_CONFIG_ENV)
    if not env:
        return packaged_kinematics_config()
    if not Path(env).is_file():
        raise KinematicsConfigError(f"${KINEMATICS_CONFIG_ENV}={env} is not a file; unset it to use the packaged "
                                    f"{PACKAGED_KINEMATICS_CONFIG}")
    return Path(env)


class KinematicsError(RuntimeError):
    """Base class of kinematics failures."""


class IKFailure(KinematicsError):
    """The SDK found no inverse-kinematics solution (unreachable, singular or out of range)."""


class KinematicsConfigError(KinematicsError):
    """The kinematics config could not be loaded or initialised."""


def default_mounts() -> dict[str, np.ndarray]:
    """Body-from-base transforms of both arms (see the module docstring)."""
    return {
        "left": make_pose(rotvec_to_matrix(np.array([-np.pi / 2, 0, 0])), np.array([0.0, SHOULDER_OFFSET_M, 0.0])),
        "right": make_pose(rotvec_to_matrix(np.array([np.pi / 2, 0, 0])), np.array([0.0, -SHOULDER_OFFSET_M, 0.0])),
    }


def default_tool() -> np.ndarray:
    """Flange-to-TCP transform of the UMI gripper: 0.15 m along the flange z axis."""
    return make_pose(np.eye(3), np.array([0.0, 0.0, 0.15]))


@dataclass
class JointLimits:
    """Per-arm joint limits read from the kinematics config (PNVA rows), radians."""

    lower: np.ndarray
    upper: np.ndarray
    max_velocity: np.ndarray  # rad/s
    max_acceleration: np.ndarray  # rad/s^2

    def violations(self, q: np.ndarray, margin: float = 0.0) -> list[int]:
        """Indices of joints outside ``[lower + margin, upper - margin]``."""
        q = np.asarray(q)
        return [int(i) for i in np.nonzero((q < self.lower + margin) | (q > self.upper - margin))[0]]


# The SDK keeps one global kinematics context per arm serial: serialise access to it.
_SDK_LOCK = threading.Lock()


@dataclass
class MarvinKinematics:
    """FK / IK of both Marvin arms through ``pymarvin.Marvin_Kine``.

    Args:
        config_path: a Marvin ``.MvKDCfg`` kinematics config (e.g. ``ccs_m6.MvKDCfg``).
        mounts: body-from-base transform per arm (default :func:`default_mounts`).
        tool: flange-to-TCP transform (default :func:`default_tool`); FK and IK are of the TCP.
    """

    config_path: str | Path
    mounts: dict[str, np.ndarray] = field(default_factory=default_mounts)
    tool: np.ndarray = field(default_factory=default_tool)

    def __post_init__(self) -> None:
        path = Path(self.config_path)
        if not path.is_file():
            raise KinematicsConfigError(f"kinematics config not found: {path}")
        self._kine: dict[str, object] = {}
        self._dh: dict[str, np.ndarray] = {}
        self.limits: dict[str, JointLimits] = {}
        with _SDK_LOCK:
            for arm, serial in ARM_SERIAL.items():
                k = Marvin_Kine()
                k.log_switch(0)
                cfg = k.load_config(serial, str(path))
                if cfg is None:
                    raise KinematicsConfigError(f"pymarvin could not parse {path}")
                ok = k.initial_kine(cfg["TYPE"][serial], cfg["DH"][serial], cfg["PNVA"][serial], cfg["BD"][serial])
                if not ok:
                    raise KinematicsConfigError(f"pymarvin could not initialise arm {arm} from {path}")
                pnva = np.asarray(cfg["PNVA"][serial], dtype=np.float64)
                self._dh[arm] = np.asarray(cfg["DH"][serial], dtype=np.float64)
                self.limits[arm] = JointLimits(
                    lower=np.deg2rad(pnva[:, 1]), upper=np.deg2rad(pnva[:, 0]),
                    max_velocity=np.deg2rad(pnva[:, 2]), max_acceleration=np.deg2rad(pnva[:, 3]),
                )
                self._kine[arm] = k
        self._tool_inv = pose_inv(self.tool)

    def shoulder_height_mm(self, arm: str) -> float:
        """DH d1 of ``arm``: distance from the arm base to the shoulder centre along base z, mm."""
        self._check_arm(arm)
        return float(self._dh[arm][0, 2])

    def _check_arm(self, arm: str) -> None:
        if arm not in ARM_ORDER:
            raise ValueError(f"unknown arm {arm!r}; expected one of {ARM_ORDER}")

    def fk(self, arm: str, q: np.ndarray) -> np.ndarray:
        """TCP pose in the body frame (metres) for joint angles ``q`` (7, radians)."""
        self._check_arm(arm)
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (7,):
            raise ValueError(f"fk expects 7 joint angles, got shape {q.shape}")
        with _SDK_LOCK:
            T = self._kine[arm].fk(np.rad2deg(q).tolist())
        if T is False:
            raise KinematicsError(f"pymarvin FK failed for arm {arm} at q={q}")
        T = np.asarray(T, dtype=np.float64)
        T[:3, 3] /= 1000.0
        return self.mounts[arm] @ T @ self.tool

    def fk_batch(self, arm: str, q: np.ndarray) -> np.ndarray:
        """:meth:`fk` over ``(N, 7)`` joint trajectories; returns ``(N, 4, 4)``."""
        return np.stack([self.fk(arm, qi) for qi in np.asarray(q)])

    def ik(self, arm: str, T_body_tcp: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
        """Joint angles (radians) reaching ``T_body_tcp``, the solution nearest ``q_ref``.

        Raises:
            IKFailure: no solution, or the SDK reports it out of range, or the solution is
                outside the configured joint limits.
        """
        self._check_arm(arm)
        T_base_flange = pose_inv(self.mounts[arm]) @ np.asarray(T_body_tcp, dtype=np.float64) @ self._tool_inv
        T_mm = T_base_flange.copy()
        T_mm[:3, 3] *= 1000.0
        sp = FX_InvKineSolvePara()
        sp.set_input_ik_target_tcp(T_mm.reshape(16).tolist())
        sp.set_input_ik_ref_joint(np.rad2deg(np.asarray(q_ref, dtype=np.float64)).tolist())
        with _SDK_LOCK:
            res = self._kine[arm].ik(sp)
        if res is False or bool(sp.m_Output_IsOutRange):
            raise IKFailure(f"no IK solution for arm {arm} (out_of_range={bool(sp.m_Output_IsOutRange)})")
        q = np.deg2rad(np.asarray(res.get_output_ret_joint(), dtype=np.float64))
        bad = self.limits[arm].violations(q)
        if bad:
            raise IKFailure(f"IK solution for arm {arm} violates joint limits at joints {bad}")
        return q

    def ik_trajectory(self, arm: str, T: np.ndarray, q0: np.ndarray) -> np.ndarray:
        """IK along ``(N, 4, 4)`` poses, each step seeded with the previous solution."""
        out, q = [], np.asarray(q0, dtype=np.float64)
        for Ti in np.asarray(T):
            q = self.ik(arm, Ti, q)
            out.append(q)
        return np.stack(out)
