"""Typed config of ``umibridge filter`` (draccus; validated in ``__post_init__``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from umibridge.config import ConfigError


@dataclass
class FilterConfig:
    """Per-arm activity filter.

    Attributes:
        datasets: folder of converted LeRobot datasets; every sub-folder with ``meta/info.json`` is filtered.
        out: output folder.
        ground_truth: optional ``RAW/ground_truth`` (``index.json`` ``idle_arms``) for evaluation.
        include: dataset names to filter (empty = all found).
        delta_s: the LAM interval in seconds.
        threshold_m: minimum mean displacement over delta_s, metres; below it the arm is idle.
            Default 1 cm per 1 s: a resting hand or gripper drifts by millimetres, a working one
            by several centimetres per second.
        egodex_world_frame: express EgoDex wrists in the first camera frame (removes head motion).
        overwrite: recompute even when the completion manifest matches.
    """

    datasets: Path = Path("outputs/demo/datasets")
    out: Path = Path("outputs/demo/filter")
    ground_truth: Path | None = None
    include: list[str] = field(default_factory=list)
    delta_s: float = 1.0
    threshold_m: float = 0.01
    egodex_world_frame: bool = True
    overwrite: bool = False

    def __post_init__(self) -> None:
        for name in ("datasets", "out", "ground_truth"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                setattr(self, name, Path(value))
        if self.delta_s <= 0:
            raise ConfigError(f"delta_s must be > 0, got {self.delta_s}")
        if self.threshold_m < 0:
            raise ConfigError(f"threshold_m must be >= 0, got {self.threshold_m}")
