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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from umibridge.converters.columns import manipulation_columns
from umibridge.geometry import ARM_ORDER
from umibridge.robots.marvin.kinematics import IKFailure, MarvinKinematics
from umibridge.synth.render import T_BODY_TABLE
from umibridge.synth.scene import SceneStyle
from umibridge.synth.sources import CAMERA_HZ, Take, n_frames
from umibridge.synth.tasks import TASKS, OperatorStyle, SceneObject, TaskPlan, TimeWarp, plan_task, sample_layout
from umibridge.synth.world import IK_ATTEMPTS, ROBOT_MIN_TEMPO, fit_robot_speed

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


class EvaluationSceneError(RuntimeError):
    """No reachable layout was drawn for an evaluation scene."""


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
