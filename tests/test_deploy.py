"""Closed-loop replay on the simulated Marvin, the deploy CLI, teleop recording, interference port."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from marvin_fixtures import require_cfg, scripted_episode, write_dataset

from umibridge.geometry import ARM_ORDER


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from umibridge.robots.marvin.config_marvin import MarvinRobotConfig
    from umibridge.robots.marvin.kinematics import MarvinKinematics

    kin = MarvinKinematics(require_cfg())
    _, T, g = scripted_episode(kin, MarvinRobotConfig().home_joints_deg, n=40)
    return write_dataset(tmp_path_factory.mktemp("ds") / "marvin", T, g), T


def test_replay_reproduces_recorded_trajectory(dataset, tmp_path, monkeypatch):
    from umibridge.deploy import DeployConfig, run
    from umibridge.robots.marvin.kinematics import MarvinKinematics

    monkeypatch.setenv("HF_LEROBOT_CALIBRATION", str(tmp_path / "calib"))
    loads = []
    load = MarvinKinematics.__post_init__

    def counted_load(self):
        loads.append(self.config_path)
        load(self)

    monkeypatch.setattr(MarvinKinematics, "__post_init__", counted_load)
    root, _ = dataset
    cfg = DeployConfig(policy=f"replay:{root}#0", dry_run=True)
    figures = run(cfg)
    assert len(loads) == 1  # the start-pose IK and the robot share one kinematics
    assert figures["steps"] == 40 and not figures["soft_stopped"]
    assert figures["safety_events"] == {}
    # Stated tolerance: 3 mm / 1 deg; the 20 ms joint lag at 30 Hz leaves ~0.4 mm per 2 mm step
    # (float32 actions integrate to < 0.1 mm).
    assert figures["max_tracking_error_m"] < 0.003, figures
    assert figures["max_rotation_error_deg"] < 1.0, figures
    assert figures["policy"] == {"type": "replay", "path": f"replay:{root}#0"} and figures["backend"] == "sim"


def test_deploy_starts_the_grippers_at_the_demonstration_opening(dataset, tmp_path, monkeypatch):
    """A demonstration whose grippers start half closed is deployed from that opening, not fully open."""
    from umibridge.deploy import DeployConfig, run
    from umibridge.robots.marvin.controllers import SimMarvinController

    monkeypatch.setenv("HF_LEROBOT_CALIBRATION", str(tmp_path / "calib"))
    _, T = dataset
    g = {a: np.linspace(0.05, 0.02, len(T[a])) for a in ARM_ORDER}
    root = write_dataset(tmp_path / "half_closed", T, g)
    started = []
    init = SimMarvinController.__init__

    def spy(self, *args, **kwargs):
        init(self, *args, **kwargs)
        started.append(dict(self.g))

    monkeypatch.setattr(SimMarvinController, "__init__", spy)
    figures = run(DeployConfig(policy=f"replay:{root}#0", dry_run=True))
    assert len(started) == 1
    assert started[0] == pytest.approx({a: 0.05 for a in ARM_ORDER}, abs=1e-6)
    assert figures["safety_events"] == {} and figures["max_tracking_error_m"] < 0.003, figures


def test_cli_dry_run(dataset, tmp_path, capsys):
    from umibridge.deploy.cli import main

    root, _ = dataset
    rc = main([f"--policy=replay:{root}#0", "--robot.type=marvin", "--dry-run", "--steps=5",
               f"--robot.calibration_dir={tmp_path}"])
    assert rc == 0
    assert '"steps": 5' in capsys.readouterr().out


def test_bad_policy_spec_is_named():
    from umibridge.config import ConfigError
    from umibridge.deploy import parse_policy

    with pytest.raises(ConfigError, match="replay"):
        parse_policy("checkpoint.safetensors")


def test_recording_path_is_readable(tmp_path):
    from umibridge.deploy import make_robot
    from umibridge.formats.marvin_teleop import read_marvin_episode
    from umibridge.robots.marvin.config_marvin import MarvinRobotConfig
    from umibridge.robots.marvin.recording import MarvinTeleopRecorder

    cfg = MarvinRobotConfig(kinematics_config=require_cfg(), calibration_dir=tmp_path / "calib")
    robot = make_robot(cfg)
    robot.connect()
    rec = MarvinTeleopRecorder(robot, task="wipe the stain")
    start = robot.commanded_joints
    for k in range(6):  # a joint-space teleop stream
        obs = robot.get_observation()
        rec.sample(obs)
        robot.send_joint_positions({a: start[a] + 0.01 * k for a in ARM_ORDER}, {"left": 0.05, "right": 0.07})
    path = rec.write(tmp_path / "marvin/teleop/session_000/episode_000000.hdf5")
    robot.disconnect()
    ep = read_marvin_episode(path)
    assert ep.qpos.shape == (6, 14) and ep.images["head"].decode(0).shape == (224, 224, 3)
    np.testing.assert_allclose(ep.qpos_cmd[-1, :7], np.rad2deg(start["left"] + 0.04), atol=1e-9)
    assert ep.cameras["left_wrist"].model == "fisheye_kb4"


def test_recorded_teleop_converts_to_lerobot(tmp_path):
    """Recording path end to end: simulated teleop -> our HDF5 -> the Marvin converter -> LeRobot."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from umibridge import converters
    from umibridge.converters import make_config
    from umibridge.deploy import make_robot
    from umibridge.geometry import pose9d_to_pose
    from umibridge.robots.marvin.config_marvin import MarvinRobotConfig
    from umibridge.robots.marvin.kinematics import MarvinKinematics
    from umibridge.robots.marvin.recording import MarvinTeleopRecorder

    cfg = MarvinRobotConfig(kinematics_config=require_cfg(), calibration_dir=tmp_path / "calib")
    robot = make_robot(cfg)
    robot.connect()
    rec = MarvinTeleopRecorder(robot, task="wipe the stain", task_name="stain_wiping")
    start = robot.commanded_joints
    for k in range(12):
        rec.sample(robot.get_observation())
        robot.send_joint_positions({a: start[a] + 0.004 * k for a in ARM_ORDER}, {"left": 0.05, "right": 0.07})
    raw = tmp_path / "raw_marvin"
    rec.write(raw / "stain_wiping/session_000/episode_000000.hdf5")
    robot.disconnect()

    out = tmp_path / "ds"
    figures = converters.run(make_config("marvin", raw, out, resolution="64x64", vcodec="h264",
                                         kinematics_config=require_cfg()))
    assert figures["episodes"] == 1, figures
    ds = LeRobotDataset("local/marvin_teleop", root=out, video_backend="pyav")
    assert ds.num_episodes == 1 and 10 <= ds.num_frames <= 12
    # The converter's FK of the recorded joints equals the adapter's own kinematics.
    kin = MarvinKinematics(require_cfg())
    from umibridge.formats.marvin_teleop import read_marvin_episode

    ep = read_marvin_episode(raw / "stain_wiping/session_000/episode_000000.hdf5")
    item = ds[0]
    T_left = pose9d_to_pose(item["observation.ee_pose"][:9].numpy().astype(np.float64))
    T_fk = kin.fk("left", np.deg2rad(ep.qpos[0, :7]))
    np.testing.assert_allclose(T_left[:3, 3], T_fk[:3, 3], atol=1e-4)
    assert item["task"] == "wipe the stain"


