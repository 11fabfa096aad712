"""Controller backends of the Marvin adapter behind one narrow interface.

:class:`MarvinController` is everything the adapter needs from a controller: read joint
feedback, command joint positions, soft-stop, disconnect, and the controller's clock. Two
backends implement it:

* :class:`SdkMarvinController`: the real controller through ``pymarvin.Marvin_Robot`` (the
  official clear-set-send workflow: ``clear_set`` -> ``set_*`` -> ``send_cmd``; degrees).
* :class:`SimMarvinController`: integrates commanded joints with a first-order lag and the
  config's joint speed limits, on a virtual clock (deterministic) or the wall clock.

Units at this interface are SI: radians, metres, seconds; the SDK backend converts.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pymarvin import DCSS, Marvin_Robot

from umibridge.geometry import ARM_ORDER

SDK_ARM = {"left": "A", "right": "B"}  # docs/formats/public_sources.md: A = serial 0 = left
POSITION_STATE = 1  # Marvin control states: 0 idle, 1 position, 2 PVT, 3 torque, 4 release
ERROR_STATE = 100


class MarvinConnectionError(ConnectionError):
    """The controller link failed (connect refused, feedback lost, command not delivered)."""


@dataclass
class JointFeedback:
    """One feedback sample.

    Attributes:
        q: arm -> (7,) measured joint angles, radians.
        gripper: arm -> measured opening, metres.
        timestamp_s: controller-clock time the sample was MEASURED (not read): a stale
            stream keeps an old timestamp.
    """

    q: dict[str, np.ndarray]
    gripper: dict[str, float]
    timestamp_s: float


class MarvinController(Protocol):
    """The narrow controller interface of :class:`~umibridge.robots.marvin.marvin.MarvinRobot`."""

    def connect(self) -> None:
        """Open the link; raise :class:`MarvinConnectionError` on failure."""

    def configure(self, velocity_ratio: int) -> None:
        """Enter joint position mode with the given speed/acceleration percentage."""

    def read(self) -> JointFeedback:
        """Latest feedback."""

    def command(self, q: dict[str, np.ndarray], gripper: dict[str, float]) -> None:
        """Send joint position targets (radians) and gripper openings (metres) for one control tick."""

    def soft_stop(self) -> None:
        """Stop both arms now (idempotent)."""

    def disconnect(self) -> None:
        """Close the link (idempotent)."""

    def now(self) -> float:
        """Controller clock, seconds."""


def require_finite_command(q: dict[str, np.ndarray], gripper: dict[str, float]) -> None:
    """Last line of defence below the safety gate: no NaN or inf reaches the wire.

    Raises:
        ValueError: naming the arm and whether its joints or its gripper are not finite.
    """
    for arm in ARM_ORDER:
        if not np.isfinite(np.asarray(q[arm], dtype=np.float64)).all():
            raise ValueError(f"{arm} joint command is not finite: {np.asarray(q[arm]).tolist()}")
        if not np.isfinite(float(gripper[arm])):
            raise ValueError(f"{arm} gripper command is not finite: {gripper[arm]}")


class SdkMarvinController:
    """The real Marvin controller through the ``pymarvin.Marvin_Robot`` facade.

    The facade has no gripper API (end tools are reached through a byte pass-through,
    docs/formats/public_sources.md), so gripper commands go to ``gripper_writer`` when one is given
    and are otherwise only echoed back as feedback.

    Args:
        ip: controller IPv4 address.
        facade: a ``Marvin_Robot``-compatible object (default: a new ``pymarvin.Marvin_Robot``;
            tests pass a recording fake).
        gripper_writer: optional ``(arm, width_m) -> None`` driver of the UMI gripper.
    """

    def __init__(self, ip: str, facade=None, gripper_writer: Callable[[str, float], None] | None = None) -> None:
        if facade is None:
            facade = Marvin_Robot()
        self.ip = ip
        self.robot = facade
        self.gripper_writer = gripper_writer
        self._connected = False
        self._last_serial: tuple[int, int] | None = None
        self._last_change_s = 0.0
        self._gripper = dict.fromkeys(ARM_ORDER, 0.0)
        self._dcss = DCSS()

    def connect(self) -> None:
        """Link to the controller and clear arm and servo errors (as the SDK showcases do)."""
        if not self.robot.connect(self.ip):
            raise MarvinConnectionError(f"cannot connect to the Marvin controller at {self.ip}")
        self._connected = True
        state = self.robot.subscribe(self._dcss)
        for arm, sdk in SDK_ARM.items():
            s = state["states"][ARM_ORDER.index(arm)]
            if s["err_code"] != 0 or s["cur_state"] == ERROR_STATE:
                self.robot.clear_set()
                self.robot.clear_error(sdk)
                self.robot.send_cmd()

    def configure(self, velocity_ratio: int) -> None:
        """Position mode on both arms with ``velocity_ratio`` % speed and acceleration."""
        self.robot.clear_set()
        for sdk in SDK_ARM.values():
            self.robot.set_state(sdk, POSITION_STATE)
            self.robot.set_vel_acc(sdk, int(velocity_ratio), int(velocity_ratio))
        self.robot.send_cmd()

    def read(self) -> JointFeedback:
        """``subscribe`` once; the sample time advances only when the frame serials do."""
        state = self.robot.subscribe(self._dcss)
        outs = state["outputs"]
        serial = (int(outs[0]["frame_serial"]), int(outs[1]["frame_serial"]))
        if serial != self._last_serial:
            self._last_serial, self._last_change_s = serial, self.now()
        q = {arm: np.deg2rad(np.asarray(outs[i]["fb_joint_pos"], dtype=np.float64)) for i, arm in enumerate(ARM_ORDER)}
        return JointFeedback(q, dict(self._gripper), self._last_change_s)

    def command(self, q: dict[str, np.ndarray], gripper: dict[str, float]) -> None:
        """One clear-set-send batch holding both arms' joint targets (degrees on the wire)."""
        require_finite_command(q, gripper)
        self.robot.clear_set()
        for arm, sdk in SDK_ARM.items():
            self.robot.set_joint_cmd_pose(sdk, [float(x) for x in np.rad2deg(q[arm])])
        self.robot.send_cmd()
        for arm in ARM_ORDER:
            if self.gripper_writer is not None:
                self.gripper_writer(arm, float(gripper[arm]))
            self._gripper[arm] = float(gripper[arm])

    def soft_stop(self) -> None:
        """The SDK's software stop of both arms (``OnEMG_AB``)."""
        if self._connected:
            self.robot.soft_stop("AB")

    def disconnect(self) -> None:
        """Release the controller link."""
        if self._connected:
            self.robot.release_robot()
            self._connected = False

    def now(self) -> float:
        """Host monotonic clock."""
        return time.monotonic()

