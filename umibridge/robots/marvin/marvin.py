"""``MarvinRobot``: the Tianji Marvin as a LeRobot ``Robot`` (``--robot.type=marvin``).

Observations are the toolkit's common state (umibridge/schema.py): per arm the TCP pose
relative to the previous observation ``inv(T[t-1]) @ T[t]`` as ``[dp, r6d]`` plus the absolute
gripper opening, keys ``left.dx .. right.gripper`` (so ``hw_to_dataset_features`` yields the
dataset's ``observation.state`` names), and the three 224x224 views ``head``, ``left_wrist``,
``right_wrist``. Actions are the 20-D relative representation with the same keys.

Execution: relative action -> absolute TCP target ``T_base @ T_rel``
(:func:`umibridge.geometry.relative_backward`) -> IK seeded with the measured joints ->
:class:`~umibridge.robots.marvin.safety.SafetyGate` -> joint position command. Chunks
(:meth:`MarvinRobot.send_action_chunk`) follow UMI's timestamped execution
(docs/formats/public_sources.md, "UMI"): waypoint i is due at ``t_obs + i * dt``, waypoints already due
within 10 ms are dropped, the rest are scheduled ``action_latency_s`` early and interpolated
at the control rate by :meth:`MarvinRobot.control_step`.
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from lerobot.cameras.utils import make_cameras_from_configs
from lerobot.robots.robot import Robot
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from umibridge.formats.marvin_teleop import CameraCalibration
from umibridge.geometry import ARM_ORDER, interpolate_poses, pack_arm, relative_backward, relative_forward, unpack_arm
from umibridge.schema import ARM_FIELDS, CAMERA_ROLES

from .config_marvin import MarvinRobotConfig
from .controllers import MarvinConnectionError, MarvinController, SdkMarvinController, SimMarvinController
from .interference import InterferenceChecker, shoulder_offset_for
from .kinematics import IKFailure, MarvinKinematics, default_tool
from .safety import Rejection, SafetyEvent, SafetyGate, SafetyLog, degenerate_rotation

log = logging.getLogger(__name__)

VECTOR_KEYS: tuple[str, ...] = tuple(f"{arm}.{f}" for arm in ARM_ORDER for f in ARM_FIELDS)
"""Keys of the 20-D state and action, in vector order (left first)."""

UMI_EXEC_MARGIN_S = 0.01  # UMI eval_real.py: actions due within 10 ms are dropped


class MarvinSafetyStop(RuntimeError):
    """The robot was soft-stopped (controller fault or disconnect); reconnect to continue."""


class MarvinCameraError(RuntimeError):
    """The robot has no usable camera source for its backend (e.g. sim views of a size the renderer cannot make)."""


class SimulatedCameras(Protocol):
    """What the sim backend sees through: the three robot views of a simulated scene.

    Whoever runs the simulation may pass them in (``umibridge deploy`` and ``evaluate-policy`` pass the synthetic
    world's live tabletop, ``TabletopSim``); otherwise :func:`default_sim_cameras` builds it from ``config.sim``
    at :meth:`MarvinRobot.connect`, so stock LeRobot tools work on the sim backend without extra arguments.
    """

    def render(self, tcp_body: dict[str, np.ndarray], widths: dict[str, float], t: float) -> dict[str, np.ndarray]:
        """The views at TCP poses (body frame, metres), gripper openings (metres) and scene time ``t`` (s).

        Returns ``{"head", "left_wrist", "right_wrist"} -> (H, W, 3) uint8 RGB``.
        """
        ...

    def calibrations(self, T_flange_tcp: np.ndarray) -> dict[str, CameraCalibration]:
        """The views' intrinsics and mounts (head on the body, wrists on the flange)."""
        ...


def advance_scene(cameras: SimulatedCameras, tcp_body: dict[str, np.ndarray], widths: dict[str, float]) -> None:
    """Let a live simulated scene respond to the arms (objects grasped, carried, released), if it has ``advance``."""
    advance = getattr(cameras, "advance", None)
    if advance is not None:
        advance(tcp_body, widths)


SIM_RENDERER = "umibridge.synth.tabletop:TabletopSim"
"""The sim backend's default cameras, named, not imported: the synthetic world imports the Marvin's kinematics
(its robot demonstrations are solved with them), so the robot importing the world would make the two packages
depend on each other; the renderer is a run-time choice of the sim backend, not a part of the robot."""


def default_sim_cameras(cfg: MarvinRobotConfig) -> SimulatedCameras:
    """The sim backend's own cameras: the synthetic world's live tabletop (``TabletopSim``) of ``cfg.sim``.

    What a robot built by stock LeRobot (``make_robot_from_config``: ``lerobot-rollout``, ``lerobot-replay``)
    sees when no ``sim_cameras`` were passed: :data:`SIM_RENDERER`, imported only here, so the SDK backend
    never loads it.

    Raises:
        MarvinCameraError: the configured image size is not square (the renderer's views are).
    """
    shapes = {r: cfg.image_shape(r)[:2] for r in CAMERA_ROLES}
    sizes = {h for h, w in shapes.values() if h == w}
    if len(sizes) != 1 or len(set(shapes.values())) != 1:
        raise MarvinCameraError(f"the sim backend renders square views of one size, got (H, W) {shapes} "
                                "(set robot.image_size=[N,N], or sim cameras of one square size)")
    module, _, name = SIM_RENDERER.partition(":")
    renderer = getattr(importlib.import_module(module), name)
    return renderer(task=cfg.sim.task, scene=cfg.sim.scene, seed=cfg.sim.seed, size=sizes.pop())


def vector_to_dict(v: np.ndarray) -> dict[str, float]:
    """20-D vector -> ``{"left.dx": ..., "right.gripper": ...}``."""
    return {k: float(x) for k, x in zip(VECTOR_KEYS, np.asarray(v, dtype=np.float64), strict=True)}


def dict_to_vector(d: dict[str, float]) -> np.ndarray:
    """Inverse of :func:`vector_to_dict`; a missing key raises ``KeyError`` naming it."""
    missing = [k for k in VECTOR_KEYS if k not in d]
    if missing:
        raise KeyError(f"action is missing keys {missing[:4]}{'...' if len(missing) > 4 else ''}")
    return np.array([float(d[k]) for k in VECTOR_KEYS])


@dataclass
class ChunkSchedule:
    """Timestamped TCP waypoints of both arms (UMI ``schedule_waypoint`` semantics)."""

    times: np.ndarray
    poses: dict[str, np.ndarray]  # arm -> (N, 4, 4)
    gripper: np.ndarray  # (N, 2) left, right

    def at(self, t: float) -> tuple[dict[str, np.ndarray], dict[str, float]]:
        """Interpolated targets at ``t`` (clamped to the ends)."""
        if len(self.times) == 1:
            grip = {a: float(self.gripper[0, i]) for i, a in enumerate(ARM_ORDER)}
            return {a: self.poses[a][0] for a in ARM_ORDER}, grip
        poses = {a: interpolate_poses(self.times, self.poses[a], np.array([t]))[0] for a in ARM_ORDER}
        grip = {a: float(np.interp(t, self.times, self.gripper[:, i])) for i, a in enumerate(ARM_ORDER)}
        return poses, grip


class MarvinRobot(Robot):
    """Tianji Marvin CCS-M6 behind LeRobot's ``Robot`` interface.

    Args:
        config: the robot config.
        controller: an explicit backend (tests, drills); default built from ``config.backend``.
        start_joints: arm -> (7,) radians where the SIM starts (default ``config.home_joints_deg``).
        start_gripper: arm -> opening (metres) the SIM's grippers start at (default fully open, 0.08 m).
        kinematics: the kinematics of ``config.kinematics_config`` when the caller already loaded it
            (deploy solves the start pose's IK before connecting); default: loaded on first connect.
        sim_cameras: what the SIM backend's cameras see (default: :func:`default_sim_cameras` of the
            config, built on connect); unused with the SDK, whose cameras come from ``config.cameras``.
    """

    config_class = MarvinRobotConfig
    name = "marvin"

    def __init__(self, config: MarvinRobotConfig, controller: MarvinController | None = None,
                 start_joints: dict[str, np.ndarray] | None = None,
                 kinematics: MarvinKinematics | None = None, sim_cameras: SimulatedCameras | None = None,
                 start_gripper: dict[str, float] | None = None) -> None:
        super().__init__(config)
        self.config = config
        self.controller = controller
        self.start_joints = start_joints
        self.start_gripper = start_gripper
        self.cameras = make_cameras_from_configs(config.cameras) if config.backend == "sdk" else {}
        self.safety_log = SafetyLog(config.safety_log)
        self.kinematics = kinematics
        self.gate: SafetyGate | None = None
        self.step = 0
        self.stopped = False
        self._connected = False
        self.schedule: ChunkSchedule | None = None
        self.sim_cameras = sim_cameras

    # ------------------------------------------------------------------ features
    @property
    def observation_features(self) -> dict:
        """20 state floats (``left.dx`` .. ``right.gripper``) and the three camera roles."""
        return {**dict.fromkeys(VECTOR_KEYS, float), **{r: self.config.image_shape(r) for r in CAMERA_ROLES}}

    @property
    def action_features(self) -> dict:
        """The 20-D relative action, one float per key."""
        return dict.fromkeys(VECTOR_KEYS, float)

    # ------------------------------------------------------------------ lifecycle
    @property
    def is_connected(self) -> bool:
        """Whether the controller link is up."""
        return self._connected

    @property
    def is_calibrated(self) -> bool:
        """Always True: absolute encoders; the kinematics config is the calibration."""
        return True

    def calibrate(self) -> None:
        """No-op: the Marvin's joint zero is factory-set and the ``.MvKDCfg`` holds its kinematics.

        ``lerobot-calibrate --robot.type=marvin`` lands here and says so (nothing is written).
        """
        log.info("Marvin: nothing to calibrate (calibration not applicable: absolute encoders with a factory-set "
                 "joint zero; the kinematics config %s is the calibration)", self.config.kinematics_config)

    def connect(self, calibrate: bool = True) -> None:
        """Load the kinematics (unless given) and interference model, open the controller, enter position mode."""
        if self._connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected")
        cfg = self.config
        if cfg.backend == "sim" and self.sim_cameras is None:
            self.sim_cameras = default_sim_cameras(cfg)
        if self.kinematics is None:
            self.kinematics = MarvinKinematics(cfg.kinematics_config)
        interference = None
        if cfg.safety.check_interference:
            interference = InterferenceChecker(thresholds_mm=np.full(15, cfg.safety.interference_threshold_mm),
                                               shoulder_offset_mm=shoulder_offset_for(self.kinematics))
            log.info("interference check backend: %s (SDK probe error %.1f mm)", interference.backend,
                     interference.sdk_probe_error_mm)
        self.gate = SafetyGate(cfg.safety, self.kinematics.limits, cfg.control_period_s, interference)
        if self.controller is None:
            self.controller = self._make_controller()
        self.controller.connect()
        for cam in self.cameras.values():
            cam.connect()
        self._connected = True
        self.stopped = False
        if calibrate and not self.is_calibrated:
            self.calibrate()
        self.configure()
        fb = self.controller.read()
        self._q_cmd = {a: fb.q[a].copy() for a in ARM_ORDER}
        self._g_cmd = dict(fb.gripper)
        self._T_cmd = self._fk(fb.q)
        self._obs_T = dict(self._T_cmd)
        self._prev_obs_T: dict[str, np.ndarray] | None = None
        self._obs_t = fb.timestamp_s
        self._timeout_reported = False

    def _make_controller(self) -> MarvinController:
        cfg = self.config
        if cfg.backend == "sdk":
            return SdkMarvinController(cfg.ip)
        q0 = self.start_joints
        if q0 is None:
            home = np.deg2rad(np.asarray(cfg.home_joints_deg, dtype=np.float64))
            q0 = {"left": home[:7], "right": home[7:]}
        grip = {} if self.start_gripper is None else {"gripper0": dict(self.start_gripper)}
        return SimMarvinController(
            q0, {a: self.kinematics.limits[a].max_velocity for a in ARM_ORDER}, cfg.control_period_s,
            cfg.sim.joint_time_constant_s, cfg.sim.gripper_time_constant_s, cfg.sim.substeps, cfg.sim.realtime,
            **grip)

    def configure(self) -> None:
        """Joint position mode at ``config.velocity_ratio`` % speed."""
        self._require_connected()
        self.controller.configure(self.config.velocity_ratio)

    def disconnect(self) -> None:
        """Soft-stop the arms, then close cameras and the controller link."""
        if not self._connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        self._soft_stop("disconnect")
        for cam in self.cameras.values():
            if cam.is_connected:
                cam.disconnect()
        self.controller.disconnect()
        self._connected = False

    # ------------------------------------------------------------------ observation
    def _require_connected(self) -> None:
        if not self._connected:
            raise DeviceNotConnectedError(f"{self} is not connected")

    def _fk(self, q: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {a: self.kinematics.fk(a, q[a]) for a in ARM_ORDER}

    def get_observation(self, images: bool = True) -> dict:
        """State (relative to the previous observation, identity first; with ``config.state`` ``absolute`` the
        measured TCP pose), grippers, and camera frames.

        Args:
            images: read the cameras; a loop whose policy reads no image at this tick (it executes an
                action chunk) passes False. The sim scene's objects follow the arms either way.
        """
        self._require_connected()
        fb = self._guarded(self.controller.read)
        T = self._fk(fb.q)
        prev = self._prev_obs_T if self._prev_obs_T is not None else T
        pose = T if self.config.state == "absolute" else {a: relative_forward(T[a], prev[a]) for a in ARM_ORDER}
        blocks = {a: pack_arm(pose[a], fb.gripper[a]) for a in ARM_ORDER}
        obs: dict = vector_to_dict(np.concatenate([blocks[a] for a in ARM_ORDER]))
        self._prev_obs_T, self._obs_T, self._obs_t = T, T, fb.timestamp_s
        self.last_feedback = fb
        if self.cameras:
            if images:
                for role, cam in self.cameras.items():
                    obs[role] = cam.read_latest() if hasattr(cam, "read_latest") else cam.async_read()
        else:
            advance_scene(self.sim_cameras, T, fb.gripper)
            if images:
                obs.update(self.sim_cameras.render(T, fb.gripper, t=fb.timestamp_s))
        return obs

    @property
    def commanded_joints(self) -> dict[str, np.ndarray]:
        """Arm -> (7,) radians of the last command that reached the controller (a copy)."""
        self._require_connected()
        return {a: self._q_cmd[a].copy() for a in ARM_ORDER}

    @property
    def commanded_gripper(self) -> dict[str, float]:
        """Arm -> gripper opening (metres) of the last command that reached the controller."""
        self._require_connected()
        return dict(self._g_cmd)

    def camera_calibrations(self) -> dict[str, CameraCalibration]:
        """The cameras' calibrations as Marvin teleop files store them (wrists on the flange).

        Raises:
            MarvinCameraError: real cameras (their calibration is not known to the adapter yet).
        """
        if self.config.backend != "sim" or self.sim_cameras is None:
            raise MarvinCameraError("camera calibrations are known only for the simulated cameras; "
                                    "record real cameras with their calibration (not implemented yet)")
        tool = self.kinematics.tool if self.kinematics is not None else default_tool()
        return self.sim_cameras.calibrations(np.asarray(tool))

    def measured_tcp(self) -> dict[str, np.ndarray]:
        """TCP poses (body frame) of the latest feedback sample."""
        self._require_connected()
        return self._fk(self._guarded(self.controller.read).q)

    # ------------------------------------------------------------------ actions
    def _base_poses(self) -> dict[str, np.ndarray]:
        if self.config.relative_base == "measured":
            return dict(self._obs_T)
        base = {}
        for a in ARM_ORDER:
            gap = float(np.linalg.norm(self._T_cmd[a][:3, 3] - self._obs_T[a][:3, 3]))
            if gap > self.config.safety.max_base_divergence_m:
                self._event("base_reanchored", a, gap_m=round(gap, 4))
                base[a] = self._obs_T[a]
            else:
                base[a] = self._T_cmd[a]
        return base

    def send_action(self, action: dict) -> dict:
        """Execute one 20-D relative action for one control tick.

        Returns:
            The action actually applied: ``action`` itself, or the hold action (identity pose,
            current gripper) when the safety gate rejected it.
        """
        self._require_connected()
        vec = dict_to_vector(action)
        base = self._base_poses()
        targets, grip = {}, {}
        for a in ARM_ORDER:
            T_rel, g = unpack_arm(vec[_slice(a)])
            targets[a] = relative_backward(T_rel, base[a])
            grip[a] = float(g)
        self._last_action_t = self.controller.now()
        if self._execute(targets, grip):
            return action
        return self.hold_action()

    def hold_action(self) -> dict:
        """The relative action that keeps both arms where they are commanded."""
        return vector_to_dict(np.concatenate([pack_arm(np.eye(4), self._g_cmd[a]) for a in ARM_ORDER]))

    def send_joint_positions(self, q: dict[str, np.ndarray], gripper: dict[str, float] | None = None) -> bool:
        """Joint-space command (teleop, homing) through the same gate, minus IK; True if sent."""
        self._require_connected()
        grip = dict(self._g_cmd) if gripper is None else gripper
        fb = self._guarded(self.controller.read)
        rej = Rejection()
        self._check_fresh(fb, rej)
        self.gate.check_joints(q, self._q_cmd, rej)
        return self._commit_or_hold(rej, {a: np.asarray(q[a], np.float64) for a in ARM_ORDER}, grip, None)

    def move_joints(self, q_target: dict[str, np.ndarray], speed_fraction: float = 0.5,
                    gripper: dict[str, float] | None = None) -> int:
        """Ramp to ``q_target`` in joint space at ``speed_fraction`` of the joint speed cap; returns ticks.

        ``gripper`` (arm -> opening, metres) is commanded with every step of the ramp (default: the
        commanded openings stay).

        A target or speed that is not finite is refused whole: a ``non_finite`` safety event per arm (or for
        the speed), nothing is sent, and 0 ticks are returned. Each tick goes through
        :meth:`send_joint_positions` (the gate); the ramp stops at the first tick the gate refuses.

        Raises:
            ValueError: ``speed_fraction`` is finite but outside ``(0, 1]``.
        """
        self._require_connected()
        bad = {a: _non_finite(q_target[a]) for a in ARM_ORDER}
        if any(bad.values()) or not np.isfinite(speed_fraction):
            for a in ARM_ORDER:
                if bad[a]:
                    self._event("non_finite", a, field="move_joints.q_target", joints=bad[a])
            if not np.isfinite(speed_fraction):
                self._event("non_finite", None, field="move_joints.speed_fraction", value=str(speed_fraction))
            return 0
        if not 0 < speed_fraction <= 1:
            raise ValueError(f"speed_fraction must be in (0, 1], got {speed_fraction}")
        cap = min(self.config.safety.max_joint_speed_rad_s, *(float(self.kinematics.limits[a].max_velocity.min())
                                                              for a in ARM_ORDER))
        step = cap * speed_fraction * self.config.control_period_s
        start = {a: self._q_cmd[a].copy() for a in ARM_ORDER}
        span = max(float(np.abs(q_target[a] - start[a]).max()) for a in ARM_ORDER)
        n = max(1, int(np.ceil(span / step)))
        for k in range(1, n + 1):
            s = k / n
            if not self.send_joint_positions({a: start[a] + s * (q_target[a] - start[a]) for a in ARM_ORDER},
                                             gripper):
                break
        return n

    def send_action_chunk(self, chunk: np.ndarray, obs_timestamp: float | None = None, dt: float | None = None) -> int:
        """Schedule a UMI-style chunk: row i is relative to the observation-time base, due at ``t_obs + i*dt``.

        Args:
            chunk: (H, 20) relative actions (each relative to the SAME base pose).
            obs_timestamp: controller time of the observation the chunk was computed from
                (default: the latest observation's sample time).
            dt: spacing of the rows (default: the control period).

        Returns:
            The number of waypoints scheduled (after dropping the ones already due); 0 when the chunk is
            refused: a non-finite value in it, ``obs_timestamp`` or ``dt`` (a ``non_finite`` safety event),
            ``dt <= 0`` (``chunk_timing``) or a row that is no rotation (``degenerate_rotation``). A refused
            chunk leaves the current schedule as it was.

        Raises:
            ValueError: ``chunk`` is not ``(H, 20)`` (a caller's bug, not a command).
        """
        self._require_connected()
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[1] != len(VECTOR_KEYS):
            raise ValueError(f"chunk must be (H, {len(VECTOR_KEYS)}), got {chunk.shape}")
        t_obs = self._obs_t if obs_timestamp is None else float(obs_timestamp)
        dt = self.config.control_period_s if dt is None else float(dt)
        if self._refuse_chunk(chunk, t_obs, dt):
            return 0
        now = self.controller.now()
        times = t_obs + np.arange(len(chunk)) * dt
        keep = times > now + UMI_EXEC_MARGIN_S
        if not keep.any():  # UMI: nothing new -> take the last row, due one step from now
            keep[-1] = True
            times[-1] = now + dt
        base = self._base_poses()
        poses = {a: [] for a in ARM_ORDER}
        grip = []
        for row in chunk[keep]:
            for a in ARM_ORDER:
                T_rel, _ = unpack_arm(row[_slice(a)])
                poses[a].append(relative_backward(T_rel, base[a]))
            grip.append([row[_slice(a)][9] for a in ARM_ORDER])
        # Finite numbers can still make no pose (zero or parallel 6-D rotation columns), and the schedule's
        # slerp raises on it at the next control_step.
        rows = np.flatnonzero(keep).tolist()  # the chunk's own row numbers, for the event
        bad = {a: [rows[i] for i, T in enumerate(poses[a]) if degenerate_rotation(T)] for a in ARM_ORDER}
        if any(bad.values()):
            for a in ARM_ORDER:
                if bad[a]:
                    self._event("degenerate_rotation", a, field="send_action_chunk.chunk", rows=bad[a])
            return 0
        new_t = times[keep] - self.config.action_latency_s
        # Start from the current command so the first tick interpolates from where we are.
        t0 = min(now, new_t[0] - 1e-6)
        all_t = np.concatenate([[t0], new_t])
        self.schedule = ChunkSchedule(
            all_t, {a: np.stack([self._T_cmd[a], *poses[a]]) for a in ARM_ORDER},
            np.vstack([[self._g_cmd[a] for a in ARM_ORDER], grip]))
        self._last_action_t = now
        self._timeout_reported = False
        return int(keep.sum())

    def _refuse_chunk(self, chunk: np.ndarray, t_obs: float, dt: float) -> bool:
        """Record why a chunk cannot be scheduled (non-finite rows or times, ``dt <= 0``); True if refused."""
        refused = False
        for name, value in (("obs_timestamp", t_obs), ("dt", dt)):
            if not np.isfinite(value):
                self._event("non_finite", None, field=f"send_action_chunk.{name}", value=str(value))
                refused = True
        for a in ARM_ORDER:
            rows = _non_finite_rows(chunk[:, _slice(a)])
            if rows:
                self._event("non_finite", a, field="send_action_chunk.chunk", rows=rows)
                refused = True
        if np.isfinite(dt) and dt <= 0:
            self._event("chunk_timing", None, dt=dt)
            refused = True
        return refused

    def control_step(self) -> bool:
        """One control tick of the scheduled chunk; holds (and reports once) when it has run out."""
        self._require_connected()
        now = self.controller.now()
        t = now + self.config.control_period_s  # where the arm should be at the end of this tick
        if self.schedule is None or now > self.schedule.times[-1] + self.config.safety.command_timeout_s:
            if not self._timeout_reported:
                self._event("command_timeout", None, idle_s=round(now - getattr(self, "_last_action_t", now), 3))
                self._timeout_reported = True
            self._hold()
            return False
        targets, grip = self.schedule.at(t)
        return self._execute(targets, grip)

    # ------------------------------------------------------------------ execution core
    def _check_fresh(self, fb, rej: Rejection) -> None:
        age = self.controller.now() - fb.timestamp_s
        if age > self.config.safety.max_observation_age_s:
            rej.add("stale_observation", None, age_s=round(age, 4), cap_s=self.config.safety.max_observation_age_s)

    def _execute(self, targets: dict[str, np.ndarray], grip: dict[str, float]) -> bool:
        if self.stopped:
            raise MarvinSafetyStop("robot is soft-stopped; reconnect before sending commands")
        fb = self._guarded(self.controller.read)
        rej = Rejection()
        self._check_fresh(fb, rej)
        self.gate.check_cartesian(targets, self._T_cmd, rej)
        q = {}
        if not rej:
            for a in ARM_ORDER:
                try:
                    q[a] = self.kinematics.ik(a, targets[a], self._q_cmd[a])
                except IKFailure as e:
                    rej.add("ik_failure", a, message=str(e))
        if not rej:
            self.gate.check_joints(q, self._q_cmd, rej)
        return self._commit_or_hold(rej, q, grip, targets)

    def _commit_or_hold(self, rej: Rejection, q, grip, targets) -> bool:
        self.gate.check_gripper(grip, rej)
        if rej:
            for reason, arm, detail in rej.reasons:
                self._event(reason, arm, **detail)
            self._hold()
            return False
        gmax = self.config.safety.gripper_max_width_m
        grip = {a: float(np.clip(grip[a], 0.0, gmax)) for a in ARM_ORDER}
        self._guarded(self.controller.command, q, grip)
        self._q_cmd, self._g_cmd = {a: q[a].copy() for a in ARM_ORDER}, grip
        self._T_cmd = targets if targets is not None else self._fk(q)
        self.step += 1
        return True

    def _hold(self) -> None:
        """Re-send the last accepted (already checked) command: the arms stay put."""
        self._guarded(self.controller.command, self._q_cmd, self._g_cmd)
        self.step += 1

    def _guarded(self, fn, *args):
        if self.stopped:
            raise MarvinSafetyStop("robot is soft-stopped; reconnect before sending commands")
        try:
            return fn(*args)
        except MarvinConnectionError as e:
            self._event("controller_error", None, error=str(e))
            self._soft_stop("controller_error")
            raise MarvinSafetyStop(f"controller link failed: {e}") from e

    def _soft_stop(self, why: str) -> None:
        if self.stopped:
            return
        self.stopped = True
        try:
            self.controller.soft_stop()
        except Exception as e:  # the link may already be gone; the stop is still recorded
            log.error("soft stop could not reach the controller: %s", e)
        self._event("soft_stop", None, cause=why)

    def _event(self, reason: str, arm: str | None, **detail) -> None:
        t = self.controller.now() if self.controller is not None else 0.0
        self.safety_log.record(SafetyEvent(t=float(t), step=self.step, reason=reason, arm=arm, detail=detail))


def _non_finite(x) -> list[int]:
    """Indices of the non-finite entries of a flat vector (all of them when it is not numeric)."""
    try:
        v = np.asarray(x, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return [-1]
    return np.flatnonzero(~np.isfinite(v)).tolist()


def _non_finite_rows(x: np.ndarray) -> list[int]:
    """Rows of ``x`` (first axis) holding a non-finite value."""
    x = np.asarray(x, dtype=np.float64)
    return np.flatnonzero(~np.isfinite(x.reshape(len(x), -1)).all(axis=1)).tolist()


def _slice(arm: str) -> slice:
    o = ARM_ORDER.index(arm) * len(ARM_FIELDS)
    return slice(o, o + len(ARM_FIELDS))