def test_interference_port_matches_sdk_and_sees_joints():
    from umibridge.robots.marvin.interference import CCSM6InterferenceModel, InterferenceChecker, SdkInterference

    model, sdk = CCSM6InterferenceModel(), SdkInterference()
    zero = np.zeros(14)
    np.testing.assert_allclose(model.spans(zero), sdk.spans(zero), atol=1e-6)
    posed = np.array([0, 60, 0, 90, 0, 0, 0] * 2, dtype=float)
    assert model.spans(posed).min() < 0 < model.spans(zero).min()  # forearms cross when both elbows fold in
    assert [p[:2] for p in model.collisions(posed)] and not model.collisions(zero)
    checker = InterferenceChecker()
    assert checker.backend in ("sdk", "port") and checker.sdk_reference_error_mm < 1e-3


class DemoChunkPolicy:
    """Outputs the demonstration's own action chunks as ``train-policy`` builds them, LeRobot-style.

    Chunk of frame t = the LeRobot item of frame t with the policy's ``action_delta_indices`` turned
    into ``delta_timestamps`` at the dataset's fps (``Stage2Dataset``'s rule); its first
    ``n_action_steps`` rows are handed out one per tick, as SmolVLA's ``select_action`` queue does,
    then the next chunk is read at the frame reached.
    """

    def __init__(self, root, action_delta_indices, n_action_steps: int) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

        from umibridge.converters.reader import open_dataset

        fps = LeRobotDatasetMetadata("local/marvin_test", root=root).fps
        self.ds = open_dataset(root, delta_timestamps={"action": [i / fps for i in action_delta_indices]})
        self.n_action_steps, self.t, self.queue, self.chunks = n_action_steps, 0, [], 0

    def reset(self) -> None:
        self.t, self.queue = 0, []

    def select_action(self, observation: dict) -> dict[str, float]:
        from umibridge.robots.marvin.marvin import vector_to_dict

        if not self.queue:
            chunk = self.ds[min(self.t, len(self.ds) - 1)]["action"].numpy()
            self.queue = list(chunk[: self.n_action_steps])
            self.chunks += 1
        self.t += 1
        return vector_to_dict(self.queue.pop(0))


