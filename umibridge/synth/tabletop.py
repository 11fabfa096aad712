"""The tabletop in closed loop: objects a gripper can grasp, carry and put down, and each task's success.

The synthetic world's demonstrations are scripted (:mod:`umibridge.synth.tasks`): objects ride with a
gripper between the script's grasp and release events. In closed loop nothing is scripted, so
:class:`TabletopObjects` decides from the arms' measured state alone, once per control tick:

* **grasp**: an arm holding nothing closes its gripper past an object's hold width
  (``grip_width + GRIP_MARGIN``: the width the script closes to, plus slack) while its TCP is within
  ``GRASP_REACH_XY`` horizontally and ``GRASP_REACH_Z`` vertically of the object's grasp point (where the
  script puts the TCP: ``grasp_height`` above the object's origin). The closing is a crossing of that width
  from one tick to the next, so a closed gripper pushed into an object does not pick it up;
* **carry**: a held object keeps the pose it had relative to the TCP at the grasp (rigidly);
* **release**: opening past ``grip_width + RELEASE_MARGIN`` lets go; the object then rests where it was let
  go, upright (its yaw kept) on the highest support under its centre: a coaster's top, a tray's or bin's
  floor, or the table.

Simplifications (see docs/policy.md, "Closed-loop evaluation"): no contact dynamics, so an object that is
not held never moves (an arm passes through it; nothing is pushed, tipped or knocked over), a released
object drops straight down, and the gripper's fingers are not stopped by the object (the commanded
width is reached). The stain is wiped where the held cloth's footprint passes within ``WIPE_CONTACT_Z``
of the table. Measured on the scripted demonstrations these rules reproduce: every scripted rollout of
the evaluation layouts succeeds (``tests/test_tabletop.py``).

:data:`SUCCESS` holds one predicate per task, ``(objects) -> (success, reason)``, checked after every tick.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from umibridge.geometry import ARM_ORDER, make_pose, pose_inv, rotvec_to_matrix
from umibridge.synth.render import T_BODY_TABLE, RobotSceneRenderer
from umibridge.synth.scene import SceneStyle
from umibridge.synth.tasks import SceneObject

GRASP_REACH_XY = 0.025  # m: the scripted TCP reaches its grasp point to < 1 mm; a policy gets 2.5 cm
GRASP_REACH_Z = 0.025
GRIP_MARGIN = 0.008  # m: closed to at most grip_width + this holds the object
RELEASE_MARGIN = 0.015  # m: opened beyond grip_width + this lets go (hysteresis against width noise)
WIPE_CONTACT_Z = 0.01  # m: the cloth wipes where its underside is this close to the table
WIPE_GRID = 15  # the stain disc is sampled on a WIPE_GRID x WIPE_GRID grid (177 points inside the disc)
GRASPABLE = frozenset({"cup", "snack", "cloth", "fruit", "shirt_corner"})
SUPPORT_FLOOR_M = 0.008  # a tray's or bin's floor slab (umibridge.synth.render draws it 8 mm thick)

# Success tolerances (docs/policy.md, "Success predicates")
CUP_ON_COASTER_M = 0.03  # cup centre to coaster centre, horizontally (coaster radius 5 cm, cup 3.3 cm)
INSIDE_MARGIN_M = 0.01  # a snack's / a fruit's centre at least this far inside the tray's / bin's walls
WIPED_FRACTION = 0.8  # of the stain's area under the cloth's path
FOLD_CORNER_M = 0.04  # each near shirt corner within this of its far corner


@dataclass
class Body:
    """A graspable thing: an object, or a shirt corner (the shirt itself never moves as a whole)."""

    name: str
    kind: str
    grasp_height: float
    grip_width: float


def _shirt_corners(shirt: SceneObject) -> dict[str, np.ndarray]:
    """The near corners the script pinches (their resting poses) and the far corners they fold onto."""
    c, (sx, sy) = shirt.T[:3, 3], shirt.size
    out = {}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        out[f"shirt_{side}"] = make_pose(np.eye(3), c + [-sx / 2 + 0.02, sign * (sy / 2 - 0.03), 0.0])
        out[f"shirt_{side}_target"] = make_pose(np.eye(3), c + [sx / 2 - 0.02, sign * (sy / 2 - 0.03), 0.0])
    return out


def _upright(T: np.ndarray, z: float) -> np.ndarray:
    """``T`` turned upright about its own position (yaw kept) and set down at height ``z``."""
    yaw = float(np.arctan2(T[1, 0], T[0, 0]))
    return make_pose(rotvec_to_matrix(np.array([0.0, 0.0, yaw])), np.array([T[0, 3], T[1, 3], z]))


def _local_xy(T_frame: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``p``'s (x, y) in the frame ``T_frame`` (table frame in, object frame out)."""
    return (pose_inv(T_frame) @ np.append(np.asarray(p, float)[:3], 1.0))[:2]


