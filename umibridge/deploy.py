"""``umibridge deploy``: run a policy in closed loop on the Marvin (real or simulated).

Two kinds of policy sit behind the same ``select_action(observation) -> action`` interface:

* ``--policy DIR``: any LeRobot policy folder (``config.json`` + ``model.safetensors`` + its
  processors), e.g. the ``policy`` folder ``umibridge train-policy`` exports. It starts from the
  first frame of a held-out demonstration (``--dataset ROOT --episode N``) and is judged against it.
* ``--policy replay:<DATASET_ROOT>#<EPISODE>``: :class:`ReplayPolicy` replays that episode's
  recorded ``action`` column (a check of the execution path itself).

Every action is the 20-D relative representation (docs/conventions.md): per arm the TCP pose at
t+1 relative to t plus the gripper opening. :class:`~umibridge.robots.marvin.marvin.MarvinRobot`
turns it into an absolute TCP target, solves the pymarvin IK and sends the joints through the
safety gate, so a learned policy and a replay take exactly the same path to the controller.

Examples::

    umibridge deploy --policy outputs/demo/policy/policy --dataset outputs/demo/datasets/marvin \
        --episode 9 --robot.type=marvin --dry-run true
    umibridge deploy --policy replay:outputs/demo/datasets/marvin#0 --robot.type=marvin --dry-run true
"""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from umibridge.config import ConfigError, InputError
from umibridge.geometry import ARM_ORDER, geodesic_distance_np, pose9d_to_pose
from umibridge.io import read_json
from umibridge.schema import ACTION_KEY, EE_POSE_KEY, STATE_KEY

log = logging.getLogger(__name__)


class DeployError(InputError, RuntimeError):
    """The deploy run could not start (bad policy spec, missing episode, unreachable start pose)."""


class ReplayPolicy:
    """Replays one recorded episode's 20-D relative actions, one per ``select_action`` call.

    Args:
        actions: (N, 20) ``action`` rows of the episode.
        ee_pose: (N, 18) ``observation.ee_pose`` rows (absolute TCP poses, body frame) of the same
            episode: the start pose and the reference trajectory.
        task: the episode's instruction (what a learned policy is asked to do from its start).
    """

    def __init__(self, actions: np.ndarray, ee_pose: np.ndarray, task: str = "") -> None:
        self.actions = np.asarray(actions, dtype=np.float64)
        self.ee_pose = np.asarray(ee_pose, dtype=np.float64)
        self.task = task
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
        tasks = ds.meta.episodes[episode]["tasks"]
        return cls(np.stack(hf[ACTION_KEY])[rows], np.stack(hf[EE_POSE_KEY])[rows], str(tasks[0]) if tasks else "")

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


class LeRobotPolicy:
    """A LeRobot policy folder behind the robot's dict interface: observation dict -> 20-D action dict.

    Loads with LeRobot's own factory (``PreTrainedConfig`` -> the registered policy class ->
    ``from_pretrained``) and the folder's saved pre/post-processors (normalisation, tokenizer), so
    whatever LeRobot can load and ``select_action`` on runs here unchanged.

    Args:
        path: the policy folder.
        task: the instruction given to the policy at every step.
        device: torch device name.

    Raises:
        DeployError: not a policy folder, or its inputs/outputs do not fit the Marvin.
    """

    def __init__(self, path: str | Path, task: str, device: str = "cpu") -> None:
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        from umibridge.robots.marvin.marvin import VECTOR_KEYS

        self.path = Path(path)
        if not (self.path / "config.json").is_file():
            raise DeployError(f"{self.path} is not a LeRobot policy folder (no config.json)")
        self.task = task
        self.device = torch.device(device)
        cfg = PreTrainedConfig.from_pretrained(self.path)
        cfg.device = self.device.type
        if cfg.type == "smolvla":  # its VLM processor needs num2words (or the stand-in) to build
            from umibridge.policy.tiny_smolvla import ensure_num2words

            ensure_num2words()
        self.type = cfg.type
        self.policy = get_policy_class(cfg.type).from_pretrained(self.path, config=cfg).to(self.device).eval()
        self.pre, self.post = make_pre_post_processors(cfg, pretrained_path=str(self.path))
        self.image_keys = list(cfg.image_features)
        roles = {f"observation.images.{r}" for r in ("head", "left_wrist", "right_wrist")}
        unknown = [k for k in self.image_keys if k not in roles]
        action = cfg.output_features.get(ACTION_KEY)
        if unknown or action is None or tuple(action.shape) != (len(VECTOR_KEYS),):
            raise DeployError(f"{self.path}: the policy reads cameras {unknown or self.image_keys} and outputs "
                              f"{None if action is None else tuple(action.shape)}; the Marvin gives "
                              f"{sorted(roles)} and takes a ({len(VECTOR_KEYS)},) relative action")
        self.inference_s: list[float] = []

    def identity(self) -> dict[str, str]:
        """Which policy ran: folder, LeRobot type and the weights' content hash."""
        digest = hashlib.sha256((self.path / "model.safetensors").read_bytes()).hexdigest()
        return {"path": str(self.path), "type": self.type, "model_sha256": digest[:16]}

    def reset(self) -> None:
        """Clear the policy's action queue (a new episode)."""
        self.policy.reset()

    def select_action(self, observation: dict) -> dict[str, float]:
        """One 20-D relative action for the robot's current observation (LeRobot's ``predict_action``)."""
        from lerobot.utils.control_utils import predict_action

        from umibridge.robots.marvin.marvin import dict_to_vector, vector_to_dict

        frame: dict[str, Any] = {STATE_KEY: dict_to_vector(observation).astype(np.float32)}
        for key in self.image_keys:
            frame[key] = np.ascontiguousarray(observation[key.removeprefix("observation.images.")])
        t0 = time.perf_counter()
        action = predict_action(frame, self.policy, self.device, self.pre, self.post, use_amp=False,
                                task=self.task, robot_type="marvin")
        self.inference_s.append(time.perf_counter() - t0)
        return vector_to_dict(action.reshape(-1).float().cpu().numpy())


