"""``umibridge synth`` configuration: the typed CLI config and the named scale presets."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from umibridge.config import ConfigError, unknown_choice
from umibridge.executors import ExecutorConfig, available_cores


@dataclass(frozen=True)
class ScalePreset:
    """How much world to generate."""

    pair_sessions: int
    """operator sessions with bare-hand AND UMI takes of the same task and scene."""
    takes: tuple[int, int]
    """(min, max) takes per side of a pairing session."""
    extra_take_prob: float
    """chance that one side of a session has one extra, unmatched take."""
    unpaired_ego: int
    """EgoDex clips of other scenes (``part1``), never paired."""
    distractor_sessions: int
    """sessions sharing a pairing session's scene and task label but with another operator, on one side only (a shared
    label that is NOT a pair)."""
    marvin_episodes: int
    """robot teleop episodes."""
    idle_prob: float
    """chance that an episode keeps one arm still (for the activity filter)."""
    tempo: float
    """multiplier of every scripted segment duration (tiny runs faster)."""
    ego_size: tuple[int, int] = (384, 216)
    """EgoDex frame (width, height), 16:9."""


PRESETS: dict[str, ScalePreset] = {
    # A few episodes per source: the whole generate runs in seconds on 2 cores (tests use it).
    "tiny": ScalePreset(pair_sessions=2, takes=(2, 2), extra_take_prob=0.5, unpaired_ego=1, distractor_sessions=1,
                        marvin_episodes=2, idle_prob=0.34, tempo=0.3),
    # Enough for `make demo` to train something in minutes: ~24 UMI and ~30 EgoDex episodes.
    "small": ScalePreset(pair_sessions=8, takes=(2, 4), extra_take_prob=0.3, unpaired_ego=10, distractor_sessions=3,
                         marvin_episodes=10, idle_prob=0.2, tempo=0.8),
    # The Stage 1 ablation study's world (`umibridge study stage1-ablation`): ~180 UMI episodes, ~170
    # true ego-UMI pairs (an EH pool of several hundred held-out samples), no robot episodes.
    "study": ScalePreset(pair_sessions=60, takes=(2, 4), extra_take_prob=0.3, unpaired_ego=30, distractor_sessions=10,
                         marvin_episodes=0, idle_prob=0.2, tempo=0.8),
    # Documents paper-scale counts (EgoDex-like thousands of clips, hundreds of UMI sessions);
    # never run in tests, hours on a workstation.
    "full": ScalePreset(pair_sessions=400, takes=(2, 4), extra_take_prob=0.3, unpaired_ego=3000,
                        distractor_sessions=100, marvin_episodes=500, idle_prob=0.15, tempo=1.0,
                        ego_size=(640, 360)),
}


def _every_core() -> ExecutorConfig:
    return ExecutorConfig(workers=available_cores())


@dataclass
class SynthConfig:
    """Generate the synthetic world in the real raw formats."""

    out: Path = Path("outputs/demo/raw")
    """output RAW folder (egodex/, hifi_umi/, marvin/, ground_truth/, synth_manifest.json and the contact sheet)."""
    scale: str = "tiny"
    """preset name, one of :data:`PRESETS` (tiny | small | study | full)."""
    seed: int = 0
    """random seed; the same seed gives the same arrays."""
    overwrite: bool = False
    """replace an existing synth output folder."""
    contact_sheet: Path | None = None
    """a second copy of the contact sheet goes here (the demo puts it beside its report); None: only the one inside
    ``out``."""
    executor: ExecutorConfig = field(default_factory=_every_core)
    """where the rendering jobs run, one per session or Marvin episode (default: local, one process per available core);
    the world is byte-identical for any worker count."""
    regenerate: bool = False
    """render again even when ``out`` already holds the same world (same preset values, seed, generator code and robot
    config), which is otherwise kept as it is."""

    def __post_init__(self) -> None:
        if self.scale not in PRESETS:
            raise unknown_choice("preset", self.scale, PRESETS)
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        self.out = Path(self.out)
        if self.contact_sheet is not None:
            self.contact_sheet = Path(self.contact_sheet)