class TabletopObjects:
    """Where every object of one rollout is, updated from the arms' state once per tick.

    Args:
        task: the task name (chooses the success predicate).
        objects: the layout (resting poses, table frame), as :func:`~umibridge.synth.tasks.sample_layout` draws it.
    """

    def __init__(self, task: str, objects: list[SceneObject]) -> None:
        if task not in SUCCESS:
            raise KeyError(f"no success predicate for task {task!r}; known: {sorted(SUCCESS)}")
        self.task = task
        self.objects = {o.name: o for o in objects}
        self.poses: dict[str, np.ndarray] = {o.name: o.T.copy() for o in objects}
        self.bodies = {o.name: Body(o.name, o.kind, o.grasp_height, o.grip_width)
                       for o in objects if o.kind in GRASPABLE}
        self.targets: dict[str, np.ndarray] = {}
        for o in objects:
            if o.kind == "shirt":
                for name, T in _shirt_corners(o).items():
                    if name.endswith("_target"):
                        self.targets[name] = T
                    else:
                        self.poses[name] = T
                        self.bodies[name] = Body(name, "shirt_corner", o.grasp_height, o.grip_width)
        self.held: dict[str, str | None] = dict.fromkeys(ARM_ORDER)
        self._grip_rel: dict[str, np.ndarray] = {}
        self._last_width: dict[str, float | None] = dict.fromkeys(ARM_ORDER)
        self.events: list[tuple[int, str, str, str]] = []  # (tick, arm, "grasp" | "release", object)
        self.tick = 0
        stain = next((o for o in objects if o.kind == "stain"), None)
        self._stain_points = np.zeros((0, 2))
        if stain is not None:
            r = stain.size[0]
            g = np.linspace(-r, r, WIPE_GRID)
            xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
            self._stain_points = xy[np.linalg.norm(xy, axis=1) <= r] + stain.T[:2, 3]
        self._wiped = np.zeros(len(self._stain_points), bool)

    # ------------------------------------------------------------------ the model
    def step(self, tcp_table: dict[str, np.ndarray], widths: dict[str, float]) -> None:
        """Advance one tick: grasp, carry, release and wipe from the arms' TCP poses (table frame) and widths."""
        for arm in ARM_ORDER:
            T, w, last = np.asarray(tcp_table[arm], float), float(widths[arm]), self._last_width[arm]
            held = self.held[arm]
            if held is None and last is not None:
                name = self._grasped(T, w, last)
                if name is not None:
                    self.held[arm] = name
                    self._grip_rel[arm] = pose_inv(T) @ self.poses[name]
                    self.events.append((self.tick, arm, "grasp", name))
            elif held is not None:
                self.poses[held] = T @ self._grip_rel[arm]
                if w > self.bodies[held].grip_width + RELEASE_MARGIN:
                    self.poses[held] = _upright(self.poses[held], self._support_height(self.poses[held][:3, 3], held))
                    self.held[arm] = None
                    self.events.append((self.tick, arm, "release", held))
            self._last_width[arm] = w
        self._wipe()
        self.tick += 1

    def _grasped(self, T_tcp: np.ndarray, width: float, last_width: float) -> str | None:
        """The free object this closing gripper now holds (the nearest whose hold width it crossed), if any."""
        held = {n for n in self.held.values() if n is not None}
        best, best_d = None, np.inf
        for name, body in self.bodies.items():
            hold = body.grip_width + GRIP_MARGIN
            if name in held or not (width <= hold < last_width):
                continue
            d = T_tcp[:3, 3] - (self.poses[name][:3, 3] + [0.0, 0.0, body.grasp_height])
            dxy, dz = float(np.linalg.norm(d[:2])), abs(float(d[2]))
            if dxy <= GRASP_REACH_XY and dz <= GRASP_REACH_Z and dxy + dz < best_d:
                best, best_d = name, dxy + dz
        return best

    def _support_height(self, p: np.ndarray, moving: str) -> float:
        """Height of the highest support surface under ``p``: a coaster's top, a tray's or bin's floor, the table."""
        z = 0.0
        for name, o in self.objects.items():
            if name == moving or name in self.bodies:
                continue
            local = _local_xy(self.poses[name], p)
            if o.kind == "coaster" and np.linalg.norm(local) <= o.size[0]:
                z = max(z, o.size[1])
            elif o.kind in ("tray", "bin") and abs(local[0]) <= o.size[0] / 2 and abs(local[1]) <= o.size[1] / 2:
                z = max(z, SUPPORT_FLOOR_M)
        return z

    def _wipe(self) -> None:
        cloth = next((n for n in self.held.values() if n is not None and self.bodies[n].kind == "cloth"), None)
        if cloth is None or not len(self._stain_points):
            return
        T = self.poses[cloth]
        if T[2, 3] > WIPE_CONTACT_Z:
            return
        sx, sy = self.objects[cloth].size[:2]
        local = (pose_inv(T) @ np.c_[self._stain_points, np.zeros(len(self._stain_points)),
                                     np.ones(len(self._stain_points))].T)[:2].T
        self._wiped |= (np.abs(local[:, 0]) <= sx / 2) & (np.abs(local[:, 1]) <= sy / 2)

    # ------------------------------------------------------------------ what the task asks
    @property
    def wiped_fraction(self) -> float:
        """Fraction of the stain's area the cloth has passed over in contact (0 without a stain)."""
        return float(self._wiped.mean()) if len(self._wiped) else 0.0

    def is_free(self, name: str) -> bool:
        """Whether no gripper holds ``name``."""
        return name not in self.held.values()

    def success(self) -> tuple[bool, str]:
        """The task's predicate on the current state: ``(success, reason)``."""
        return SUCCESS[self.task](self)

    def render_poses(self) -> dict[str, np.ndarray]:
        """Object poses for :class:`~umibridge.synth.render.RobotSceneRenderer` (shirt corners included)."""
        return dict(self.poses)


