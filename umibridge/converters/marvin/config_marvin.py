"""Config of the Marvin teleop converter (docs/formats/marvin_teleop.md)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from umibridge.config import ConfigError
from umibridge.converters.config_convert import ConvertConfig
from umibridge.robots.marvin.kinematics import default_kinematics_config


@dataclass
class MarvinConfig(ConvertConfig):
    """Marvin teleop options (the shared ones are documented on :class:`ConvertConfig`)."""

    source_name: ClassVar[str | None] = "marvin"

    kinematics_config: Path | None = None
    """a ``.MvKDCfg``; each file's ``@kinematics_config`` is looked up in this file's folder and must match
    ``@kinematics_config_sha256``. Default :func:`default_kinematics_config`."""
    coverage_tolerance_s: float = 0.05
    """how far a stream may fall short of the head camera's first/last timestamp before the episode is rejected as
    ``stream_length_mismatch``."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.coverage_tolerance_s < 0:
            raise ConfigError("coverage_tolerance_s must be >= 0")
        if self.kinematics_config is not None and not Path(self.kinematics_config).is_file():
            raise ConfigError(f"kinematics_config {self.kinematics_config} is not a file")

    @property
    def kinematics_path(self) -> Path:
        """The resolved kinematics config path."""
        return Path(self.kinematics_config) if self.kinematics_config else default_kinematics_config()
