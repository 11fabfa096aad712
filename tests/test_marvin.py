"""The Marvin LeRobot adapter on the simulated backend with the real CCS-M6 kinematics."""

from __future__ import annotations

import numpy as np
import pytest
from marvin_fixtures import require_cfg, scripted_episode

from umibridge.config import ConfigError
from umibridge.geometry import ARM_ORDER, make_pose, pack_arm


@pytest.fixture(scope="module")
def cfg_path():
    return require_cfg()


@pytest.fixture(scope="module")
def kin(cfg_path):
    from umibridge.robots.marvin.kinematics import MarvinKinematics

    return MarvinKinematics(cfg_path)


def make_robot(tmp_path, cfg_path, state="relative", **safety):
    from umibridge.deploy import make_robot as make_marvin
    from umibridge.robots.marvin.config_marvin import MarvinRobotConfig, MarvinSafetyConfig

    cfg = MarvinRobotConfig(kinematics_config=cfg_path, calibration_dir=tmp_path / "calib", state=state,
                            safety=MarvinSafetyConfig(**safety), safety_log=tmp_path / "safety.jsonl")
    robot = make_marvin(cfg)  # the sim backend, seeing the synthetic scene of cfg.sim
    robot.connect()
    return robot


def rel_action(dp_left=(0, 0, 0), dp_right=(0, 0, 0), g=0.08):
    from umibridge.robots.marvin.marvin import vector_to_dict

    blocks = [pack_arm(make_pose(np.eye(3), np.asarray(dp, float)), g) for dp in (dp_left, dp_right)]
    return vector_to_dict(np.concatenate(blocks))


def test_fk_ik_round_trip(kin):
    from umibridge.robots.marvin.config_marvin import MarvinRobotConfig

    home = np.deg2rad(np.asarray(MarvinRobotConfig().home_joints_deg))
    rng = np.random.default_rng(0)
    for a, q0 in (("left", home[:7]), ("right", home[7:])):
        for _ in range(5):
            q = q0 + rng.uniform(-0.1, 0.1, 7)
            T = kin.fk(a, q)
            q2 = kin.ik(a, T, q + 0.03)  # seeded near the answer, as in the control loop
            np.testing.assert_allclose(kin.fk(a, q2), T, atol=1e-6)


def test_features_and_observation(tmp_path, cfg_path):
    from umibridge.robots.marvin.marvin import VECTOR_KEYS
    from umibridge.schema import manipulation_features

    robot = make_robot(tmp_path, cfg_path)
    assert list(robot.action_features) == list(VECTOR_KEYS)
    assert list(VECTOR_KEYS) == manipulation_features()["observation.state"]["names"]
    obs = robot.get_observation()
    assert set(obs) == set(robot.observation_features)
    assert obs["head"].shape == (224, 224, 3) and obs["head"].dtype == np.uint8
    # first observation: identity relative pose; then moving 1 cm forward shows up as dp
    assert abs(obs["left.dx"]) < 1e-9 and abs(obs["left.r00"] - 1) < 1e-9
    for _ in range(10):
        robot.send_action(rel_action((0.001, 0, 0), (0.001, 0, 0)))
    obs2 = robot.get_observation()
    assert 0.008 < np.hypot(obs2["left.dx"], np.hypot(obs2["left.dy"], obs2["left.dz"])) < 0.0105
    robot.disconnect()
    assert not robot.is_connected


def test_absolute_state_is_the_measured_tcp_pose(tmp_path, cfg_path):
    """``robot.state=absolute`` (a policy trained with ``--data.state absolute``): the pose fields are the TCP pose."""
    from umibridge.geometry import pose_to_pose9d
    from umibridge.robots.marvin.marvin import dict_to_vector

    robot = make_robot(tmp_path, cfg_path, state="absolute")
    for _ in range(5):
        robot.send_action(rel_action((0.001, 0, 0), (0, 0.001, 0), g=0.05))
    v = dict_to_vector(robot.get_observation(images=False))
    tcp = robot.measured_tcp()
    for i, arm in enumerate(ARM_ORDER):
        np.testing.assert_allclose(v[10 * i:10 * i + 9], pose_to_pose9d(tcp[arm]), atol=1e-9)
        assert abs(v[10 * i + 9] - robot.last_feedback.gripper[arm]) < 1e-12
    robot.disconnect()
    with pytest.raises(ConfigError, match="robot.state"):
        make_robot(tmp_path, cfg_path, state="table")