def parse_policy(spec: str) -> tuple[Path, int] | Path:
    """``replay:<root>#<episode>`` -> (root, episode); a LeRobot policy folder -> its path."""
    if not spec.startswith("replay:"):
        if (Path(spec) / "config.json").is_file():
            return Path(spec)
        raise ConfigError(f"--policy {spec!r}: give a LeRobot policy folder (with config.json) or "
                          "'replay:<DATASET_ROOT>#<EPISODE>'")
    body = spec[len("replay:"):]
    root, _, ep = body.partition("#")
    try:
        return Path(root), int(ep or 0)
    except ValueError:
        raise ConfigError(f"--policy {spec!r}: episode after '#' must be an integer") from None


def sim_scene_task(instruction: str) -> str | None:
    """The synthetic world's task whose instruction (or its reverse) is ``instruction``, if any."""
    from umibridge.synth.tasks import TASKS

    for spec in TASKS.values():
        if instruction in (spec.instruction, spec.reverse_instruction):
            return spec.name
    return None


def _start_joints(kin, start: dict[str, np.ndarray], home_deg) -> dict[str, np.ndarray]:
    from umibridge.robots.marvin.kinematics import IKFailure

    home = np.deg2rad(np.asarray(home_deg, dtype=np.float64))
    seeds = {"left": home[:7], "right": home[7:]}
    try:
        return {a: kin.ik(a, start[a], seeds[a]) for a in ARM_ORDER}
    except IKFailure as e:
        raise DeployError(f"the episode's start pose is unreachable: {e}") from e


def run_closed_loop(robot, policy, steps: int, reference: list[dict[str, np.ndarray]]) -> dict:
    """``steps`` ticks of observe -> select_action -> send_action; returns the run's figures.

    Args:
        robot: a connected :class:`~umibridge.robots.marvin.marvin.MarvinRobot`.
        policy: anything with ``select_action(observation) -> action dict``.
        steps: control ticks.
        reference: per frame, arm -> 4x4 TCP pose of the demonstration the run is compared with
            (tick t is compared with frame t + 1, where its action should have led).
    """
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
        "final_tracking_error_m": round(max(pos_err[-len(ARM_ORDER):]), 5) if pos_err else None,
    }


