"""Typed config of ``umibridge filter`` (draccus; validated in ``__post_init__``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from umibridge.config import ConfigError


@dataclass
class FilterConfig:
    """Per-arm activity filter."""

    datasets: Path = Path("outputs/demo/datasets")
    """folder of converted LeRobot datasets; every sub-folder with ``meta/info.json`` is filtered."""
    out: Path = Path("outputs/demo/filter")
    """output folder."""
    ground_truth: Path | None = None
    """optional ``RAW/ground_truth`` (``index.json`` ``idle_arms``) for evaluation."""
    include: list[str] = field(default_factory=list)
    """dataset names to filter (empty = all found)."""
    delta_s: float = 1.0
    """the LAM interval in seconds."""
    threshold_m: float = 0.01
    """minimum mean displacement over delta_s, metres; below it the arm is idle. Default 1 cm per 1 s: a resting hand or
    gripper drifts by millimetres, a working one by several centimetres per second."""
    egodex_world_frame: bool = True
    """express EgoDex wrists in the first camera frame (removes head motion)."""
    overwrite: bool = False
    """recompute even when the completion manifest matches."""

    def __post_init__(self) -> None:
        for name in ("datasets", "out", "ground_truth"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                setattr(self, name, Path(value))
        if self.delta_s <= 0:
            raise ConfigError(f"delta_s must be > 0, got {self.delta_s}")
        if self.threshold_m < 0:
            raise ConfigError(f"threshold_m must be >= 0, got {self.threshold_m}")