def test_joint_limit_rule(tmp_path, cfg_path):
    robot = make_robot(tmp_path, cfg_path, max_joint_speed_rad_s=100.0)
    q = {a: robot._q_cmd[a].copy() for a in ARM_ORDER}
    q["left"][3] = robot.kinematics.limits["left"].upper[3] + 0.05
    n_cmd = len(robot.controller.commands)
    assert not robot.send_joint_positions(q)
    assert "joint_limit" in robot.safety_log.counts()
    # the rejected target never reached the controller: only the hold (last accepted) command did
    np.testing.assert_allclose(robot.controller.commands[n_cmd]["left"], robot._q_cmd["left"])
    assert np.all(robot.controller.q["left"] <= robot.kinematics.limits["left"].upper)


def test_too_fast_steps_are_rejected(tmp_path, cfg_path):
    robot = make_robot(tmp_path, cfg_path)
    before = robot.measured_tcp()["left"][:3, 3].copy()
    out = robot.send_action(rel_action((0.05, 0, 0)))  # 5 cm in 33 ms = 1.5 m/s > 0.5 m/s
    assert out == robot.hold_action()
    assert "tcp_speed" in robot.safety_log.counts()
    np.testing.assert_allclose(robot.measured_tcp()["left"][:3, 3], before, atol=1e-9)
    q = {a: robot._q_cmd[a] + 0.2 for a in ARM_ORDER}  # 0.2 rad in one tick = 6 rad/s
    assert not robot.send_joint_positions(q)
    assert "joint_speed" in robot.safety_log.counts()


def test_ik_failure_holds(tmp_path, cfg_path):
    robot = make_robot(tmp_path, cfg_path, max_tcp_speed_m_s=100.0, workspace_min_m=(-9, -9, -9),
                       workspace_max_m=(9, 9, 9))
    out = robot.send_action(rel_action((1.5, 0, 0)))  # 1.5 m beyond the reach of the arm
    assert out == robot.hold_action()
    assert "ik_failure" in robot.safety_log.counts()


def test_collision_rule_stops_before_contact(tmp_path, cfg_path):
    robot = make_robot(tmp_path, cfg_path)
    # swing both shoulders (J2) so the forearms fold towards the torso column (CX_BASE_FL):
    # from the home pose the model reports contact after ~30 deg
    start = {a: robot._q_cmd[a].copy() for a in ARM_ORDER}
    hit = False
    for k in range(1, 90):
        q = {"left": start["left"] + np.array([0, -0.01 * k, 0, 0, 0, 0, 0]),
             "right": start["right"] + np.array([0, 0.01 * k, 0, 0, 0, 0, 0])}
        if not robot.send_joint_positions(q):
            hit = True
            break
    assert hit and "collision" in robot.safety_log.counts(), robot.safety_log.counts()
    # the arms never entered interference: the last executed command is clear
    assert robot.gate.interference.collisions(robot.controller.q["left"], robot.controller.q["right"]) == []
    event = [e for e in robot.safety_log.events if e.reason == "collision"][0]
    assert event.detail["pairs"] and event.detail["backend"] in ("sdk", "port")


def test_stale_observation_is_rejected(tmp_path, cfg_path):
    robot = make_robot(tmp_path, cfg_path)
    robot.controller.freeze_feedback()
    results = [robot.send_action(rel_action((0.001, 0, 0))) for _ in range(6)]
    assert "stale_observation" in robot.safety_log.counts()
    assert results[-1] == robot.hold_action()


def test_disconnect_mid_run_soft_stops(tmp_path, cfg_path):
    from umibridge.robots.marvin.marvin import MarvinSafetyStop

    robot = make_robot(tmp_path, cfg_path)
    robot.controller.fail_after(3)
    with pytest.raises(MarvinSafetyStop):
        for _ in range(10):
            robot.get_observation()
            robot.send_action(rel_action((0.001, 0, 0)))
    counts = robot.safety_log.counts()
    assert counts["controller_error"] == 1 and counts["soft_stop"] == 1
    assert robot.controller.soft_stopped and robot.stopped
    with pytest.raises(MarvinSafetyStop):
        robot.send_action(rel_action())
    lines = (tmp_path / "safety.jsonl").read_text().splitlines()
    assert any('"controller_error"' in line for line in lines)


def test_chunk_execution_with_latency(tmp_path, cfg_path, kin):
    from umibridge.geometry import relative_forward
    from umibridge.robots.marvin.marvin import VECTOR_KEYS

    robot = make_robot(tmp_path, cfg_path)
    _, T, g = scripted_episode(kin, robot.config.home_joints_deg, n=30)
    robot.get_observation()
    base = robot.measured_tcp()
    chunk = np.stack([np.concatenate([pack_arm(relative_forward(T[a][k], base[a]), g[a][k]) for a in ARM_ORDER])
                      for k in range(30)])
    assert chunk.shape == (30, len(VECTOR_KEYS))
    n = robot.send_action_chunk(chunk)
    assert n == 29  # row 0 is due now (UMI drops it)
    for _ in range(35):
        robot.control_step()
    err = np.linalg.norm(robot.measured_tcp()["left"][:3, 3] - T["left"][-1][:3, 3])
    assert err < 0.002
    for _ in range(20):  # the schedule ran out: the watchdog holds and reports once
        robot.control_step()
    assert robot.safety_log.counts().get("command_timeout") == 1


