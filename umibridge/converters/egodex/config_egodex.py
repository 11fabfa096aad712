"""Config of the EgoDex converter (hdf5 + mp4 per clip, docs/formats/public_sources.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from umibridge.config import ConfigError
from umibridge.converters.checks import PLAUSIBLE_FPS
from umibridge.converters.config_convert import ConvertConfig


@dataclass
class EgoDexConfig(ConvertConfig):
    """EgoDex options (the shared ones are documented on :class:`ConvertConfig`)."""

    source_name: ClassVar[str | None] = "egodex"

    fingertips: bool = False
    """also write ``observation.fingertips`` (5 tips x xyz per hand, camera frame)."""
    source_fps: float = 30.0
    """the clip rate when the mp4 does not declare one (EgoDex is 30 Hz)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        lo, hi = PLAUSIBLE_FPS
        if not (math.isfinite(self.source_fps) and lo <= self.source_fps <= hi):
            raise ConfigError(f"source_fps must be a frame rate in [{lo:g}, {hi:g}] Hz, got {self.source_fps}")
