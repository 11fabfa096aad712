"""Teleop recording from the Marvin adapter into our Marvin teleop HDF5 (docs/formats/marvin_teleop.md).

:class:`MarvinTeleopRecorder` samples, once per control tick, the measured joints and
gripper openings, the last command the adapter sent and the three camera frames, then writes
one episode with the shared writer ``umibridge.formats.marvin_teleop.write_marvin_episode`` (so
the converter reads it like any other teleop log). Units on disk are the SDK's: degrees and
millimetres; int64 nanoseconds since the first sample.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from umibridge.formats.marvin_teleop import JPEG_QUALITY, ImageStream, MarvinEpisode, encode_jpeg, write_marvin_episode
from umibridge.geometry import ARM_ORDER
from umibridge.io import sha256_file


class MarvinTeleopRecorder:
    """Buffers one episode of a connected :class:`~umibridge.robots.marvin.marvin.MarvinRobot`.

    Memory is bounded by one episode (JPEG frames, ~10 kB each at 224x224).
    """

    def __init__(self, robot, task: str, task_name: str = "teleop", scene: str = "sim", operator: str = "sim",
                 session: str = "session_000", jpeg_quality: int = JPEG_QUALITY) -> None:
        self.robot, self.jpeg_quality = robot, jpeg_quality
        self.meta = {"task": task, "task_name": task_name, "scene": scene, "operator": operator, "session": session}
        self._t0: float | None = None
        self._t, self._q, self._w, self._qc, self._wc = [], [], [], [], []
        self._frames: dict[str, list[np.ndarray]] = {}

    def sample(self, observation: dict) -> None:
        """Record the state behind ``observation`` (call right after ``robot.get_observation()``)."""
        fb = self.robot.last_feedback
        if self._t0 is None:
            self._t0 = fb.timestamp_s
        t_ns = int(round((fb.timestamp_s - self._t0) * 1e9))
        if self._t and t_ns <= self._t[-1]:
            return  # a repeated (stale) sample carries no new information
        self._t.append(t_ns)
        self._q.append(np.rad2deg(np.concatenate([fb.q[a] for a in ARM_ORDER])))
        self._w.append([1000.0 * fb.gripper[a] for a in ARM_ORDER])
        q_cmd, g_cmd = self.robot.commanded_joints, self.robot.commanded_gripper
        self._qc.append(np.rad2deg(np.concatenate([q_cmd[a] for a in ARM_ORDER])))
        self._wc.append([1000.0 * g_cmd[a] for a in ARM_ORDER])
        for role in ("head", "left_wrist", "right_wrist"):
            self._frames.setdefault(role, []).append(encode_jpeg(observation[role], self.jpeg_quality))

    def __len__(self) -> int:
        return len(self._t)

    def write(self, path: str | Path, success: bool = True) -> Path:
        """Write the buffered episode atomically to ``path`` and return it.

        Raises:
            ValueError: fewer than two samples.
            umibridge.robots.marvin.marvin.MarvinCameraError: real cameras, whose calibration is unknown.
        """
        if len(self._t) < 2:
            raise ValueError("a teleop episode needs at least two samples")
        t = np.asarray(self._t, dtype=np.int64)
        cfg = self.robot.config
        h, w = cfg.image_shape("head")[:2]
        images = {r: ImageStream(t.copy(), f, w, h) for r, f in self._frames.items()}
        cams = self.robot.camera_calibrations()  # wrists on the flange, as the file wants them
        kin = self.robot.kinematics
        ep = MarvinEpisode(
            **self.meta, success=success, fps=float(cfg.control_rate_hz),
            kinematics_config=Path(cfg.kinematics_config).name,
            kinematics_config_sha256=sha256_file(cfg.kinematics_config),
            arms_t=t, qpos=np.asarray(self._q), grippers_t=t.copy(), width=np.asarray(self._w, dtype=np.float64),
            cmd_t=t.copy(), qpos_cmd=np.asarray(self._qc), width_cmd=np.asarray(self._wc, dtype=np.float64),
            images=images, cameras=cams, T_body_base=np.stack([kin.mounts[a] for a in ARM_ORDER]),
            T_flange_tcp=np.asarray(kin.tool))
        write_marvin_episode(path, ep)
        return Path(path)
