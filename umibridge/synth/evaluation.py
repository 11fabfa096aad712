"""Evaluation scenes of the synthetic world: held-out layouts, each with its scripted demonstration.

An evaluation scene is what a closed-loop rollout starts from: a task, a scene look and an object
layout drawn from the evaluation's own random stream (the world draws its takes from streams 1-4,
:func:`umibridge.synth.world.plan_world`; no training episode shares a draw with an evaluation
scene), redrawn until the task's scripted path is reachable by the Marvin's IK, as the world's robot
episodes are. Its **scripted demonstration** is the world's own script for that layout, timed as the
robot episodes are (the robot tempo, slowed to the robot's speed limits) and turned into the 30 Hz
relative actions the Marvin converter writes (:func:`~umibridge.converters.columns.manipulation_columns`):
replayed on the simulated Marvin it must succeed, which checks the execution path, the object model and
the success predicates together (``umibridge evaluate-policy --policy scripted``).

A **recorded scene** (:func:`recorded_scene`) is instead one of a world's own Marvin episodes, redrawn from the
world's plan: the layout, look and script the episode was recorded with. Rolled out, it asks whether a policy
reproduces a demonstration it was trained on (or held out from), apart from whether it generalises to new layouts.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from umibridge.converters.columns import manipulation_columns
from umibridge.geometry import ARM_ORDER
from umibridge.io import read_json
from umibridge.robots.marvin.kinematics import IKFailure, MarvinKinematics
from umibridge.synth.config_synth import PRESETS
from umibridge.synth.ground_truth import GroundTruthError, read_ground_truth
from umibridge.synth.render import T_BODY_TABLE
from umibridge.synth.scene import SceneStyle
from umibridge.synth.sources import CAMERA_HZ, Take, n_frames
from umibridge.synth.tasks import TASKS, OperatorStyle, SceneObject, TaskPlan, TimeWarp, plan_task, sample_layout
from umibridge.synth.world import (
    IK_ATTEMPTS,
    MANIFEST,
    ROBOT_MIN_TEMPO,
    fit_robot_speed,
    plan_world,
    robot_episode_take,
)

EVAL_STREAM = 7
"""The evaluation's random stream (the world's takes use streams 1-4)."""
TASK_IDS = {name: i for i, name in enumerate(TASKS)}
ROBOT_WARP = 1.15  # the middle of the world's robot slow-down draw, uniform(1.0, 1.3)
HORIZON_S: dict[str, float] = {
    "cup_placement": 30.0,
    "snack_placement": 33.0,
    "stain_wiping": 44.0,
    "produce_sorting": 35.0,
    "shirt_folding": 21.0,
}
"""Seconds a rollout may take per task: 1.25x the longest scripted demonstration of 40 evaluation scenes
(seed 0; longest 23.4 / 25.7 / 34.9 / 27.7 / 16.8 s, mean 16.4 / 19.4 / 25.2 / 21.6 / 15.6 s), rounded up."""


RECORDED_MATCH_M = 1e-4
"""A redrawn recorded scene's script must follow the episode's ground-truth TCP path to within this (0.1 mm)."""


class EvaluationSceneError(RuntimeError):
    """No reachable layout was drawn for an evaluation scene, or a recorded scene cannot be redrawn."""


@dataclass
class EvaluationScene:
    """One held-out starting point of a rollout.

    Attributes:
        task: the task name.
        index: the scene's index within its task.
        seed: the evaluation seed it was drawn with.
        style: the scene's look.
        objects: the layout (resting poses, table frame).
        plan: the task's script on that layout.
        warp: canonical -> episode time of the scripted demonstration (robot tempo, speed-limited).
    """

    task: str
    index: int
    seed: int
    style: SceneStyle
    objects: list[SceneObject]
    plan: TaskPlan
    warp: TimeWarp

    @property
    def instruction(self) -> str:
        """What the policy is asked to do."""
        return TASKS[self.task].instruction

    @property
    def horizon_ticks(self) -> int:
        """Control ticks (30 Hz) the rollout may take."""
        return int(round(HORIZON_S[self.task] * CAMERA_HZ))

    def start(self) -> tuple[dict[str, np.ndarray], dict[str, float]]:
        """Where the demonstration starts: arm -> TCP pose (body frame) and arm -> gripper opening (m).

        A rollout starts the arms here. A recorded episode starts at its operator's wrist yaw habit
        (``OperatorStyle.yaw_bias``, up to 6.9 degrees from the home pose): started at home instead, every
        relative action the policy learned is turned by that yaw and the wrist views look elsewhere.
        """
        arms = self.plan.sample(self.warp.inverse(np.zeros(1)))
        return ({a: T_BODY_TABLE @ arms[a][0][0] for a in ARM_ORDER},
                {a: float(arms[a][1][0]) for a in ARM_ORDER})

    def scripted_columns(self) -> dict[str, np.ndarray]:
        """The scripted demonstration as the converter's columns: ``action`` (N, 20), ``observation.ee_pose``..."""
        t = np.arange(n_frames(self.warp, CAMERA_HZ)) / CAMERA_HZ
        arms = self.plan.sample(self.warp.inverse(t))
        return manipulation_columns({a: T_BODY_TABLE @ arms[a][0] for a in ARM_ORDER},
                                    {a: arms[a][1] for a in ARM_ORDER})