class SimMarvinController:
    """Simulated Marvin: commanded joints reached through a first-order lag with speed limits.

    Each arm follows ``dq/dt = (q_cmd - q) / tau`` clipped to the config's joint speeds
    (``max_velocity`` of the kinematics config), integrated in ``substeps`` per tick. With the
    virtual clock every :meth:`command` is one control period, so LeRobot's record loop, the
    deploy loop and tests are deterministic and run as fast as the CPU allows.

    Fault injection (for tests and drills): :meth:`freeze_feedback` makes the feedback stale,
    :meth:`fail_after` makes the link fail after ``n`` more commands.
    """

    def __init__(self, q0: dict[str, np.ndarray], max_velocity: dict[str, np.ndarray], period_s: float,
                 joint_time_constant_s: float = 0.02, gripper_time_constant_s: float = 0.05, substeps: int = 4,
                 realtime: bool = False, gripper0: float | dict[str, float] = 0.08) -> None:
        self.q = {a: np.asarray(q0[a], dtype=np.float64).copy() for a in ARM_ORDER}
        self.q_cmd = {a: v.copy() for a, v in self.q.items()}
        self.g = {a: float(gripper0[a] if isinstance(gripper0, dict) else gripper0) for a in ARM_ORDER}
        self.g_cmd = dict(self.g)
        self.vmax = {a: np.asarray(max_velocity[a], dtype=np.float64) for a in ARM_ORDER}
        self.period_s, self.substeps = period_s, substeps
        self.tau, self.tau_g = joint_time_constant_s, gripper_time_constant_s
        self.realtime = realtime
        self._t = 0.0
        self._t0_wall = time.monotonic()
        self._t_integrated = 0.0
        self.connected = False
        self.soft_stopped = False
        self.commands: list[dict[str, np.ndarray]] = []  # every command that reached the "hardware"
        self._frozen: JointFeedback | None = None
        self._fail_in: int | None = None

    # -- fault injection -------------------------------------------------------------
    def freeze_feedback(self) -> None:
        """From now on :meth:`read` repeats the current sample (a stalled feedback stream)."""
        self._frozen = self._sample()

    def fail_after(self, n_commands: int) -> None:
        """The link drops after ``n_commands`` more commands."""
        self._fail_in = int(n_commands)

    # -- interface -------------------------------------------------------------------
    def connect(self) -> None:
        """Start the simulated link."""
        self.connected = True
        self.soft_stopped = False

    def configure(self, velocity_ratio: int) -> None:
        """Scale the joint speed limits by ``velocity_ratio`` %, as ``set_vel_acc`` does on the robot."""
        self.vmax = {a: v * (velocity_ratio / 100.0) for a, v in self.vmax.items()}

    def _check_link(self) -> None:
        if not self.connected:
            raise MarvinConnectionError("simulated Marvin link is down")

    def _sample(self) -> JointFeedback:
        return JointFeedback({a: v.copy() for a, v in self.q.items()}, dict(self.g), self._t)

    def read(self) -> JointFeedback:
        """Current simulated joints (or the frozen sample)."""
        self._check_link()
        self._sync_wall()
        return self._frozen if self._frozen is not None else self._sample()

    def command(self, q: dict[str, np.ndarray], gripper: dict[str, float]) -> None:
        """Set the targets; on the virtual clock, integrate one control period."""
        self._check_link()
        if self._fail_in is not None:
            if self._fail_in <= 0:
                self.connected = False
                raise MarvinConnectionError("simulated Marvin link dropped")
            self._fail_in -= 1
        if self.soft_stopped:
            raise MarvinConnectionError("simulated Marvin is soft-stopped; reconnect to move")
        require_finite_command(q, gripper)
        self.q_cmd = {a: np.asarray(q[a], dtype=np.float64).copy() for a in ARM_ORDER}
        self.g_cmd = {a: float(gripper[a]) for a in ARM_ORDER}
        self.commands.append({a: v.copy() for a, v in self.q_cmd.items()})
        if self.realtime:
            self._sync_wall()
        else:
            self._integrate(self.period_s)

    def soft_stop(self) -> None:
        """Freeze the targets at the current joints; later commands raise until reconnect."""
        self.q_cmd = {a: v.copy() for a, v in self.q.items()}
        self.soft_stopped = True

    def disconnect(self) -> None:
        """Drop the simulated link."""
        self.connected = False

    def now(self) -> float:
        """Simulated time, seconds."""
        self._sync_wall()
        return self._t
    # -- dynamics --------------------------------------------------------------------
    def _sync_wall(self) -> None:
        if self.realtime:
            self._integrate(time.monotonic() - self._t0_wall - self._t)

    def _integrate(self, duration: float) -> None:
        if duration <= 0:
            return
        h = duration / self.substeps
        for _ in range(self.substeps):
            for a in ARM_ORDER:
                # exact first-order step, then the joint speed limit
                dq = (self.q_cmd[a] - self.q[a]) * (1.0 - np.exp(-h / self.tau))
                self.q[a] = self.q[a] + np.clip(dq, -self.vmax[a] * h, self.vmax[a] * h)
                self.g[a] += (self.g_cmd[a] - self.g[a]) * (1.0 - np.exp(-h / self.tau_g))
        self._t += duration
