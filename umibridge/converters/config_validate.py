"""The config of the validate stage (``umibridge validate <dataset>``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass
class ValidateConfig:
    """Options of ``umibridge validate``."""

    dataset: Path = Path(".")
    """the LeRobot dataset folder (also accepted as the first positional argument)."""
    decode: bool = True
    """decode every video frame (False: count packets only)."""
    json: bool = False
    """print the findings as a JSON list."""

    def __post_init__(self) -> None:
        self.dataset = Path(self.dataset)
