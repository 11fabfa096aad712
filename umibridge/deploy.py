"""``umibridge deploy``: run a policy in closed loop on the Marvin (real or simulated).

For now the policy is :class:`ReplayPolicy`, which replays a converted Marvin episode's
``action`` column behind the ``select_action(observation) -> action`` interface of a LeRobot
policy. ``--policy replay:<DATASET_ROOT>#<EPISODE>`` selects it.

Example::

    umibridge deploy --policy replay:outputs/demo/datasets/marvin#0 --robot.type=marvin --dry-run true
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from umibridge.config import ConfigError, InputError
from umibridge.geometry import ARM_ORDER, geodesic_distance_np, pose9d_to_pose
from umibridge.io import read_json
from umibridge.schema import ACTION_KEY, EE_POSE_KEY

log = logging.getLogger(__name__)


class DeployError(InputError, RuntimeError):
    """The deploy run could not start (bad policy spec, missing episode, unreachable start pose)."""


class ReplayPolicy:
    """Replays one recorded episode's 20-D relative actions, one per ``select_action`` call.

    Args:
        actions: (N, 20) ``action`` rows of the episode.
        ee_pose: (N, 18) ``observation.ee_pose`` rows (absolute TCP poses, body frame) of the same
            episode: the start pose and the reference trajectory.
    """

    def __init__(self, actions: np.ndarray, ee_pose: np.ndarray) -> None:
        self.actions = np.asarray(actions, dtype=np.float64)
        self.ee_pose = np.asarray(ee_pose, dtype=np.float64)
        # Converted once: the start pose and every tick's tracking error read these.
        self._reference = [{a: pose9d_to_pose(row[9 * i:9 * i + 9]) for i, a in enumerate(ARM_ORDER)}
                           for row in self.ee_pose]
        self._t = 0

    @classmethod
    def from_dataset(cls, root: str | Path, episode: int = 0) -> ReplayPolicy:
        """Load ``episode`` of the LeRobot dataset at ``root`` (tabular columns only, no video decode)."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        root = Path(root)
        info_path = root / "meta" / "info.json"
        if not info_path.is_file():
            state = "has no meta/info.json" if root.is_dir() else "does not exist"
            raise DeployError(f"replay dataset {root} {state}: expected a converted Marvin LeRobot dataset "
                              f"(a folder with meta/info.json)")
        n_episodes = int(read_json(info_path).get("total_episodes", 0))
        if not 0 <= episode < n_episodes:
            raise DeployError(f"episode {episode} not found in {root}: it has episodes 0..{n_episodes - 1}")
        ds = LeRobotDataset(repo_id=f"local/{root.name}", root=root, episodes=[episode], video_backend="pyav")
        if ACTION_KEY not in ds.features or EE_POSE_KEY not in ds.features:
            raise DeployError(f"{root} lacks {ACTION_KEY!r} or {EE_POSE_KEY!r}; is it a Marvin dataset?")
        hf = ds.hf_dataset.with_format("numpy")
        ep = np.asarray(hf["episode_index"])
        rows = np.nonzero(ep == episode)[0]
        if len(rows) == 0:
            raise DeployError(f"episode {episode} not found in {root}")
        return cls(np.stack(hf[ACTION_KEY])[rows], np.stack(hf[EE_POSE_KEY])[rows])

    def __len__(self) -> int:
        return len(self.actions)

    def reset(self) -> None:
        """Start again from the first action."""
        self._t = 0

    def select_action(self, observation: dict) -> dict[str, float]:
        """The next recorded action (the last one repeats once the episode is over)."""
        from umibridge.robots.marvin.marvin import vector_to_dict

        a = self.actions[min(self._t, len(self.actions) - 1)]
        self._t += 1
        return vector_to_dict(a)

    def start_poses(self) -> dict[str, np.ndarray]:
        """Absolute TCP poses of the episode's first frame."""
        return self._reference[0]

    def reference_poses(self) -> list[dict[str, np.ndarray]]:
        """Per frame, arm -> 4x4 recorded TCP pose."""
        return self._reference


def parse_policy(spec: str) -> tuple[Path, int]:
    """``replay:<root>#<episode>`` -> (root, episode)."""
    if not spec.startswith("replay:"):
        raise ConfigError(f"--policy {spec!r}: only 'replay:<DATASET_ROOT>#<EPISODE>' is supported until Stage 2 lands")
    body = spec[len("replay:"):]
    root, _, ep = body.partition("#")
    try:
        return Path(root), int(ep or 0)
    except ValueError:
        raise ConfigError(f"--policy {spec!r}: episode after '#' must be an integer") from None


def _start_joints(kin, start: dict[str, np.ndarray], home_deg) -> dict[str, np.ndarray]:
    from umibridge.robots.marvin.kinematics import IKFailure

    home = np.deg2rad(np.asarray(home_deg, dtype=np.float64))
    seeds = {"left": home[:7], "right": home[7:]}
    try:
        return {a: kin.ik(a, start[a], seeds[a]) for a in ARM_ORDER}
    except IKFailure as e:
        raise DeployError(f"the episode's start pose is unreachable: {e}") from e