# ---------------------------------------------------------------------- success predicates
def _inside(objs: TabletopObjects, item: str, container: str) -> tuple[bool, str]:
    if not objs.is_free(item):
        return False, f"{item} still held"
    o = objs.objects[container]
    local = _local_xy(objs.poses[container], objs.poses[item][:3, 3])
    half = np.array(o.size[:2]) / 2 - INSIDE_MARGIN_M
    if np.all(np.abs(local) <= half):
        return True, f"{item} in {container}"
    return False, (f"{item} outside {container} (offset {np.round(local, 3).tolist()} m, "
                   f"walls at ±{half.round(3).tolist()})")


def _all(*checks: tuple[bool, str]) -> tuple[bool, str]:
    failed = [why for ok, why in checks if not ok]
    return (not failed, "; ".join(failed) if failed else "; ".join(why for _, why in checks))


def cup_on_coaster(objs: TabletopObjects) -> tuple[bool, str]:
    """Cup placement: the cup rests (not held) with its centre within 3 cm of the coaster's centre."""
    if not objs.is_free("cup"):
        return False, "cup still held"
    d = float(np.linalg.norm(objs.poses["cup"][:2, 3] - objs.poses["coaster"][:2, 3]))
    if d <= CUP_ON_COASTER_M:
        return True, f"cup on coaster ({100 * d:.1f} cm off centre)"
    return False, f"cup {100 * d:.1f} cm from the coaster's centre (> {100 * CUP_ON_COASTER_M:.0f} cm)"


def snacks_in_tray(objs: TabletopObjects) -> tuple[bool, str]:
    """Snack placement: both snacks rest inside the tray's walls (centres 1 cm inside)."""
    return _all(_inside(objs, "snack_left", "tray"), _inside(objs, "snack_right", "tray"))