def test_registry_and_plugin(tmp_path, cfg_path):
    from dataclasses import make_dataclass

    import draccus
    from lerobot.robots.config import RobotConfig
    from lerobot.robots.utils import make_robot_from_config
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    import sys

    assert "lerobot_robot_marvin" in sys.modules
    assert "marvin" in RobotConfig.get_known_choices()

    Holder = make_dataclass("Holder", [("robot", RobotConfig)])  # a config holding `robot: RobotConfig`
    cfg = draccus.parse(Holder, args=["--robot.type=marvin", "--robot.control_rate_hz=20",
                                      f"--robot.calibration_dir={tmp_path}"])
    assert cfg.robot.type == "marvin" and cfg.robot.control_rate_hz == 20
    robot = make_robot_from_config(cfg.robot)
    assert type(robot).__name__ == "MarvinRobot" and not robot.is_connected
    robot.connect()  # the sim backend renders its own cameras (stock LeRobot scripts pass none)
    assert robot.is_connected
    robot.disconnect()
    assert not robot.is_connected


def test_sdk_controller_against_fake_facade(tmp_path):
    from fake_marvin import FakeMarvinController

    from umibridge.robots.marvin.controllers import SdkMarvinController

    fake = FakeMarvinController()
    c = SdkMarvinController("10.0.0.2", facade=fake)
    c.connect()
    c.configure(25)
    fb = c.read()
    np.testing.assert_allclose(fb.q["right"], np.deg2rad(fake.joints_deg[1]))
    c.command({"left": np.deg2rad(np.arange(7.0)), "right": np.zeros(7)}, {"left": 0.05, "right": 0.06})
    c.soft_stop()
    c.disconnect()
    names = [call[0] for call in fake.calls]
    assert names[:3] == ["connect", "subscribe", "clear_set"]  # error cleared on connect (the fake starts in error)
    assert ("set_state", "A", 1) in fake.calls and ("set_vel_acc", "B", 25, 25) in fake.calls
    cmd = [call for call in fake.calls if call[0] == "set_joint_cmd_pose"]
    assert cmd[0][1] == "A" and np.allclose(cmd[0][2], np.arange(7.0))  # degrees on the wire
    i = names.index("set_joint_cmd_pose")
    assert names[i - 1] == "clear_set" and names[i + 2] == "send_cmd"
    assert ("soft_stop", "AB") in fake.calls and names[-1] == "release_robot"


@pytest.mark.parametrize(("gripper", "reason"), [(float("nan"), "non_finite"), (float("inf"), "non_finite"),
                                                 (5.0, "gripper_range"), (-5.0, "gripper_range")])
def test_bad_gripper_command_is_held_with_an_event(tmp_path, cfg_path, gripper, reason):
    robot = make_robot(tmp_path, cfg_path)
    g_before = dict(robot._g_cmd)
    action = rel_action((0.001, 0, 0), (0.001, 0, 0))
    action["right.gripper"] = gripper
    assert robot.send_action(action) == robot.hold_action()
    events = [e for e in robot.safety_log.events if e.reason == reason]
    assert events and events[0].arm == "right" and events[0].detail["field"] == "gripper"
    # the rejected width never reached the controller: it still holds the last accepted command
    assert robot.controller.g_cmd == g_before and np.isfinite(list(robot.controller.g_cmd.values())).all()
    q = {a: robot._q_cmd[a].copy() for a in ARM_ORDER}
    assert not robot.send_joint_positions(q, {"left": 0.05, "right": gripper})
    assert robot.controller.g_cmd == g_before


def test_gripper_noise_within_the_slack_is_clipped_and_sent(tmp_path, cfg_path):
    robot = make_robot(tmp_path, cfg_path)
    action = rel_action(g=0.0)
    action["left.gripper"] = -0.002  # a policy's regression noise just below "closed"
    assert robot.send_action(action) == action
    assert robot.controller.g_cmd["left"] == 0.0 and not robot.safety_log.events


def test_sdk_controller_refuses_non_finite_values(tmp_path):
    from fake_marvin import FakeMarvinController

    from umibridge.robots.marvin.controllers import SdkMarvinController

    fake = FakeMarvinController()
    written = []
    c = SdkMarvinController("10.0.0.2", facade=fake, gripper_writer=lambda arm, w: written.append((arm, w)))
    c.connect()
    with pytest.raises(ValueError, match="gripper"):
        c.command({"left": np.zeros(7), "right": np.zeros(7)}, {"left": 0.05, "right": float("nan")})
    with pytest.raises(ValueError, match="joint"):
        c.command({"left": np.full(7, np.nan), "right": np.zeros(7)}, {"left": 0.05, "right": 0.05})
    assert not written and not [call for call in fake.calls if call[0] == "set_joint_cmd_pose"]