def evaluation_scene(task: str, index: int, seed: int, kinematics: MarvinKinematics) -> EvaluationScene:
    """Draw evaluation scene ``index`` of ``task`` (deterministic in ``(task, index, seed)``).

    Raises:
        KeyError: an unknown task.
        EvaluationSceneError: no reachable layout in :data:`~umibridge.synth.world.IK_ATTEMPTS` draws.
    """
    if task not in TASKS:
        raise KeyError(f"unknown task {task!r}; known: {sorted(TASKS)}")
    rng = np.random.default_rng([seed, EVAL_STREAM, TASK_IDS[task], index])
    style = SceneStyle.sample(f"eval{index:03d}", rng)
    errors = []
    for _ in range(IK_ATTEMPTS):
        objects = sample_layout(task, rng)
        plan = plan_task(task, objects, OperatorStyle(tempo=ROBOT_MIN_TEMPO), rng)
        try:
            warp = fit_robot_speed(kinematics, Take(plan, style, "eval", 0.0), TimeWarp(plan.duration, ROBOT_WARP))
        except IKFailure as e:
            errors.append(str(e))
            continue
        return EvaluationScene(task, index, seed, style, objects, plan, warp)
    raise EvaluationSceneError(f"no reachable layout for evaluation scene {index} of {task} (seed {seed}) in "
                               f"{IK_ATTEMPTS} draws: {errors[-2:]}")


def world_marvin_episodes(world: str | Path) -> dict[int, str]:
    """The Marvin episodes of the synthetic world whose raw folder is ``world``: episode number -> task.

    Raises:
        EvaluationSceneError: ``world`` has no synthetic world's ground truth.
    """
    world = Path(world)
    try:
        truth = read_ground_truth(world)
    except GroundTruthError as e:
        raise EvaluationSceneError(f"--world {world}: {e} (give the raw folder umibridge synth wrote)") from None
    return {int(row["episode_id"].rsplit("_", 1)[1]): row["task"] for row in truth.episodes
            if row["source"] == "marvin"}


def recorded_scene(world: str | Path, episode: int, kinematics: MarvinKinematics) -> EvaluationScene:
    """Marvin episode ``episode`` of the synthetic world at ``world`` (its raw folder) as an evaluation scene.

    The episode is redrawn from the world's plan (its preset and seed, :func:`~umibridge.synth.world.plan_world`),
    and the redrawn script is checked against the episode's ground-truth TCP path (to
    :data:`RECORDED_MATCH_M`): a world drawn by other code is refused rather than replayed wrongly.

    Args:
        world: the raw folder ``umibridge synth`` wrote (``synth_manifest.json``, ``ground_truth/``).
        episode: the episode number (``episode_<N>.hdf5``; a converted dataset's
            ``meta/umibridge/episodes.jsonl`` maps its ``episode_index`` to it).
        kinematics: the Marvin's kinematics (the script's IK check).

    Raises:
        EvaluationSceneError: not a synthetic world, no such episode, or the redrawn script differs.
    """
    world = Path(world)
    try:
        identity = read_json(world / MANIFEST)["identity"]
        preset = PRESETS[identity["preset"]]
    except (OSError, ValueError, KeyError) as e:
        raise EvaluationSceneError(f"--world {world}: no readable {MANIFEST} of a known preset "
                                   f"({type(e).__name__}: {e})") from None
    now = json.loads(json.dumps(dataclasses.asdict(preset)))
    # a field added since the world was drawn is not compared (its default keeps the old behaviour); the
    # ground-truth check below catches any path it would change
    changed = sorted(k for k, v in (identity.get("preset_values") or {}).items() if k in now and now[k] != v)
    if changed:
        raise EvaluationSceneError(f"--world {world}: drawn with other values of the {identity['preset']!r} preset "
                                   f"than this code's ({', '.join(changed)}); its episodes cannot be redrawn")
    truth = read_ground_truth(world)
    rows = {int(r["episode_id"].rsplit("_", 1)[1]): r for r in truth.episodes if r["source"] == "marvin"}
    if episode not in rows:
        raise EvaluationSceneError(f"--world {world} has no Marvin episode {episode}; it has {sorted(rows)}")
    m = plan_world(preset, int(identity["seed"]))["marvin"][episode]
    try:
        take, warp, _ = robot_episode_take(m, preset, kinematics)
    except RuntimeError as e:
        raise EvaluationSceneError(str(e)) from None
    gt = truth.arrays(rows[episode])
    arms = take.plan.sample(warp.inverse(gt["t"]))
    off = max(float(np.abs((T_BODY_TABLE @ arms[a][0])[:, :3, 3] - gt[f"T_{a}"][:, :3, 3]).max()) for a in ARM_ORDER)
    if off > RECORDED_MATCH_M:
        raise EvaluationSceneError(f"--world {world}: Marvin episode {episode} redrawn by this code leaves its "
                                   f"recorded TCP path by {1000 * off:.1f} mm: the world was drawn by other code, "
                                   "or its writer drew this episode's layout again after its own IK failed")
    return EvaluationScene(m["task"], episode, int(identity["seed"]), m["style"], take.plan.objects, take.plan, warp)
