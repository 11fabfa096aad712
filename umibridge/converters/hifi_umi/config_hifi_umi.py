"""Config of the HiFi-UMI converter (UMI ReplayBuffer ``dataset.zarr.zip`` + ``dataset_meta.json``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from umibridge.config import ConfigError
from umibridge.converters.base import ConvertConfig
from umibridge.formats.umi_zarr import CAMERA_ROLES as DEFAULT_CAMERA_ROLES  # camera0 = right wrist, 2 = head
from umibridge.formats.umi_zarr import ROBOT_ROLES as DEFAULT_ROBOT_ROLES
from umibridge.formats.umi_zarr import UMI_FPS
from umibridge.schema import CAMERA_ROLES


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