def run_deploy(dataset_root: str | Path, episode: int = 0, steps: int | None = None, dry_run: bool = True,
               report: str | Path | None = None, robot_config=None, policy_path: str | Path | None = None,
               device: str = "cpu") -> dict:
    """Run a policy in closed loop from ``episode``'s first frame and compare with that episode.

    Args:
        dataset_root: a converted Marvin LeRobot dataset holding the (held-out) demonstration.
        episode: its episode index: the start pose, the instruction and the reference trajectory.
        steps: control ticks (default: the episode's length).
        dry_run: True: the simulated backend; False: the real controller of ``robot_config``.
        report: demo report to update under ``"deploy"`` (None: none).
        robot_config: a :class:`MarvinRobotConfig` (default: the defaults, backend per ``dry_run``).
        policy_path: a LeRobot policy folder (None: replay the episode's recorded actions).
        device: torch device of a learned policy.

    Returns:
        ``steps``, ``control_rate_hz``, ``loop_rate_hz_achieved``, ``safety_events`` (by reason),
        tracking errors vs the demonstration, ``interference_backend``, ``soft_stopped`` and
        ``policy`` (what ran; for a learned policy its folder, type, weights hash and inference time).
    """
    from umibridge.report import update_report
    from umibridge.robots.marvin.config_marvin import MarvinRobotConfig
    from umibridge.robots.marvin.kinematics import MarvinKinematics
    from umibridge.robots.marvin.marvin import MarvinRobot

    cfg = robot_config if robot_config is not None else MarvinRobotConfig(backend="sim" if dry_run else "sdk")
    if dry_run and cfg.backend != "sim":
        raise DeployError("--dry-run needs robot.backend=sim")
    demo = ReplayPolicy.from_dataset(dataset_root, episode)
    policy = demo if policy_path is None else LeRobotPolicy(policy_path, demo.task, device)
    scene_task = sim_scene_task(demo.task)
    if policy_path is not None and cfg.backend == "sim" and scene_task and scene_task != cfg.sim.task:
        # The simulated cameras must show the demonstration's task: the policy acts on what it sees.
        log.info("sim scene: %s (the instruction %r), not %s", scene_task, demo.task, cfg.sim.task)
        cfg.sim.task = scene_task
    kin = MarvinKinematics(cfg.kinematics_config)
    q0 = _start_joints(kin, demo.start_poses(), cfg.home_joints_deg)
    robot = MarvinRobot(cfg, start_joints=q0 if cfg.backend == "sim" else None, kinematics=kin)
    robot.connect()
    try:
        robot.move_joints(q0)  # the real robot ramps to the start pose; the sim is already there
        policy.reset()
        figures = run_closed_loop(robot, policy, steps if steps is not None else len(demo), demo.reference_poses())
    finally:
        if robot.is_connected:
            robot.disconnect()
    if isinstance(policy, LeRobotPolicy):
        identity: dict[str, Any] = {**policy.identity(), "task": demo.task,
                                    "mean_inference_ms": round(1e3 * float(np.mean(policy.inference_s)), 2)
                                    if policy.inference_s else None}
    else:
        identity = {"type": "replay", "path": f"replay:{dataset_root}#{episode}"}
    figures.update({
        "backend": cfg.backend, "dataset": str(dataset_root), "episode": int(episode), "policy": identity,
        "safety_events": {k: v for k, v in robot.safety_log.counts().items() if k != "soft_stop"},
        "interference_backend": robot.gate.interference.backend if robot.gate.interference else None,
    })
    update_report(report, "deploy", figures)
    return figures


@dataclass
class DeployConfig:
    """``umibridge deploy`` options.

    Attributes:
        policy: a LeRobot policy folder, or ``replay:<DATASET_ROOT>#<EPISODE>``.
        robot: the robot config (``--robot.type=marvin --robot.backend=sim ...``).
        dry_run: force the simulated backend.
        steps: control ticks (default: the episode's length).
        report: demo report JSON to update.
        dataset: with a policy folder: the Marvin dataset of the held-out demonstration.
        episode: with a policy folder: that demonstration's episode index.
        device: torch device of a policy folder.
    """

    policy: str = ""
    robot: object = None  # a lerobot RobotConfig; typed in main() so draccus sees the registry
    dry_run: bool = False
    steps: int | None = None
    report: Path | None = None
    dataset: Path | None = None
    episode: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        if not self.policy:
            raise ConfigError("--policy is required (a LeRobot policy folder, or replay:<DATASET_ROOT>#<EPISODE>)")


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
    spec = parse_policy(cfg.policy)
    policy_path = None
    if isinstance(spec, Path):
        if cfg.dataset is None:
            raise ConfigError("--policy DIR needs --dataset ROOT (and --episode N): the held-out demonstration "
                              "it starts from and is compared with")
        policy_path, (root, episode) = spec, (cfg.dataset, cfg.episode)
    else:
        root, episode = spec
    robot_cfg = cfg.robot
    if cfg.dry_run:
        robot_cfg.backend = "sim"
    figures = run_deploy(root, episode, cfg.steps, dry_run=robot_cfg.backend == "sim", report=cfg.report,
                         robot_config=robot_cfg, policy_path=policy_path, device=cfg.device)
    print(json.dumps(figures, indent=2, sort_keys=True))
    return 1 if figures["soft_stopped"] and figures["steps"] < (cfg.steps or 1) else 0