def test_a_policy_emitting_the_training_chunks_replays_the_demonstration(dataset, tmp_path, monkeypatch):
    """The chunk convention the trainer defines is the one the deploy integrates (docs/policy.md, actions).

    Each chunk row is a per-step pose delta ``inv(T_t) T_{t+1}`` applied to the last commanded pose:
    executing the training chunks of the demonstration, 10 rows per re-plan, replays it within the
    replay tolerance (3 mm / 1 deg).
    """
    from umibridge.deploy.closed_loop import make_robot, run_closed_loop, start_joints
    from umibridge.deploy.policies import ReplayPolicy
    from umibridge.policy.tiny_smolvla import build_tiny_vlm, tiny_smolvla_config
    from umibridge.robots.marvin.config_marvin import MarvinRobotConfig
    from umibridge.robots.marvin.kinematics import MarvinKinematics

    monkeypatch.setenv("HF_LEROBOT_CALIBRATION", str(tmp_path / "calib"))
    root, _ = dataset
    smolvla = tiny_smolvla_config(build_tiny_vlm(tmp_path / "vlm"), ["observation.images.head"])
    policy = DemoChunkPolicy(root, smolvla.action_delta_indices, smolvla.n_action_steps)
    demo = ReplayPolicy.from_dataset(root, 0)
    robot_cfg = dataclasses.replace(MarvinRobotConfig(), backend="sim")
    kin = MarvinKinematics(robot_cfg.kinematics_config)
    q0 = start_joints(kin, demo.start_poses(), robot_cfg.home_joints_deg)
    robot = make_robot(robot_cfg, kinematics=kin, start_joints=q0)
    robot.connect()
    try:
        policy.reset()
        figures = run_closed_loop(robot, policy, len(demo), demo.reference_poses())
    finally:
        robot.disconnect()
    assert policy.chunks == 4  # 40 ticks, 10 actions per chunk
    assert figures["max_tracking_error_m"] < 0.003, figures
    assert figures["max_rotation_error_deg"] < 1.0, figures
