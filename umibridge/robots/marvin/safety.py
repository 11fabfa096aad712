"""The safety gate between a policy's targets and the Marvin controller.

Every candidate command passes :meth:`SafetyGate.check_cartesian` (finite values, a rotation, workspace,
TCP linear and angular speed), :meth:`SafetyGate.check_joints` (joint limits with a margin,
per-step joint speed, the SDK's interference model) and :meth:`SafetyGate.check_gripper`
(finite, inside the gripper's opening range). A failing command is never sent: the adapter
holds the last accepted command and records a :class:`SafetyEvent` per reason.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from umibridge.geometry import ARM_ORDER, geodesic_distance_np
from umibridge.io import append_jsonl

from .config_marvin import MarvinSafetyConfig
from .interference import InterferenceChecker
from .kinematics import JointLimits

log = logging.getLogger(__name__)

REASONS = (
    "non_finite", "workspace", "tcp_speed", "tcp_angular_speed", "ik_failure", "joint_limit", "joint_speed",
    "gripper_range", "collision", "stale_observation", "command_timeout", "controller_error", "soft_stop",
    "base_reanchored", "chunk_timing", "degenerate_rotation",
)
"""Every reason a safety event can carry (``soft_stop`` and ``base_reanchored`` are notices).

``non_finite`` also covers a NaN/Inf given to ``move_joints`` or ``send_action_chunk`` (targets, ``dt``,
``obs_timestamp``); ``chunk_timing`` is a chunk whose row spacing ``dt`` is not positive. Such a command is
refused before anything is scheduled or sent. ``degenerate_rotation``: a target whose 6-D rotation has
zero or parallel columns, which Gram-Schmidt turns into no rotation at all (det 0)."""

MIN_ROTATION_DET = 0.5
"""A target rotation block with a smaller determinant is no rotation: Gram-Schmidt of a 6-D rotation gives
det 1 (to ~1e-15) unless a column is zero or the two are parallel, which gives det 0."""


def degenerate_rotation(T: np.ndarray) -> bool:
    """Whether the rotation block of the finite 4x4 ``T`` is not a rotation (det below :data:`MIN_ROTATION_DET`)."""
    return bool(np.linalg.det(np.asarray(T, dtype=np.float64)[:3, :3]) < MIN_ROTATION_DET)


@dataclass
class SafetyEvent:
    """One structured safety record.

    Attributes:
        t: controller time (s).  step: control step index.  reason: one of :data:`REASONS`.
        arm: ``"left"``, ``"right"`` or ``None`` (both / not arm specific).  detail: numbers.
    """

    t: float
    step: int
    reason: str
    arm: str | None = None
    detail: dict[str, Any] = field(default_factory=dict)


class SafetyLog:
    """Collects :class:`SafetyEvent` records, logs each, appends them to a JSON-lines file."""

    def __init__(self, path: Path | None = None) -> None:
        self.path = Path(path) if path is not None else None
        self.events: list[SafetyEvent] = []

    def record(self, event: SafetyEvent) -> None:
        """Keep, log and (when configured) persist one event."""
        if event.reason not in REASONS:
            raise ValueError(f"unknown safety reason {event.reason!r}")
        self.events.append(event)
        log.warning("marvin safety: %s arm=%s step=%d %s", event.reason, event.arm, event.step, event.detail)
        if self.path is not None:
            append_jsonl(self.path, asdict(event))

    def counts(self) -> dict[str, int]:
        """Number of events per reason."""
        out: dict[str, int] = {}
        for e in self.events:
            out[e.reason] = out.get(e.reason, 0) + 1
        return out


@dataclass
class Rejection:
    """Why a candidate was refused: ``(reason, arm, detail)`` triples."""

    reasons: list[tuple[str, str | None, dict[str, Any]]] = field(default_factory=list)

    def add(self, reason: str, arm: str | None, **detail: Any) -> None:
        """Add one failing rule."""
        self.reasons.append((reason, arm, detail))

    def __bool__(self) -> bool:
        return bool(self.reasons)

class SafetyGate:
    """Stateless checks of candidate targets against the limits of one robot.

    Args:
        config: the safety limits.
        limits: arm -> joint limits of the kinematics config.
        period_s: control period; speeds are per-step displacement / period.
        interference: the collision checker (None disables the rule).
    """

    def __init__(self, config: MarvinSafetyConfig, limits: dict[str, JointLimits], period_s: float,
                 interference: InterferenceChecker | None) -> None:
        self.config, self.limits, self.period_s, self.interference = config, limits, period_s, interference
        self._ws_lo = np.asarray(config.workspace_min_m, dtype=np.float64)
        self._ws_hi = np.asarray(config.workspace_max_m, dtype=np.float64)

    def check_cartesian(self, targets: dict[str, np.ndarray], previous: dict[str, np.ndarray], out: Rejection) -> None:
        """Finite, a rotation, inside the workspace box, and below the TCP speed caps (relative to ``previous``)."""
        for arm in ARM_ORDER:
            T = np.asarray(targets[arm])
            if not np.isfinite(T).all():
                out.add("non_finite", arm)
                continue
            if degenerate_rotation(T):
                out.add("degenerate_rotation", arm, det=round(float(np.linalg.det(T[:3, :3])), 6))
                continue
            p = T[:3, 3]
            if np.any(p < self._ws_lo) or np.any(p > self._ws_hi):
                out.add("workspace", arm, position_m=p.round(4).tolist())
            v = float(np.linalg.norm(p - previous[arm][:3, 3])) / self.period_s
            if v > self.config.max_tcp_speed_m_s:
                out.add("tcp_speed", arm, speed_m_s=round(v, 4), cap_m_s=self.config.max_tcp_speed_m_s)
            w = float(geodesic_distance_np(previous[arm][:3, :3], T[:3, :3])) / self.period_s
            if w > self.config.max_tcp_angular_speed_rad_s:
                out.add("tcp_angular_speed", arm, speed_rad_s=round(w, 4),
                        cap_rad_s=self.config.max_tcp_angular_speed_rad_s)

    def check_joints(self, q: dict[str, np.ndarray], q_previous: dict[str, np.ndarray], out: Rejection) -> None:
        """Joint limits (with margin), per-step joint speed, and interference of both arms together."""
        m = self.config.joint_limit_margin_rad
        for arm in ARM_ORDER:
            qa = np.asarray(q[arm], dtype=np.float64)
            if qa.shape != (7,) or not np.isfinite(qa).all():
                out.add("non_finite", arm)
                continue
            bad = self.limits[arm].violations(qa, margin=m)
            if bad:
                out.add("joint_limit", arm, joints=bad, q_rad=qa[bad].round(4).tolist())
            cap = np.minimum(self.config.max_joint_speed_rad_s, self.limits[arm].max_velocity)
            speed = np.abs(qa - q_previous[arm]) / self.period_s
            fast = np.nonzero(speed > cap)[0]
            if len(fast):
                out.add("joint_speed", arm, joints=fast.tolist(), speed_rad_s=speed[fast].round(3).tolist())
        if out or self.interference is None or not self.config.check_interference:
            return
        hits = self.interference.collisions(q["left"], q["right"])
        if hits:
            out.add("collision", None, pairs=[[a, b, round(s, 1)] for a, b, s in hits],
                    backend=self.interference.backend)

    def check_gripper(self, grip: dict[str, float], out: Rejection) -> None:
        """Finite, and inside ``[0, gripper_max_width_m]`` up to ``gripper_range_slack_m``.

        Widths within the slack are regression noise of a policy and are clipped by the caller;
        anything farther out (a unit mix-up, a diverged policy) is refused rather than clipped,
        because clipping would turn it into a full open or close nobody asked for.
        """
        lo = -self.config.gripper_range_slack_m
        hi = self.config.gripper_max_width_m + self.config.gripper_range_slack_m
        for arm in ARM_ORDER:
            g = float(grip[arm])
            if not np.isfinite(g):
                out.add("non_finite", arm, field="gripper", value=str(g))
            elif not lo <= g <= hi:
                out.add("gripper_range", arm, field="gripper", value=round(g, 6), range_m=[round(lo, 6), round(hi, 6)])