def count_commands(robot) -> list:
    """Wrap the controller's ``command`` so a test sees every (q, gripper) that reached it."""
    sent = []
    real = robot.controller.command

    def command(q, g):
        sent.append((q, g))
        return real(q, g)

    robot.controller.command = command
    return sent


@pytest.mark.parametrize("arm", ["left", "right"])
def test_move_joints_to_a_non_finite_target_is_a_safety_event_and_sends_nothing(tmp_path, cfg_path, arm):
    robot = make_robot(tmp_path, cfg_path)
    sent = count_commands(robot)
    q = robot.commanded_joints
    q[arm][3] = np.nan
    assert robot.move_joints(q) == 0  # was: ValueError "cannot convert float NaN to integer"
    (event,) = robot.safety_log.events
    assert event.reason == "non_finite" and event.arm == arm
    assert event.detail == {"field": "move_joints.q_target", "joints": [3]}
    assert robot.move_joints(robot.commanded_joints, speed_fraction=float("nan")) == 0
    assert robot.safety_log.events[-1].detail["field"] == "move_joints.speed_fraction"
    assert not sent and robot.step == 0
    with pytest.raises(ValueError, match="speed_fraction"):
        robot.move_joints(robot.commanded_joints, speed_fraction=0.0)


def chunk_of(robot, n: int = 6) -> np.ndarray:
    from umibridge.geometry import relative_forward

    robot.get_observation()
    base = robot.measured_tcp()
    rows = []
    for k in range(n):
        rows.append(np.concatenate([pack_arm(relative_forward(base[a] @ make_pose(np.eye(3), [0.001 * k, 0, 0]),
                                                              base[a]), 0.08) for a in ARM_ORDER]))
    return np.stack(rows)


@pytest.mark.parametrize(("kwargs", "reason", "field"), [
    ({"dt": float("nan")}, "non_finite", "send_action_chunk.dt"),
    ({"dt": float("inf")}, "non_finite", "send_action_chunk.dt"),
    ({"obs_timestamp": float("nan")}, "non_finite", "send_action_chunk.obs_timestamp"),
    ({"dt": 0.0}, "chunk_timing", None),
    ({"dt": -0.1}, "chunk_timing", None),
])
def test_chunk_with_bad_timing_is_a_safety_event_and_keeps_the_schedule(tmp_path, cfg_path, kwargs, reason, field):
    robot = make_robot(tmp_path, cfg_path)
    sent = count_commands(robot)
    chunk = chunk_of(robot)
    assert robot.send_action_chunk(chunk) == 5
    schedule = robot.schedule
    assert robot.send_action_chunk(chunk, **kwargs) == 0  # dt=nan: ValueError at the next control_step
    (event,) = robot.safety_log.events
    assert event.reason == reason and (field is None or event.detail["field"] == field), event
    assert robot.schedule is schedule and not sent  # the refused chunk replaced nothing and sent nothing
    assert robot.control_step()  # the accepted chunk runs on
    assert len(sent) == 1 and np.isfinite(np.concatenate(list(sent[0][0].values()))).all()


@pytest.mark.parametrize(("value", "reason"), [(np.nan, "non_finite"), (np.inf, "non_finite"),
                                               (0.0, "degenerate_rotation")])
def test_chunk_rows_that_are_no_pose_are_a_safety_event(tmp_path, cfg_path, value, reason):
    robot = make_robot(tmp_path, cfg_path)
    sent = count_commands(robot)
    chunk = chunk_of(robot)
    if value == 0.0:
        chunk[4, 13:19] = 0.0  # the right arm's 6-D rotation: no rotation at all (was: slerp ValueError)
    else:
        chunk[4, 11] = value  # right.dy (was: LinAlgError "SVD did not converge" at control_step)
    assert robot.send_action_chunk(chunk) == 0
    (event,) = robot.safety_log.events
    assert event.reason == reason and event.arm == "right" and event.detail["rows"] == [4], event
    assert robot.schedule is None and not robot.control_step() and all(
        np.array_equal(q["right"], robot.commanded_joints["right"]) for q, _ in sent)  # held, never the bad row


def test_action_with_no_rotation_is_held_with_an_event(tmp_path, cfg_path):
    robot = make_robot(tmp_path, cfg_path)
    action = rel_action()
    for k in ("r00", "r01", "r02", "r10", "r11", "r12"):
        action[f"left.{k}"] = 0.0
    assert robot.send_action(action) == robot.hold_action()
    assert [(e.reason, e.arm) for e in robot.safety_log.events] == [("degenerate_rotation", "left")]
