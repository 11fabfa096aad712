"""The closed-loop tabletop: grasp, carry, release, rest; the success predicates; rollouts that must (not) succeed."""

from __future__ import annotations

import numpy as np
import pytest

from umibridge.geometry import ARM_ORDER, make_pose
from umibridge.synth.tabletop import SUCCESS, SUPPORT_FLOOR_M, TabletopObjects
from umibridge.synth.tasks import HOME, OPEN_WIDTH, TASKS, sample_layout, tcp_pose


def _layout(task: str, seed: int = 0):
    return sample_layout(task, np.random.default_rng(seed))


def _at(objs: TabletopObjects, name: str, dz: float = 0.0) -> np.ndarray:
    """A TCP pose at ``name``'s grasp point."""
    return tcp_pose(objs.poses[name][:3, 3] + [0.0, 0.0, objs.bodies[name].grasp_height + dz], 0.0)


def _idle(objs: TabletopObjects, arm: str) -> dict:
    return {a: tcp_pose(HOME[a], 0.0) for a in ARM_ORDER if a != arm}


def _step(objs, arm, T, width):
    objs.step({arm: T, **_idle(objs, arm)}, {a: (width if a == arm else 0.05) for a in ARM_ORDER})


def test_a_closing_gripper_at_the_grasp_point_carries_the_cup_and_sets_it_down_upright_on_the_coaster():
    objs = TabletopObjects("cup_placement", _layout("cup_placement"))
    cup = objs.bodies["cup"]
    T = _at(objs, "cup")
    _step(objs, "right", T, OPEN_WIDTH)
    _step(objs, "right", T, cup.grip_width)
    assert objs.held["right"] == "cup" and objs.events[-1][1:] == ("right", "grasp", "cup")
    start = objs.poses["cup"].copy()
    lifted = T.copy()
    lifted[:3, 3] += [0.05, 0.02, 0.1]
    _step(objs, "right", lifted, cup.grip_width)
    np.testing.assert_allclose(objs.poses["cup"][:3, 3] - start[:3, 3], [0.05, 0.02, 0.1], atol=1e-9)  # rigid carry
    above = tcp_pose(objs.poses["coaster"][:3, 3] + [0.0, 0.0, 0.12], 0.3)
    _step(objs, "right", above, cup.grip_width)
    _step(objs, "right", above, OPEN_WIDTH)
    assert objs.held["right"] is None and objs.events[-1][2] == "release"
    cup_T = objs.poses["cup"]
    assert cup_T[2, 3] == pytest.approx(objs.objects["coaster"].size[1])  # dropped onto the coaster's top
    np.testing.assert_allclose(cup_T[:3, 2], [0, 0, 1], atol=1e-9)  # upright
    assert objs.success()[0]


def test_nothing_is_grasped_by_a_closed_gripper_pushed_into_it_or_by_one_closing_too_far_away():
    objs = TabletopObjects("cup_placement", _layout("cup_placement"))
    rest = objs.poses["cup"].copy()
    cup = objs.bodies["cup"]
    for _ in range(3):  # already closed: no crossing of the hold width
        _step(objs, "right", _at(objs, "cup"), cup.grip_width - 0.01)
    far = _at(objs, "cup")
    far[:3, 3] += [0.04, 0.0, 0.0]
    _step(objs, "right", far, OPEN_WIDTH)
    _step(objs, "right", far, cup.grip_width)  # closes 4 cm off: misses
    high = _at(objs, "cup", dz=0.05)
    _step(objs, "right", high, OPEN_WIDTH)
    _step(objs, "right", high, cup.grip_width)  # closes 5 cm above: misses
    assert objs.held == dict.fromkeys(ARM_ORDER) and not objs.events
    moved = _at(objs, "cup")
    moved[:3, 3] += [0.0, 0.0, 0.2]
    _step(objs, "right", moved, OPEN_WIDTH)
    np.testing.assert_array_equal(objs.poses["cup"], rest)  # an object nobody holds never moves


def test_released_items_rest_on_the_floor_of_the_tray_and_count_only_inside_its_walls():
    objs = TabletopObjects("snack_placement", _layout("snack_placement"))
    assert not objs.success()[0]
    tray = objs.poses["tray"][:3, 3]
    for arm, name, dy in (("left", "snack_left", 0.05), ("right", "snack_right", -0.05)):
        body = objs.bodies[name]
        _step(objs, arm, _at(objs, name), OPEN_WIDTH)
        _step(objs, arm, _at(objs, name), body.grip_width)
        over = tcp_pose(tray + [0.0, dy, 0.1], 0.0)
        _step(objs, arm, over, body.grip_width)
        _step(objs, arm, over, OPEN_WIDTH)
        assert objs.poses[name][2, 3] == pytest.approx(SUPPORT_FLOOR_M)
    ok, why = objs.success()
    assert ok, why
    # the same release outside the tray is a failure that names the snack
    objs = TabletopObjects("snack_placement", _layout("snack_placement"))
    body = objs.bodies["snack_left"]
    _step(objs, "left", _at(objs, "snack_left"), OPEN_WIDTH)
    _step(objs, "left", _at(objs, "snack_left"), body.grip_width)
    _step(objs, "left", _at(objs, "snack_left"), OPEN_WIDTH)
    ok, why = objs.success()
    assert not ok and "snack_left outside tray" in why and objs.poses["snack_left"][2, 3] == 0.0


