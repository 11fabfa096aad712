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

from umibridge.geometry import ARM_ORDER
from umibridge.io import sha256_file

from .kinematics import default_tool


class MarvinTeleopRecorder:
    """Buffers one episode of a connected :class:`~umibridge.robots.marvin.marvin.MarvinRobot`.

    Memory is bounded by one episode (JPEG frames, ~10 kB each at 224x224).
    """

    def __init__(self, robot, task: str, task_name: str = "teleop", scene: str = "sim", operator: str = "sim",
                 session: str = "session_000", jpeg_quality: int = 90) -> None:
        self.robot, self.jpeg_quality = robot, jpeg_quality
        self.meta = {"task": task, "task_name": task_name, "scene": scene, "operator": operator, "session": session}
        self._t0: float | None = None
        self._t, self._q, self._w, self._qc, self._wc = [], [], [], [], []
        self._frames: dict[str, list[np.ndarray]] = {}

    def sample(self, observation: dict) -> None:
        """Record the state behind ``observation`` (call right after ``robot.get_observation()``)."""
        from umibridge.synth.render import encode_jpeg

        fb = self.robot.last_feedback
        if self._t0 is None:
            self._t0 = fb.timestamp_s
        t_ns = int(round((fb.timestamp_s - self._t0) * 1e9))
        if self._t and t_ns <= self._t[-1]:
            return  # a repeated (stale) sample carries no new information
        self._t.append(t_ns)
        self._q.append(np.rad2deg(np.concatenate([fb.q[a] for a in ARM_ORDER])))
        self._w.append([1000.0 * fb.gripper[a] for a in ARM_ORDER])
        self._qc.append(np.rad2deg(np.concatenate([self.robot._q_cmd[a] for a in ARM_ORDER])))
        self._wc.append([1000.0 * self.robot._g_cmd[a] for a in ARM_ORDER])
        for role in ("head", "left_wrist", "right_wrist"):
            self._frames.setdefault(role, []).append(encode_jpeg(observation[role], self.jpeg_quality))

    def __len__(self) -> int:
        return len(self._t)

    def write(self, path: str | Path, success: bool = True) -> Path:
        """Write the buffered episode atomically to ``path`` and return it."""
        from umibridge.formats.marvin_teleop import ImageStream, MarvinEpisode, write_marvin_episode

        if len(self._t) < 2:
            raise ValueError("a teleop episode needs at least two samples")
        t = np.asarray(self._t, dtype=np.int64)
        cfg = self.robot.config
        h, w = cfg.image_shape("head")[:2]
        images = {r: ImageStream(t.copy(), f, w, h) for r, f in self._frames.items()}
        cams = self._calibrations()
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

    def _calibrations(self) -> dict:
        cams = getattr(self.robot, "_sim_cameras", None)
        if cams is None:
            raise ValueError("camera calibrations are known only for the simulated cameras; "
                             "record real cameras with their calibration (not implemented yet)")
        tool = np.asarray(self.robot.kinematics.tool) if self.robot.kinematics is not None else default_tool()
        return cams.renderer.calibrations(tool)  # wrists on the flange, as the file wants them
