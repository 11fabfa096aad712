"""Config of the HiFi-UMI converter (UMI ReplayBuffer ``dataset.zarr.zip`` + ``dataset_meta.json``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from umibridge.config import ConfigError
from umibridge.converters.base import ConvertConfig
from umibridge.schema import CAMERA_ROLES

UMI_FPS = 60000.0 / 1001.0  # GoPro 59.94 fps

DEFAULT_CAMERA_ROLES = {"camera0_rgb": "right_wrist", "camera1_rgb": "left_wrist", "camera2_rgb": "head"}
"""UMI's index convention (camera0 = right wrist, camera1 = left wrist) plus the HiFi-UMI head camera."""
DEFAULT_ROBOT_ROLES = {"robot0": "right", "robot1": "left"}


@dataclass
class HiFiUmiConfig(ConvertConfig):
    """HiFi-UMI options (the shared ones are documented on :class:`ConvertConfig`).

    Attributes:
        camera_roles: zarr image array -> camera role; a session's ``dataset_meta.json`` overrides it.
        robot_roles: ``robot{k}`` -> arm; ``dataset_meta.json`` overrides it.
        source_fps: the capture rate when ``dataset_meta.json`` gives none (GoPro 59.94 Hz).
    """

    camera_roles: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_CAMERA_ROLES))
    robot_roles: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_ROBOT_ROLES))
    source_fps: float = UMI_FPS

    def __post_init__(self) -> None:
        super().__post_init__()
        check_roles(self.camera_roles, self.robot_roles)


def check_roles(camera_roles: dict[str, str], robot_roles: dict[str, str]) -> None:
    """Every camera role of the schema exactly once, and both arms exactly once."""
    if sorted(camera_roles.values()) != sorted(CAMERA_ROLES):
        raise ConfigError(f"camera_roles must map one array to each of {CAMERA_ROLES}, got {camera_roles}")
    if sorted(robot_roles.values()) != ["left", "right"]:
        raise ConfigError(f"robot_roles must map one robot to each of left/right, got {robot_roles}")