def test_the_cloth_wipes_only_in_contact_with_the_table():
    objs = TabletopObjects("stain_wiping", _layout("stain_wiping"))
    cloth, stain = objs.bodies["cloth"], objs.poses["stain"][:3, 3]
    _step(objs, "right", _at(objs, "cloth"), OPEN_WIDTH)
    _step(objs, "right", _at(objs, "cloth"), cloth.grip_width)
    grip = objs._grip_rel["right"]
    hover = make_pose(np.eye(3), stain + [0, 0, 0.05]) @ np.linalg.inv(grip)  # the cloth 5 cm above the stain
    _step(objs, "right", hover, cloth.grip_width)
    assert objs.wiped_fraction == 0.0
    touch = make_pose(np.eye(3), stain) @ np.linalg.inv(grip)
    _step(objs, "right", touch, cloth.grip_width)
    assert objs.wiped_fraction == 1.0 and objs.success()[0]  # the 8 x 7 cm cloth covers the 3.5 cm stain


def test_every_task_has_a_predicate_and_no_untouched_layout_succeeds():
    assert set(SUCCESS) == set(TASKS)
    for task in TASKS:
        for seed in range(5):
            ok, why = TabletopObjects(task, _layout(task, seed)).success()
            assert not ok and why, (task, seed)


# ---- rollouts on the simulated Marvin -------------------------------------------------------------
class HoldStill:
    """Keeps both arms where they are (the identity action, the gripper as it is)."""

    views: tuple[str, ...] = ()
    state = "relative"

    def begin(self, scene) -> None:
        pass

    def needs_observation(self) -> bool:
        return True

    def select_action(self, observation: dict) -> dict:
        from umibridge.geometry import arm_slices, pack_arm
        from umibridge.robots.marvin.marvin import dict_to_vector, vector_to_dict

        state = dict_to_vector(observation)
        return vector_to_dict(np.concatenate([pack_arm(self.motion(), state[arm_slices(a).gripper][0])
                                              for a in ARM_ORDER]))

    def motion(self) -> np.ndarray:
        return np.eye(4)


class RandomSmallMotions(HoldStill):
    """Random relative motions (up to 5 mm per tick) and random gripper widths: a policy that learned nothing."""

    def begin(self, scene) -> None:
        self.rng = np.random.default_rng(scene.index)

    def select_action(self, observation: dict) -> dict:
        from umibridge.geometry import arm_slices
        from umibridge.robots.marvin.marvin import dict_to_vector, vector_to_dict

        action = dict_to_vector(super().select_action(observation))
        for arm in ARM_ORDER:
            action[arm_slices(arm).gripper] = self.rng.uniform(0.0, OPEN_WIDTH)
        return vector_to_dict(action)

    def motion(self) -> np.ndarray:
        return make_pose(np.eye(3), self.rng.uniform(-0.005, 0.005, 3))


@pytest.fixture(scope="module")
def kinematics():
    from umibridge.robots.marvin.config_marvin import MarvinRobotConfig
    from umibridge.robots.marvin.kinematics import MarvinKinematics

    return MarvinKinematics(MarvinRobotConfig().kinematics_config)


def _config(**kw):
    from umibridge.deploy.config_evaluate import EvaluatePolicyConfig

    return EvaluatePolicyConfig(policy="scripted", render_size=32, **kw)


@pytest.mark.parametrize("task", list(TASKS))
def test_the_scripted_demonstration_of_an_evaluation_scene_succeeds_on_the_simulated_marvin(task, kinematics):
    from umibridge.deploy.evaluate import ScriptedPolicy, rollout
    from umibridge.synth.evaluation import evaluation_scene

    scene = evaluation_scene(task, 1, 0, kinematics)
    record, frames = rollout(ScriptedPolicy(), scene, _config(), kinematics, snapshots=False)
    assert record["success"], record
    assert record["first_success_tick"] is not None and record["ticks"] < scene.horizon_ticks
    assert record["events"] and not record["soft_stopped"] and not frames


@pytest.mark.parametrize("policy", [HoldStill, RandomSmallMotions])
@pytest.mark.parametrize("task", ["cup_placement", "stain_wiping"])
def test_holding_still_or_moving_at_random_fails(task, policy, kinematics):
    from umibridge.deploy.evaluate import rollout
    from umibridge.synth.evaluation import evaluation_scene

    scene = evaluation_scene(task, 0, 0, kinematics)
    # Holding still moves no object, so its first 5 s are the whole story (saves ~40 s of the suite);
    # random motions get the task's full horizon, their chance to succeed by accident.
    cfg = _config(max_seconds=5.0 if policy is HoldStill else None)
    record, _ = rollout(policy(), scene, cfg, kinematics, snapshots=False)
    horizon = scene.horizon_ticks if cfg.max_seconds is None else round(cfg.max_seconds * cfg.robot.control_rate_hz)
    assert not record["success"] and record["ticks"] == horizon, record
