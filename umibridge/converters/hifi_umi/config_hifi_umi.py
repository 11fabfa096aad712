"""Config of the HiFi-UMI converter (UMI ReplayBuffer ``*.zarr.zip`` + optional ``dataset_meta.json``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

from umibridge.config import ConfigError, unknown_choice
from umibridge.converters.config_convert import ConvertConfig
from umibridge.formats.umi_zarr import CAMERA_ROLES as DEFAULT_CAMERA_ROLES  # camera0 = right wrist, 2 = head
from umibridge.formats.umi_zarr import ROBOT_ROLES as DEFAULT_ROBOT_ROLES
from umibridge.formats.umi_zarr import UMI_FPS
from umibridge.geometry import ARM_ORDER
from umibridge.schema import CAMERA_ROLES

VIEWS = ("auto", "all", "wrists")
SOURCE_FPS_RANGE = (5.0, 480.0)
"""Plausible capture rates, Hz: GoPro modes go up to 240 fps (x2 margin); 0 or 1000 is a corrupt value."""


@dataclass
class HiFiUmiConfig(ConvertConfig):
    """HiFi-UMI options (the shared ones are documented on :class:`ConvertConfig`)."""

    source_name: ClassVar[str | None] = "hifi_umi"

    camera_roles: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_CAMERA_ROLES))
    """zarr image array -> camera role; a session's ``dataset_meta.json`` overrides it."""
    robot_roles: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_ROBOT_ROLES))
    """``robot{k}`` -> arm; ``dataset_meta.json`` overrides it."""
    source_fps: float = UMI_FPS
    """the capture rate when ``dataset_meta.json`` gives none (GoPro 59.94 Hz, UMI's rate)."""
    views: str = "auto"
    """``auto`` (the sessions' own: HiFi-UMI head + wrists, or the wrists only of the standard UMI rig), ``all``
    (sessions without a head camera are rejected) or ``wrists`` (head views dropped)."""
    task: str | None = None
    """the task text of sessions without a ``dataset_meta.json`` task (default: the folder or zip name, underscores as
    spaces)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_roles(self.camera_roles, self.robot_roles)
        check_fps(self.source_fps, "source_fps")
        if self.views not in VIEWS:
            raise unknown_choice("views", self.views, VIEWS)
        if self.task is not None and not self.task.strip():
            raise ConfigError("task must be a non-empty instruction when given")


def check_roles(camera_roles: dict[str, str], robot_roles: dict[str, str]) -> None:
    """Only known roles; each wrist role exactly once, the head at most once, and both arms exactly once.

    Raises:
        ConfigError: naming the unknown role (and the valid ones) or the role set that is wrong.
    """
    for name, roles_of, valid in (("camera_roles", camera_roles, CAMERA_ROLES),
                                  ("robot_roles", robot_roles, ARM_ORDER)):
        for key, role in roles_of.items():
            if role not in valid:
                raise ConfigError(f"{name} maps {key!r} to {role!r}, which is not a role; valid roles: "
                                  f"{', '.join(valid)}")
    roles = sorted(camera_roles.values())
    if [r for r in roles if r != "head"] != ["left_wrist", "right_wrist"] or roles.count("head") > 1:
        raise ConfigError("camera_roles must map one array to each of left_wrist/right_wrist and at most one to "
                          f"head, got {camera_roles}")
    if sorted(robot_roles.values()) != ["left", "right"]:
        raise ConfigError(f"robot_roles must map one robot to each of left/right, got {robot_roles}")


def check_fps(fps: float, what: str) -> float:
    """``fps`` as a float inside :data:`SOURCE_FPS_RANGE`; else :class:`ConfigError` naming ``what``."""
    lo, hi = SOURCE_FPS_RANGE
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or not lo <= fps <= hi:
        raise ConfigError(f"{what} {fps!r} is not a plausible capture rate ({lo:g}..{hi:g} Hz)")
    return float(fps)
