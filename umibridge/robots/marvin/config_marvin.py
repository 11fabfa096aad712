"""Config of the Marvin LeRobot adapter, registered as ``--robot.type=marvin``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from lerobot.cameras import CameraConfig
from lerobot.robots.config import RobotConfig

from umibridge.config import ConfigError
from umibridge.formats.umi_zarr import GRIPPER_MAX_WIDTH_M, GRIPPER_RANGE_SLACK_M
from umibridge.robots.marvin.kinematics import default_kinematics_config
from umibridge.schema import CAMERA_ROLES, DEFAULT_RESOLUTION, STATE_CONVENTIONS

BACKENDS = ("sdk", "sim")
RELATIVE_BASES = ("commanded", "measured")
HOME_JOINTS_DEG = (-7.2, -73.7, 26.1, -115.9, -152.1, -18.9, 71.6, 10.7, -75.4, -29.1, -115.9, 155.7, -20.4, -68.3)
"""The default ``home_joints_deg``: IK of the synthetic world's home TCPs (``umibridge.synth.tasks.HOME``), the
solution farthest from the joint limits (>= 14 deg margin) and clear of the interference model. A constant: draccus
reads a field's help only from a one-line definition."""


@dataclass
class MarvinSafetyConfig:
    """Limits the adapter enforces before anything reaches the controller.

    Every rejected command is held (the arms stay where they are) and logged with its reason.
    Defaults are conservative for table-top manipulation: UMI demonstrations move the TCP at
    well under 0.5 m/s (UMI's policy runs 10 Hz chunks of 0.8 s, docs/formats/public_sources.md).
    """

    joint_limit_margin_rad: float = 0.02  # keep ~1 deg off the hardware limits of the .MvKDCfg
    max_joint_speed_rad_s: float = 1.5  # per-step cap; also never above the config's PNVA speed
    max_tcp_speed_m_s: float = 0.5
    max_tcp_angular_speed_rad_s: float = 2.0
    workspace_min_m: tuple[float, float, float] = (-0.3, -0.9, -0.9)  # body frame, x forward y left z up
    workspace_max_m: tuple[float, float, float] = (0.9, 0.9, 0.6)
    max_observation_age_s: float = 0.1  # feedback older than this (3 control steps at 30 Hz) is stale
    command_timeout_s: float = 0.5  # no new action for this long -> hold position
    max_base_divergence_m: float = 0.02  # commanded vs measured TCP gap that re-anchors relative actions
    gripper_max_width_m: float = GRIPPER_MAX_WIDTH_M  # UMI gripper opening range 0..~0.09 m
    # A width this far outside 0..gripper_max_width_m is clipped (policy noise); farther is refused. The
    # Marvin converter rejects a recorded width outside the same default range (gripper_out_of_range).
    gripper_range_slack_m: float = GRIPPER_RANGE_SLACK_M
    interference_threshold_mm: float = 10.0  # the SDK showcase's per-pair threshold
    check_interference: bool = True

    def __post_init__(self) -> None:
        for name in ("max_joint_speed_rad_s", "max_tcp_speed_m_s", "max_tcp_angular_speed_rad_s",
                     "max_observation_age_s", "command_timeout_s", "gripper_max_width_m"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"safety.{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.gripper_range_slack_m < self.gripper_max_width_m:
            raise ConfigError(f"safety.gripper_range_slack_m must be in [0, gripper_max_width_m), "
                              f"got {self.gripper_range_slack_m}")
        if any(lo >= hi for lo, hi in zip(self.workspace_min_m, self.workspace_max_m, strict=True)):
            raise ConfigError(f"workspace_min_m {self.workspace_min_m} must be below "
                              f"workspace_max_m {self.workspace_max_m}")


@dataclass
class MarvinSimConfig:
    """The simulated controller: first-order joint lag and speed limits on the real kinematics."""

    joint_time_constant_s: float = 0.02  # position loop of a 1 kHz servo: ~20 ms to 63 percent
    gripper_time_constant_s: float = 0.05
    substeps: int = 4  # integration sub-steps per control step
    realtime: bool = False  # False: virtual clock (deterministic, as fast as the CPU allows)
    task: str = "cup_placement"  # scene of the synthetic world the cameras see
    scene: str = "scene00"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.joint_time_constant_s <= 0 or self.gripper_time_constant_s <= 0 or self.substeps < 1:
            raise ConfigError("sim time constants must be > 0 and substeps >= 1")


@RobotConfig.register_subclass("marvin")
@dataclass
class MarvinRobotConfig(RobotConfig):
    """Tianji Marvin CCS-M6 (two 7-DoF arms, UMI grippers, head + two wrist cameras)."""

    ip: str = "192.168.1.190"
    """controller address (``backend="sdk"``)."""
    backend: str = "sim"
    """``"sdk"`` (the real pymarvin controller) or ``"sim"`` (simulated, offline)."""
    kinematics_config: Path = field(default_factory=default_kinematics_config)
    """the ``.MvKDCfg`` of this robot."""
    control_rate_hz: float = 30.0
    """joint command rate of the control loop."""
    velocity_ratio: int = 30
    """the controller's own joint speed/acceleration percentage (``set_vel_acc``)."""
    cameras: dict[str, CameraConfig] = field(default_factory=dict)
    """role -> LeRobot camera config (``head``, ``left_wrist``, ``right_wrist``); with the sim backend they only fix the
    image size and may be left empty."""
    image_size: tuple[int, int] = DEFAULT_RESOLUTION
    """(height, width) of the images the sim renders when ``cameras`` is empty."""
    relative_base: str = "commanded"
    """what a relative action is applied to: the last ``commanded`` TCP target (no lag-induced shrinkage; re-anchored to
    the measurement past ``safety.max_base_divergence_m``) or the ``measured`` TCP pose (UMI's choice)."""
    state: str = "relative"
    """what the observation's pose fields (``left.dx`` .. ``left.r12``) hold: ``relative`` (the pose relative to the
    previous observation, the datasets' ``observation.state``) or ``absolute`` (the measured TCP pose in the body
    frame, ``observation.ee_pose``'s values), for a policy trained with ``--data.state absolute``; deploy and
    evaluate-policy set it from the policy folder. Record datasets with ``relative``."""
    action_latency_s: float = 0.1
    """chunk waypoints are scheduled this much early (UMI ``robot_action_latency = 0.1``)."""
    home_joints_deg: tuple[float, ...] = HOME_JOINTS_DEG
    """start pose of the sim and the soft "go home" target, degrees, left 7 | right 7 (:data:`HOME_JOINTS_DEG`)."""
    safety: MarvinSafetyConfig = field(default_factory=MarvinSafetyConfig)
    sim: MarvinSimConfig = field(default_factory=MarvinSimConfig)
    safety_log: Path | None = None
    """JSON-lines file receiving every safety event (None: kept in memory only)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.backend not in BACKENDS:
            raise ConfigError(f"robot.backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.relative_base not in RELATIVE_BASES:
            raise ConfigError(f"robot.relative_base must be one of {RELATIVE_BASES}, got {self.relative_base!r}")
        if self.state not in STATE_CONVENTIONS:
            raise ConfigError(f"robot.state must be one of {STATE_CONVENTIONS}, got {self.state!r}")
        if not 0 < self.control_rate_hz <= 500:
            raise ConfigError(f"robot.control_rate_hz must be in (0, 500], got {self.control_rate_hz}")
        if not 1 <= self.velocity_ratio <= 100:
            raise ConfigError(f"robot.velocity_ratio is a percentage in [1, 100], got {self.velocity_ratio}")
        if len(self.home_joints_deg) != 14:
            raise ConfigError(f"robot.home_joints_deg needs 14 angles (left 7 | right 7), "
                              f"got {len(self.home_joints_deg)}")
        unknown = set(self.cameras) - set(CAMERA_ROLES)
        if unknown:
            raise ConfigError(f"robot.cameras keys must be camera roles {CAMERA_ROLES}; unknown {sorted(unknown)}")
        if self.backend == "sdk" and set(self.cameras) != set(CAMERA_ROLES):
            raise ConfigError(f"the sdk backend needs a camera config for each of {CAMERA_ROLES}")
        self.kinematics_config = Path(self.kinematics_config)

    @property
    def control_period_s(self) -> float:
        """Seconds between two joint commands."""
        return 1.0 / self.control_rate_hz

    def image_shape(self, role: str) -> tuple[int, int, int]:
        """(H, W, 3) of a camera role's frames."""
        cam = self.cameras.get(role)
        if cam is not None:
            return (int(cam.height), int(cam.width), 3)
        return (int(self.image_size[0]), int(self.image_size[1]), 3)