def stain_wiped(objs: TabletopObjects) -> tuple[bool, str]:
    """Stain wiping: the held cloth has passed over at least 80 % of the stain's area in contact with the table."""
    f = objs.wiped_fraction
    return f >= WIPED_FRACTION, f"{100 * f:.0f} % of the stain wiped (needs {100 * WIPED_FRACTION:.0f} %)"


def produce_sorted(objs: TabletopObjects) -> tuple[bool, str]:
    """Produce sorting: the apple rests in the left bin and the lime in the right bin (centres 1 cm inside)."""
    return _all(_inside(objs, "apple", "bin_left"), _inside(objs, "lime", "bin_right"))


def shirt_folded(objs: TabletopObjects) -> tuple[bool, str]:
    """Shirt folding: both near corners released within 4 cm of their far corners (the shirt folded in half)."""
    checks = []
    for side in ("left", "right"):
        name = f"shirt_{side}"
        if not objs.is_free(name):
            checks.append((False, f"{name} corner still held"))
            continue
        d = float(np.linalg.norm(objs.poses[name][:2, 3] - objs.targets[f"{name}_target"][:2, 3]))
        checks.append((d <= FOLD_CORNER_M, f"{side} corner {100 * d:.1f} cm from its fold target"))
    return _all(*checks)


SUCCESS: dict[str, Callable[[TabletopObjects], tuple[bool, str]]] = {
    "cup_placement": cup_on_coaster,
    "snack_placement": snacks_in_tray,
    "stain_wiping": stain_wiped,
    "produce_sorting": produce_sorted,
    "shirt_folding": shirt_folded,
}
"""Task -> success predicate on the final (or current) state; each documented in docs/policy.md."""


# ---------------------------------------------------------------------- the simulated cameras
class TabletopSim:
    """The sim Marvin's cameras on a live tabletop: :class:`TabletopObjects` drawn where they are.

    Implements the robot's ``SimulatedCameras`` protocol (``render``, ``calibrations``) plus ``advance``,
    which :meth:`MarvinRobot.get_observation <umibridge.robots.marvin.marvin.MarvinRobot.get_observation>`
    calls with the measured arm state at every observation, so the objects follow the arms under any loop
    that observes once per tick (``umibridge evaluate-policy``, ``lerobot-record``).

    Args:
        task: the task name.
        scene: scene label (the look comes from ``seed`` unless ``style`` is given).
        seed: random seed of the scene style and layout (as :class:`RobotSceneRenderer`'s).
        size: square image size of every view (the policy's own input resolution keeps rendering cheap).
        objects: an explicit layout instead of one drawn from ``seed``.
        style: an explicit scene look instead of one drawn from ``seed``.
        views: the cameras to render (``head``, ``left_wrist``, ``right_wrist``; default all three).
    """

    def __init__(self, task: str = "cup_placement", scene: str = "scene00", seed: int = 0, size: int = 224,
                 objects: list[SceneObject] | None = None, style: SceneStyle | None = None,
                 views: tuple[str, ...] | None = None) -> None:
        self.renderer = RobotSceneRenderer(task=task, scene=scene, seed=seed, objects=objects, size=size, style=style)
        self.state = TabletopObjects(task, self.renderer.objects)
        self.views = views
        self._T_table_body = pose_inv(T_BODY_TABLE)

    def advance(self, tcp_body: dict[str, np.ndarray], widths: dict[str, float]) -> None:
        """One tick of the object model at the arms' measured TCP poses (body frame) and gripper widths."""
        self.state.step({a: self._T_table_body @ np.asarray(tcp_body[a], float) for a in ARM_ORDER}, widths)

    def render(self, tcp_body: dict[str, np.ndarray], widths: dict[str, float],
               t: float = 0.0) -> dict[str, np.ndarray]:
        """The camera views with the objects where they are now."""
        return self.renderer.render(tcp_body, widths, t, object_poses=self.state.render_poses(),
                                    wipe=self.state.wiped_fraction, views=self.views)

    def calibrations(self, T_flange_tcp: np.ndarray) -> dict:
        """The renderer's camera calibrations (:meth:`RobotSceneRenderer.calibrations`)."""
        return self.renderer.calibrations(T_flange_tcp)
