"""``umibridge deploy`` configuration: which policy, on which robot, from which demonstration."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from lerobot.robots.config import RobotConfig

from umibridge.config import ConfigError
from umibridge.robots.marvin.config_marvin import MarvinRobotConfig

REPLAY_PREFIX = "replay:"


def parse_policy(spec: str) -> tuple[Path, int] | Path:
    """``replay:<root>#<episode>`` -> (root, episode); a LeRobot policy folder -> its path.

    Raises:
        ConfigError: neither a policy folder (with ``config.json``) nor a replay spec.
    """
    if not spec.startswith(REPLAY_PREFIX):
        if (Path(spec) / "config.json").is_file():
            return Path(spec)
        # Never a Hub repo id: a folder that is not there is named as such, not looked up online.
        state = ("has no config.json" if Path(spec).is_dir() else "is not a folder" if Path(spec).exists()
                 else "does not exist")
        raise ConfigError(f"--policy {spec!r} {state}: give a LeRobot policy folder (with config.json) or "
                          f"'{REPLAY_PREFIX}<DATASET_ROOT>#<EPISODE>'")
    root, _, ep = spec[len(REPLAY_PREFIX):].partition("#")
    try:
        return Path(root), int(ep or 0)
    except ValueError:
        raise ConfigError(f"--policy {spec!r}: episode after '#' must be an integer") from None


@dataclass
class DeployConfig:
    """``umibridge deploy`` options."""

    policy: str = ""
    """a LeRobot policy folder, or ``replay:<DATASET_ROOT>#<EPISODE>`` (replays that episode's recorded actions: a check
    of the execution path itself)."""
    robot: RobotConfig = field(default_factory=MarvinRobotConfig)
    """the robot config (``--robot.type=marvin --robot.backend=sim ...``)."""
    dry_run: bool = False
    """force the simulated backend."""
    steps: int | None = None
    """control ticks (default: the demonstration's length)."""
    dataset: Path | None = None
    """with a policy folder: the Marvin dataset of the held-out demonstration it starts from and is compared with."""
    episode: int = 0
    """with a policy folder: that demonstration's episode index."""
    device: str = "cpu"
    """torch device of a policy folder."""
    progress: bool = True
    """show a progress bar of control ticks (on a terminal)."""

    def __post_init__(self) -> None:
        if not self.policy:
            raise ConfigError(f"--policy is required (a LeRobot policy folder, or "
                              f"{REPLAY_PREFIX}<DATASET_ROOT>#<EPISODE>)")
        self.policy = str(self.policy)
        spec = parse_policy(self.policy)
        if isinstance(spec, Path) and self.dataset is None:
            raise ConfigError("--policy DIR needs --dataset ROOT (and --episode N): the held-out demonstration "
                              "it starts from and is compared with")
        if not isinstance(self.robot, MarvinRobotConfig):
            raise ConfigError(f"deploy drives the Marvin (--robot.type=marvin), got --robot.type={self.robot.type}")
        if self.steps is not None and self.steps < 1:
            raise ConfigError(f"--steps must be >= 1, got {self.steps}")
        if self.dataset is not None:
            self.dataset = Path(self.dataset)

    @property
    def policy_path(self) -> Path | None:
        """The LeRobot policy folder, or None for a replay."""
        spec = parse_policy(self.policy)
        return spec if isinstance(spec, Path) else None

    @property
    def demonstration(self) -> tuple[Path, int]:
        """(dataset root, episode) of the demonstration the run starts from and is compared with."""
        spec = parse_policy(self.policy)
        return (self.dataset, self.episode) if isinstance(spec, Path) else spec
