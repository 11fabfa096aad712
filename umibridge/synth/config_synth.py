"""``umibridge synth`` configuration: the typed CLI config and the named scale presets."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from umibridge.config import ConfigError, unknown_choice
from umibridge.executors import ExecutorConfig, available_cores


@dataclass(frozen=True)
class Nuisances:
    """Nuisances that let the Stage 1 variants differ (docs/lam.md "The study world's nuisances").

    The defaults turn every one off: a world drawn with them is byte-identical to one drawn before they
    existed (no extra random draw, no image post-processing). Only the ``study`` preset sets them.
    """

    head_sway: float = 0.0
    """m: amplitude of the extra, operator-dependent head ego-motion (eye translation; the gaze target moves 1.5x
    as far). Each operator scales it by 0.3-1.7 and its frequencies by 0.6-1.8."""
    head_glance: float = 0.0
    """m: lateral gaze shift of an operator's glances (a smooth square wave of operator-dependent period 2.5-6 s
    and depth 0-1x)."""
    operator_height: float = 0.0
    """m: half range of an operator's eye-height offset (and of half as much lean forward or back)."""
    distractor_motion: float = 1.0
    """speed multiplier of the ball, the fan and the screen's colour changes (1 = as sampled)."""
    wrist_blur: float = 0.0
    """px: the largest Gaussian blur sigma of a wrist fisheye episode (each draws 0.35-1x of it; heads are sharp)."""
    sensor_noise: float = 0.0
    """8-bit levels: the largest per-pixel Gaussian noise std of a wrist episode (0.5-1x; head views 0.4x)."""
    exposure: float = 0.0
    """stops: half range of a per-episode, per-view exposure offset; auto-exposure also drifts by up to
    ``0.25 * exposure`` (fraction) at 0.05-0.3 Hz."""
    white_balance: float = 0.0
    """half range of a per-episode, per-view gain of each colour channel (fraction)."""
    side_gap: float = 0.0
    """fraction: every UMI-side recording relights the table and floor (gain and per-channel tint up to this much)
    and repaints the wall (each channel shifted by up to this much): the ego↔UMI scene gap."""
    appearance: bool = False
    """per-operator skin tone and sleeve on the bare-hand side; on the UMI side the operator wears a glove and
    another sleeve."""

    @property
    def active(self) -> bool:
        """Whether any nuisance is on (off: nothing is drawn or recorded for them)."""
        return self != Nuisances()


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
    """chance that a human take keeps one arm still (for the activity filter). Robot episodes complete their task;
    only Marvin episode 1 keeps its idle left arm still (stain wiping, a one-arm task)."""
    tempo: float
    """multiplier of every scripted segment duration (tiny runs faster)."""
    robot_corrections_m: float = 0.0
    """RMS per table axis (m) of a smooth horizontal deviation of each robot episode's executed path from its script,
    which the operator keeps correcting (faded out around grasps, releases, wipes and both ends;
    :class:`~umibridge.synth.tasks.PathWobble`); 0: robot episodes follow their scripts exactly."""
    ego_size: tuple[int, int] = (384, 216)
    """EgoDex frame (width, height), 16:9."""
    nuisance: Nuisances = Nuisances()
    """action-irrelevant, view-specific and ego↔UMI nuisances (all off except in ``study``)."""


STUDY_NUISANCES = Nuisances(head_sway=0.03, head_glance=0.08, operator_height=0.06, distractor_motion=1.6,
                             wrist_blur=1.5, sensor_noise=6.0, exposure=0.5, white_balance=0.08, side_gap=0.25,
                             appearance=True)
"""The ``study`` preset's nuisances (docs/lam.md "The study world's nuisances")."""

PRESETS: dict[str, ScalePreset] = {
    # A few episodes per source: the whole generate runs in seconds on 2 cores (tests use it).
    "tiny": ScalePreset(pair_sessions=2, takes=(2, 2), extra_take_prob=0.5, unpaired_ego=1, distractor_sessions=1,
                        marvin_episodes=2, idle_prob=0.34, tempo=0.3),
    # Enough for `make demo` to train something in minutes: ~24 UMI and ~30 EgoDex episodes.
    "small": ScalePreset(pair_sessions=8, takes=(2, 4), extra_take_prob=0.3, unpaired_ego=10, distractor_sessions=3,
                         marvin_episodes=10, idle_prob=0.2, tempo=0.8),
    # The Stage 1 ablation study's world (`umibridge study stage1-ablation`): ~180 UMI episodes, ~170
    # true ego-UMI pairs (an EH pool of several hundred held-out samples), no robot episodes.
    # Its nuisances (STUDY_NUISANCES) give the variants something to differ on: head ego-motion that
    # differs between operators, faster distractors, per-view blur/noise/exposure, and an ego-UMI gap.
    "study": ScalePreset(pair_sessions=60, takes=(2, 4), extra_take_prob=0.3, unpaired_ego=30, distractor_sessions=10,
                         marvin_episodes=0, idle_prob=0.2, tempo=0.8, nuisance=STUDY_NUISANCES),
    # The Stage 2 study's world (`umibridge study stage2 --world ...`): the small world's human data and
    # 12 robot episodes per task, so a policy sees each task in many layouts (small has 2 per task, on
    # which no trained arm beat "hold still" offline). 60 robot episodes, 36,117 robot frames (seed 0), every one
    # a complete demonstration (robot episodes keep no idle arm, world.robot_episode_take).
    "stage2": ScalePreset(pair_sessions=8, takes=(2, 4), extra_take_prob=0.3, unpaired_ego=10, distractor_sessions=3,
                          marvin_episodes=60, idle_prob=0.2, tempo=0.8),
    # The stage2 world's 60 robot episodes alone, each executed with a 1 cm RMS corrective wobble off its
    # script and back (DART-style demonstrations of coming back to the path; robot_corrections_m). The
    # Robot-only closed-loop reference: with `--data.state absolute` at 8,000 updates its policy is the first
    # to succeed in closed loop (docs/policy.md, "Why the closed loop fails"). No human data.
    "stage2_corrective": ScalePreset(pair_sessions=0, takes=(2, 4), extra_take_prob=0.3, unpaired_ego=0,
                                     distractor_sessions=0, marvin_episodes=60, idle_prob=0.2, tempo=0.8,
                                     robot_corrections_m=0.01),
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
    """preset name, one of :data:`PRESETS` (tiny | small | study | stage2 | stage2_corrective | full)."""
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
