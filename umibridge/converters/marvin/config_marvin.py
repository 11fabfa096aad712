"""Config of the Marvin teleop converter (docs/formats/marvin_teleop.md)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from umibridge.config import ConfigError
from umibridge.converters.base import ConvertConfig

ENV_KINEMATICS = "UMIBRIDGE_MARVIN_CFG"
# <repo>/umibridge/converters/marvin/config_marvin.py -> parents[4] is the folder holding the checkout and shared/
SHARED_KINEMATICS = Path(__file__).resolve().parents[4] / "shared" / "marvin" / "ccs_m6.MvKDCfg"


def default_kinematics_config() -> Path:
    """``$UMIBRIDGE_MARVIN_CFG``, else ``../shared/marvin/ccs_m6.MvKDCfg`` beside the checkout."""
    env = os.environ.get(ENV_KINEMATICS)
    return Path(env) if env else SHARED_KINEMATICS


@dataclass
class MarvinConfig(ConvertConfig):
    """Marvin teleop options (the shared ones are documented on :class:`ConvertConfig`).

    Attributes:
        kinematics_config: a ``.MvKDCfg``; each file's ``@kinematics_config`` is looked up in this
            file's folder and must match ``@kinematics_config_sha256``. Default
            :func:`default_kinematics_config`.
        coverage_tolerance_s: how far a stream may fall short of the head camera's first/last
            timestamp before the episode is rejected as ``stream_length_mismatch``.
    """

    kinematics_config: Path | None = None
    coverage_tolerance_s: float = 0.05

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.coverage_tolerance_s < 0:
            raise ConfigError("coverage_tolerance_s must be >= 0")

    @property
    def kinematics_path(self) -> Path:
        """The resolved kinematics config path."""
        return Path(self.kinematics_config) if self.kinematics_config else default_kinematics_config()
