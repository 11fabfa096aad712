"""``umibridge evaluate-policy`` configuration: which policy, how many rollouts of which tasks, where they run."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from lerobot.robots.config import RobotConfig

from umibridge.config import ConfigError, unknown_choice
from umibridge.deploy.config_deploy import parse_policy
from umibridge.executors import ExecutorConfig, available_cores
from umibridge.robots.marvin.config_marvin import MarvinRobotConfig
from umibridge.synth.tasks import TASKS

SCRIPTED = "scripted"


def _every_core() -> ExecutorConfig:
    return ExecutorConfig(workers=available_cores())


@dataclass
class EvaluatePolicyConfig:
    """``umibridge evaluate-policy`` options."""

    policy: str = ""
    """a LeRobot policy folder (SmolVLA, pi0.5, the Stage 2 export), or ``scripted``: the world's own scripted
    demonstration of each evaluation scene, replayed (the sanity check of the simulator and the predicates)."""
    out: Path = Path("outputs/evaluate")
    """output folder: ``evaluation.json``, ``rollouts.jsonl``, ``contact_sheet.png``, ``rollouts/`` (one record per
    rollout, what a rerun resumes from)."""
    tasks: list[str] = field(default_factory=lambda: list(TASKS))
    """the tasks to roll out (the synthetic world's: cup_placement, snack_placement, stain_wiping, produce_sorting,
    shirt_folding)."""
    rollouts: int = 20
    """rollouts per task, each from its own held-out evaluation scene (the paper: 20 per task and policy)."""
    seed: int = 0
    """evaluation seed: chooses the scenes (their layouts and looks) and seeds each rollout's policy noise."""
    world: Path | None = None
    """a synthetic world's raw folder (``umibridge synth --out``): roll out from its own Marvin episodes' layouts,
    looks and scripts (one rollout per episode; ``--rollouts`` and ``--seed`` do not choose scenes then) instead of
    fresh held-out scenes: does the policy reproduce the demonstrations it was trained on?"""
    episodes: list[int] = field(default_factory=list)
    """with ``--world``: its Marvin episode numbers (``episode_<N>.hdf5``; a converted dataset's
    ``meta/umibridge/episodes.jsonl`` maps its ``episode_index`` to them); empty: every episode of ``--tasks``."""
    robot: RobotConfig = field(default_factory=MarvinRobotConfig)
    """the simulated Marvin (``--robot.type=marvin``; the backend is always ``sim``), with its safety layer."""
    render_size: int | None = None
    """square size of the rendered views (None: the robot's image size, 224, what the training datasets hold)."""
    max_seconds: float | None = None
    """cap every task's horizon at this many seconds (quick checks: rates are then not those of the documented
    horizons); None: each task's own horizon."""
    stop_on_success: bool = True
    """end a rollout at its first successful tick (as LIBERO and robomimic do), else run to the horizon."""
    executor: ExecutorConfig = field(default_factory=_every_core)
    """where rollout shards run (local: one process per core; Slurm or Ray for clusters)."""
    rollouts_per_shard: int = 5
    """rollouts per executor task; each task loads the policy once."""
    threads: int = 1
    """torch CPU threads per worker (1: one worker per core)."""
    device: str = "cpu"
    """torch device of the policy."""
    overwrite: bool = False
    """start again in a folder that holds another evaluation (else it is refused: a rerun resumes only its own)."""
    progress: bool = True
    """show a progress bar of finished rollouts."""

    def __post_init__(self) -> None:
        self.policy = str(self.policy)
        if not self.policy:
            raise ConfigError(f"--policy is required: a LeRobot policy folder or {SCRIPTED!r}")
        if self.policy != SCRIPTED:
            spec = parse_policy(self.policy)
            if not isinstance(spec, Path):
                raise ConfigError(f"--policy {self.policy!r}: evaluate-policy takes a policy folder or {SCRIPTED!r} "
                                  "(a recorded episode has no evaluation scene to replay in)")
        self.out = Path(self.out)
        if self.world is not None:
            self.world = Path(self.world)
        elif self.episodes:
            raise ConfigError("--episodes chooses recorded episodes of a synthetic world: give --world too")
        if any(e < 0 for e in self.episodes) or len(set(self.episodes)) != len(self.episodes):
            raise ConfigError(f"episodes must be distinct numbers >= 0, got {self.episodes}")
        unknown = [t for t in self.tasks if t not in TASKS]
        if unknown or not self.tasks or len(set(self.tasks)) != len(self.tasks):
            raise unknown_choice("task", unknown[0] if unknown else str(self.tasks), TASKS)
        if self.rollouts < 1 or self.rollouts_per_shard < 1 or self.threads < 1:
            raise ConfigError("rollouts, rollouts_per_shard and threads must be >= 1")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        if self.max_seconds is not None and self.max_seconds <= 0:
            raise ConfigError(f"max_seconds must be > 0, got {self.max_seconds}")
        if self.render_size is not None and not 16 <= self.render_size <= 1024:
            raise ConfigError(f"render_size must be in [16, 1024], got {self.render_size}")
        if not isinstance(self.robot, MarvinRobotConfig):
            raise ConfigError(f"evaluate-policy drives the simulated Marvin (--robot.type=marvin), "
                              f"got {self.robot.type}")
        if self.robot.backend != "sim":
            raise ConfigError("evaluate-policy rolls out in the simulator only (--robot.backend=sim): its success "
                              "predicates read the simulated objects")
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ConfigError(f"device must be cpu or cuda[:N], got {self.device!r}")

    @property
    def policy_path(self) -> Path | None:
        """The LeRobot policy folder, or None for the scripted demonstrations."""
        return None if self.policy == SCRIPTED else Path(self.policy)