def run_closed_loop(robot, policy: ReplayPolicy, steps: int) -> dict:
    """``steps`` ticks of observe -> select_action -> send_action; returns the run's figures."""
    reference = policy.reference_poses()
    pos_err, rot_err = [], []
    t0 = time.perf_counter()
    done = 0
    stopped = False
    from umibridge.robots.marvin.marvin import MarvinSafetyStop

    try:
        for t in range(steps):
            obs = robot.get_observation()
            robot.send_action(policy.select_action(obs))
            done += 1
            ref = reference[min(t + 1, len(reference) - 1)]
            meas = robot.measured_tcp()
            for a in ARM_ORDER:
                pos_err.append(float(np.linalg.norm(meas[a][:3, 3] - ref[a][:3, 3])))
                rot_err.append(float(geodesic_distance_np(meas[a][:3, :3], ref[a][:3, :3])))
    except MarvinSafetyStop as e:
        log.error("deploy ended by a soft stop: %s", e)
        stopped = True
    wall = time.perf_counter() - t0
    return {
        "steps": done, "soft_stopped": stopped or robot.stopped,
        "control_rate_hz": robot.config.control_rate_hz,
        "loop_rate_hz_achieved": round(done / wall, 2) if wall > 0 else None,
        "max_tracking_error_m": round(max(pos_err), 5) if pos_err else None,
        "mean_tracking_error_m": round(float(np.mean(pos_err)), 5) if pos_err else None,
        "max_rotation_error_deg": round(float(np.rad2deg(max(rot_err))), 3) if rot_err else None,
    }


def run_deploy(dataset_root: str | Path, episode: int = 0, steps: int | None = None, dry_run: bool = True,
               report: str | Path | None = None, robot_config=None) -> dict:
    """Replay ``episode`` of a Marvin dataset in closed loop and report the figures.

    Args:
        dataset_root: a converted Marvin LeRobot dataset.
        episode: episode index to replay.
        steps: control ticks (default: the episode's length).
        dry_run: True: the simulated backend; False: the real controller of ``robot_config``.
        report: demo report to update under ``"deploy"`` (None: none).
        robot_config: a :class:`MarvinRobotConfig` (default: the defaults, backend per ``dry_run``).

    Returns:
        ``steps``, ``control_rate_hz``, ``loop_rate_hz_achieved``, ``safety_events`` (by reason),
        tracking errors vs the recorded trajectory, ``interference_backend``, ``soft_stopped``.
    """
    from umibridge.report import update_report
    from umibridge.robots.marvin.config_marvin import MarvinRobotConfig
    from umibridge.robots.marvin.kinematics import MarvinKinematics
    from umibridge.robots.marvin.marvin import MarvinRobot

    cfg = robot_config if robot_config is not None else MarvinRobotConfig(backend="sim" if dry_run else "sdk")
    if dry_run and cfg.backend != "sim":
        raise DeployError("--dry-run needs robot.backend=sim")
    policy = ReplayPolicy.from_dataset(dataset_root, episode)
    kin = MarvinKinematics(cfg.kinematics_config)
    q0 = _start_joints(kin, policy.start_poses(), cfg.home_joints_deg)
    robot = MarvinRobot(cfg, start_joints=q0 if cfg.backend == "sim" else None, kinematics=kin)
    robot.connect()
    try:
        robot.move_joints(q0)  # the real robot ramps to the start pose; the sim is already there
        figures = run_closed_loop(robot, policy, steps if steps is not None else len(policy))
    finally:
        if robot.is_connected:
            robot.disconnect()
    figures.update({
        "backend": cfg.backend, "dataset": str(dataset_root), "episode": int(episode),
        "safety_events": {k: v for k, v in robot.safety_log.counts().items() if k != "soft_stop"},
        "interference_backend": robot.gate.interference.backend if robot.gate.interference else None,
    })
    update_report(report, "deploy", figures)
    return figures


@dataclass
class DeployConfig:
    """``umibridge deploy`` options.

    Attributes:
        policy: ``replay:<DATASET_ROOT>#<EPISODE>``.
        robot: the robot config (``--robot.type=marvin --robot.backend=sim ...``).
        dry_run: force the simulated backend.
        steps: control ticks (default: the episode's length).
        report: demo report JSON to update.
    """

    policy: str = ""
    robot: object = None  # a lerobot RobotConfig; typed in main() so draccus sees the registry
    dry_run: bool = False
    steps: int | None = None
    report: Path | None = None

    def __post_init__(self) -> None:
        if not self.policy:
            raise ConfigError("--policy is required (replay:<DATASET_ROOT>#<EPISODE>)")


def _config_class():
    """:class:`DeployConfig` with ``robot: RobotConfig`` bound at runtime, so draccus sees the registry."""
    from dataclasses import make_dataclass

    from lerobot.robots.config import RobotConfig

    from umibridge.robots.marvin.config_marvin import MarvinRobotConfig

    return make_dataclass("DeployConfig", [("robot", RobotConfig, field(default_factory=MarvinRobotConfig))],
                          bases=(DeployConfig,))


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``umibridge deploy``."""
    import json

    from umibridge.config import parse_config

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = parse_config(_config_class(), list(argv or []), prog="umibridge deploy")
    root, episode = parse_policy(cfg.policy)
    robot_cfg = cfg.robot
    if cfg.dry_run:
        robot_cfg.backend = "sim"
    figures = run_deploy(root, episode, cfg.steps, dry_run=robot_cfg.backend == "sim", report=cfg.report,
                         robot_config=robot_cfg)
    print(json.dumps(figures, indent=2, sort_keys=True))
    return 1 if figures["soft_stopped"] and figures["steps"] < (cfg.steps or 1) else 0
