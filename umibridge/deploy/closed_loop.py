"""The closed loop of ``umibridge deploy``: a policy on the Marvin (real or simulated) from a demonstration's start.

:func:`make_robot` is where the simulation is wired: a ``sim`` backend gets the synthetic world's live
tabletop (:class:`~umibridge.synth.tabletop.TabletopSim`: objects grasped, carried and put down) as its
cameras, so the robot package itself
depends on no simulator.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any

import numpy as np

from umibridge.deploy.config_deploy import DeployConfig
from umibridge.deploy.policies import DeployError, LeRobotPolicy, ReplayPolicy, check_policy_folder
from umibridge.geometry import ARM_ORDER, geodesic_distance_np
from umibridge.robots.marvin.config_marvin import MarvinRobotConfig
from umibridge.robots.marvin.kinematics import IKFailure, MarvinKinematics
from umibridge.robots.marvin.marvin import MarvinRobot, MarvinSafetyStop
from umibridge.synth.tabletop import TabletopSim
from umibridge.synth.tasks import TASKS

log = logging.getLogger(__name__)


def sim_scene_task(instruction: str) -> str | None:
    """The synthetic world's task whose instruction (or its reverse) is ``instruction``, if any."""
    for spec in TASKS.values():
        if instruction in (spec.instruction, spec.reverse_instruction):
            return spec.name
    return None


def make_robot(cfg: MarvinRobotConfig, kinematics: MarvinKinematics | None = None,
               start_joints: dict[str, np.ndarray] | None = None,
               start_gripper: dict[str, float] | None = None) -> MarvinRobot:
    """The Marvin of ``cfg``; with the ``sim`` backend its cameras show the synthetic scene of ``cfg.sim``.

    Args:
        cfg: the robot config.
        kinematics: already loaded kinematics of ``cfg.kinematics_config`` (default: loaded on connect).
        start_joints: arm -> (7,) radians where the simulated arms start (default: the home pose).
        start_gripper: arm -> opening (metres) the simulated grippers start at (default: fully open).
    """
    cameras = None
    if cfg.backend == "sim":
        cameras = TabletopSim(task=cfg.sim.task, scene=cfg.sim.scene, seed=cfg.sim.seed,
                              size=cfg.image_shape("head")[0])
    return MarvinRobot(cfg, start_joints=start_joints, start_gripper=start_gripper, kinematics=kinematics,
                       sim_cameras=cameras)


def start_joints(kin: MarvinKinematics, start: dict[str, np.ndarray], home_deg) -> dict[str, np.ndarray]:
    """Arm -> (7,) radians reaching the ``start`` TCP poses (body frame), IK seeded from the home pose.

    Raises:
        DeployError: a start pose is unreachable.
    """
    home = np.deg2rad(np.asarray(home_deg, dtype=np.float64))
    seeds = {"left": home[:7], "right": home[7:]}
    try:
        return {a: kin.ik(a, start[a], seeds[a]) for a in ARM_ORDER}
    except IKFailure as e:
        raise DeployError(f"the episode's start pose is unreachable: {e}") from e


def run_closed_loop(robot, policy, steps: int, reference: list[dict[str, np.ndarray]], progress: bool = True) -> dict:
    """``steps`` ticks of observe -> select_action -> send_action; returns the run's figures.

    Args:
        robot: a connected :class:`~umibridge.robots.marvin.marvin.MarvinRobot`.
        policy: anything with ``select_action(observation) -> action dict``; one with ``needs_observation()``
            (a LeRobot policy executing its chunk) has the cameras read only when it will look at them.
        steps: control ticks.
        reference: per frame, arm -> 4x4 TCP pose of the demonstration the run is compared with
            (tick t is compared with frame t + 1, where its action should have led).
        progress: a progress bar of ticks (shown on a terminal only).
    """
    from tqdm import tqdm

    pos_err, rot_err = [], []
    t0 = time.perf_counter()
    done = 0
    stopped = False
    needs = getattr(policy, "needs_observation", lambda: True)
    try:
        for t in tqdm(range(steps), desc="deploy: ticks", disable=None if progress else True, leave=False):
            obs = robot.get_observation(images=needs())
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


def run(cfg: DeployConfig) -> dict[str, Any]:
    """Run the policy in closed loop from the demonstration's first frame and compare with that demonstration.

    ``cfg.robot`` is left as it is: the dry run's backend and the simulated scene (the demonstration's
    task, so that a learned policy sees what it was asked to do) go to a copy.

    Returns:
        ``steps``, ``control_rate_hz``, ``loop_rate_hz_achieved``, ``safety_events`` (by reason),
        tracking errors vs the demonstration, ``interference_backend``, ``soft_stopped``, ``backend``,
        ``dataset``, ``episode`` and ``policy`` (what ran; for a learned policy its folder, type,
        weights hash and inference time).

    Raises:
        DeployError: the demonstration is missing or its start pose is unreachable, or the policy
            folder lacks a file (:func:`~umibridge.deploy.policies.check_policy_folder`) or does not fit the Marvin.
    """
    robot_cfg = dataclasses.replace(cfg.robot, backend="sim") if cfg.dry_run else cfg.robot
    policy_path = cfg.policy_path
    if policy_path is not None:
        check_policy_folder(policy_path)  # a missing file is named before the demonstration is read
    dataset_root, episode = cfg.demonstration
    demo = ReplayPolicy.from_dataset(dataset_root, episode)
    policy = demo if policy_path is None else LeRobotPolicy(policy_path, demo.task, cfg.device)
    if isinstance(policy, LeRobotPolicy) and policy.state != robot_cfg.state:
        log.info("robot.state: %s, the state the policy was trained on", policy.state)
        robot_cfg = dataclasses.replace(robot_cfg, state=policy.state)
    scene_task = sim_scene_task(demo.task)
    if policy_path is not None and robot_cfg.backend == "sim" and scene_task and scene_task != robot_cfg.sim.task:
        # The simulated cameras must show the demonstration's task: the policy acts on what it sees.
        log.info("sim scene: %s (the instruction %r), not %s", scene_task, demo.task, robot_cfg.sim.task)
        robot_cfg = dataclasses.replace(robot_cfg, sim=dataclasses.replace(robot_cfg.sim, task=scene_task))
    kin = MarvinKinematics(robot_cfg.kinematics_config)
    q0 = start_joints(kin, demo.start_poses(), robot_cfg.home_joints_deg)
    g0 = demo.start_width()  # the demonstration's openings at its first frame, not fully open
    sim = robot_cfg.backend == "sim"
    robot = make_robot(robot_cfg, kinematics=kin, start_joints=q0 if sim else None, start_gripper=g0 if sim else None)
    robot.connect()
    try:
        robot.move_joints(q0, gripper=g0)  # the real robot ramps to the start; the sim is already there
        policy.reset()
        steps = cfg.steps if cfg.steps is not None else len(demo)
        figures = run_closed_loop(robot, policy, steps, demo.reference_poses(), progress=cfg.progress)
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
        "backend": robot_cfg.backend, "dataset": str(dataset_root), "episode": int(episode), "policy": identity,
        "safety_events": {k: v for k, v in robot.safety_log.counts().items() if k != "soft_stop"},
        "interference_backend": robot.gate.interference.backend if robot.gate.interference else None,
    })
    return figures
