"""Render the synthetic tabletop for any embodiment, and the robot views for the deploy simulator.

:class:`WorldRenderer` draws one take (scene style + objects + an embodiment's arms) at an
episode time; :class:`RobotSceneRenderer` is the entry point for closed-loop simulation: it
takes TCP poses in the Marvin BODY frame and returns the three robot camera images.
"""

from __future__ import annotations

import numpy as np

from umibridge.formats.marvin_teleop import CameraCalibration
from umibridge.geometry import ARM_ORDER, make_pose, pose_inv
from umibridge.robots.marvin.kinematics import SHOULDER_OFFSET_M
from umibridge.synth import embodiment as emb
from umibridge.synth.camera import FisheyeCamera, PinholeCamera, head_camera, look_at, wrist_fisheye
from umibridge.synth.mesh import LAYER_DECAL, LAYER_FLOOR, LAYER_OBJECTS, LAYER_TABLE, Mesh, rasterize
from umibridge.synth.scene import TABLE_X, TABLE_Y, SceneStyle
from umibridge.synth.tasks import SceneObject, TaskPlan, sample_layout

T_BODY_TABLE = make_pose(np.eye(3), np.array([0.42, 0.0, -0.47]))
"""Table frame in the Marvin body frame: 0.42 m ahead of and 0.47 m below the shoulders, where
pymarvin IK reaches the whole scripted workspace with the tool pointing 29 deg down."""
ROBOT_HEAD_EYE_BODY = np.array([-0.02, 0.0, 0.36])
HEAD_TARGET = np.array([0.06, 0.0, 0.0])


def robot_shoulders_table() -> dict[str, np.ndarray]:
    """Marvin shoulder joints (y = +/-0.2145 m in the body frame) in the table frame."""
    T = pose_inv(T_BODY_TABLE)
    return {a: (T @ np.array([0.0, s * SHOULDER_OFFSET_M, 0.0, 1.0]))[:3] for a, s in (("left", 1), ("right", -1))}


def robot_head_pose_table() -> np.ndarray:
    """Robot head camera (OpenCV axes) in the table frame, fixed in the body."""
    eye = (pose_inv(T_BODY_TABLE) @ np.append(ROBOT_HEAD_EYE_BODY, 1.0))[:3]
    return look_at(eye, HEAD_TARGET)


class WorldRenderer:
    """Draw one take: static scene (table, floor, distractor stands) built once, the rest per frame.

    Args:
        style: the scene's table colours and distractors.
        objects: the take's objects (resting poses).
    """

    def __init__(self, style: SceneStyle, objects: list[SceneObject]) -> None:
        self.style = style
        self.objects = {o.name: o for o in objects}
        self._static = self._build_static()

    def _build_static(self) -> Mesh:
        m = Mesh()
        st = self.style
        for fx in np.linspace(-2.0, 2.0, 5)[:-1]:
            for fy in np.linspace(-2.0, 2.0, 5)[:-1]:
                z = -0.75
                m.quad([[fx, fy, z], [fx + 1, fy, z], [fx + 1, fy + 1, z], [fx, fy + 1, z]], st.floor,
                       layer=LAYER_FLOOR)
        nx, ny = 8, 11
        xs, ys = np.linspace(*TABLE_X, nx + 1), np.linspace(*TABLE_Y, ny + 1)
        for i in range(nx):
            for j in range(ny):
                c = st.table_light if (i + j) % 2 == 0 else st.table_dark
                m.quad([[xs[i], ys[j], 0], [xs[i + 1], ys[j], 0], [xs[i + 1], ys[j + 1], 0], [xs[i], ys[j + 1], 0]],
                       c, layer=LAYER_TABLE)
        # Table apron (front edge) so the table reads as a solid slab.
        m.box(make_pose(np.eye(3), np.array([TABLE_X[0] + 0.01, 0.0, -0.03])), (0.02, TABLE_Y[1] * 2, 0.06),
              (0.35, 0.27, 0.2), layer=LAYER_FLOOR)
        fan = st.fan_centre()
        m.segment(np.array([fan[0] + 0.01, fan[1], 0.0]), fan + [0.01, 0, 0], 0.02, (0.3, 0.3, 0.32))
        m.cylinder(make_pose(np.eye(3), np.array([fan[0] + 0.01, fan[1], 0.0])), 0.04, 0.01, (0.3, 0.3, 0.32))
        sc = st.screen_centre()
        m.box(make_pose(np.eye(3), sc + [0.012, 0, 0]), (0.015, 0.17, 0.12), (0.12, 0.12, 0.14))
        m.segment(np.array([sc[0] + 0.02, sc[1], 0.0]), sc + [0.02, 0, -0.05], 0.02, (0.12, 0.12, 0.14))
        return m

    # ------------------------------------------------------------------ per frame
    def mesh(self, t: float, embodiment: str, tcp: dict[str, np.ndarray], widths: dict[str, float],
             object_poses: dict[str, np.ndarray], hand_joints: dict[str, np.ndarray] | None = None,
             wipe: float = 0.0, shoulders: dict[str, np.ndarray] | None = None) -> Mesh:
        """The full mesh at episode time ``t`` (seconds; drives the distractors)."""
        m = self._static.copy()
        st = self.style
        m.sphere(st.ball(np.array(t)), 0.022, (0.95, 0.35, 0.1))
        self._fan(m, float(st.fan_angle(np.array(t))))
        sc = st.screen_centre()
        col = tuple(st.screen_rgb(np.array(t)))
        m.quad([sc + [0, 0.075, 0.05], sc + [0, -0.075, 0.05], sc + [0, -0.075, -0.05], sc + [0, 0.075, -0.05]], col)
        for name, o in self.objects.items():
            self._object(m, o, object_poses.get(name, o.T), object_poses, wipe)
        for arm in ARM_ORDER:
            if embodiment == "hand":
                emb.add_hand(m, hand_joints, arm)
            elif embodiment == "umi":
                emb.add_umi(m, tcp[arm], widths[arm], arm)
            elif embodiment == "robot":
                emb.add_robot(m, tcp[arm], widths[arm], arm, (shoulders or robot_shoulders_table())[arm])
            else:
                raise ValueError(f"unknown embodiment {embodiment!r}; expected one of {emb.EMBODIMENTS}")
        return m

    def _fan(self, m: Mesh, angle: float) -> None:
        c = self.style.fan_centre()
        m.cylinder(make_pose(np.array([[0, 0, 1.0], [0, 1, 0], [-1, 0, 0]]), c + [0.0, 0, 0]), 0.012, 0.01,
                   (0.2, 0.2, 0.2))
        for k in range(3):
            a = angle + 2 * np.pi * k / 3
            d = np.array([0.0, np.cos(a), np.sin(a)])
            n = np.array([0.0, -np.sin(a), np.cos(a)])
            tip = c + 0.075 * d
            m.quad([c + 0.012 * n, tip + 0.022 * n, tip - 0.022 * n, c - 0.012 * n],
                   (0.95, 0.95, 0.3) if k == 0 else (0.3, 0.75, 0.95))

    def _object(self, m: Mesh, o: SceneObject, T: np.ndarray, poses: dict[str, np.ndarray], wipe: float) -> None:
        if o.kind == "cup":
            r, h = o.size
            m.cylinder(T, r, h, o.color, top_color=(0.35, 0.12, 0.1), n=12)
            m.box(T @ make_pose(np.eye(3), np.array([r + 0.012, 0, h * 0.55])), (0.024, 0.012, h * 0.55), o.color)
        elif o.kind == "coaster":
            m.cylinder(T, o.size[0], o.size[1], o.color, n=14)
        elif o.kind in ("tray", "bin"):
            sx, sy, sz = o.size
            m.box(T @ make_pose(np.eye(3), np.array([0, 0, 0.004])), (sx, sy, 0.008), o.color)
            dark = tuple(0.8 * c for c in o.color)
            for dx, dy, size in ((sx / 2, 0, (0.01, sy, sz)), (-sx / 2, 0, (0.01, sy, sz)),
                                 (0, sy / 2, (sx, 0.01, sz)), (0, -sy / 2, (sx, 0.01, sz))):
                m.box(T @ make_pose(np.eye(3), np.array([dx, dy, sz / 2])), size, dark)
        elif o.kind == "snack":
            m.box(T @ make_pose(np.eye(3), np.array([0, 0, o.size[2] / 2])), o.size, o.color)
        elif o.kind == "cloth":
            m.box(T @ make_pose(np.eye(3), np.array([0, 0, o.size[2] / 2])), o.size, o.color)
        elif o.kind == "stain":
            r = o.size[0] * max(0.0, 1.0 - wipe)
            if r > 0.003:
                m.cylinder(T, r, 0.001, o.color, n=12, layer=LAYER_DECAL)
        elif o.kind == "fruit":
            m.sphere(T[:3, 3] + [0, 0, o.size[0]], o.size[0], o.color)
        elif o.kind == "shirt":
            self._shirt(m, o, poses)
        else:
            raise ValueError(f"unknown object kind {o.kind!r}")

    def _shirt(self, m: Mesh, o: SceneObject, poses: dict[str, np.ndarray]) -> None:
        c, (sx, sy) = o.T[:3, 3], o.size
        z = 0.003
        fold_l, fold_r = c + [0, sy / 2, z], c + [0, -sy / 2, z]
        m.quad([fold_l, c + [sx / 2, sy / 2, z], c + [sx / 2, -sy / 2, z], fold_r], o.color, layer=LAYER_DECAL)
        near_l = poses.get("shirt_left", make_pose(np.eye(3), c + [-sx / 2, sy / 2, z]))[:3, 3]
        near_r = poses.get("shirt_right", make_pose(np.eye(3), c + [-sx / 2, -sy / 2, z]))[:3, 3]
        near_l, near_r = np.maximum(near_l, [-9, -9, z + 0.001]), np.maximum(near_r, [-9, -9, z + 0.001])
        lifted = max(near_l[2], near_r[2]) > 0.01
        flap = tuple(0.85 * v for v in o.color) if lifted else o.color
        m.quad([fold_l, near_l, near_r, fold_r], flap, layer=LAYER_OBJECTS if lifted else LAYER_DECAL)
        # A collar stripe on the far edge makes the shirt readable.
        m.quad([c + [sx / 2 - 0.02, 0.04, z + 0.001], c + [sx / 2, 0.04, z + 0.001], c + [sx / 2, -0.04, z + 0.001],
                c + [sx / 2 - 0.02, -0.04, z + 0.001]], (0.9, 0.9, 0.95), layer=LAYER_DECAL)

    # ------------------------------------------------------------------ views
    def render(self, mesh: Mesh, views: dict[str, tuple[PinholeCamera | FisheyeCamera, np.ndarray, int]]):
        """Render ``{name: (camera, T_table_cam, excluded face group)}`` -> ``{name: RGB uint8}``."""
        packed = mesh.arrays()
        return {name: rasterize(mesh, cam, T, self.style.background, exclude, packed)
                for name, (cam, T, exclude) in views.items()}


def object_poses_with_shirt(plan: TaskPlan, u: float, tcp: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Object poses at canonical time ``u``, including the shirt's grasped corners."""
    base = {o.name: o.T for o in plan.objects}
    shirt = next((o for o in plan.objects if o.kind == "shirt"), None)
    if shirt is not None:
        c, (sx, sy) = shirt.T[:3, 3], shirt.size
        base["shirt_left"] = make_pose(np.eye(3), c + [-sx / 2 + 0.02, sy / 2 - 0.03, 0.0])
        base["shirt_right"] = make_pose(np.eye(3), c + [-sx / 2 + 0.02, -sy / 2 + 0.03, 0.0])
    return plan.object_poses(u, tcp, base)


def wipe_progress(plan: TaskPlan, u: float) -> float:
    """Fraction of the stain wiped away at canonical time ``u`` (0 before, 1 after the strokes)."""
    for arm in ARM_ORDER:
        ev = {k: t for t, k, _ in plan.arms[arm].events}
        if "wipe_start" in ev:
            return float(np.clip((u - ev["wipe_start"]) / (ev["wipe_end"] - ev["wipe_start"]), 0.0, 1.0))
    return 0.0


class RobotSceneRenderer:
    """Camera images of the ROBOT embodiment (Marvin + UMI grippers) for closed-loop simulation.

    Build it from a task/scene spec, then call :meth:`render` once per control step::

        r = RobotSceneRenderer(task="cup_placement", scene="scene00", seed=3)
        views = r.render({"left": T_body_tcp_left, "right": T_body_tcp_right},
                         {"left": 0.08, "right": 0.03}, t=1.5)
        views["head"].shape == (224, 224, 3)   # also "left_wrist", "right_wrist"; uint8 RGB

    Frames: TCP poses are 4x4 in the Marvin BODY frame (x forward, y left, z up; the pose that
    ``MarvinKinematics.fk`` returns); widths are gripper openings in metres; ``t`` (seconds)
    drives the distractors. The table sits at :data:`T_BODY_TABLE`. Objects stay at their
    resting poses unless ``object_poses`` (table frame, by object name; see :attr:`objects`)
    moves them, e.g. to carry a grasped object with the TCP. Camera models and mounts are in
    :attr:`cameras` (``(camera, T_mount_cam)``: head in the body frame, wrists in the TCP frame).

    Args:
        task: a task name of :data:`umibridge.synth.tasks.TASKS` (chooses the objects).
        scene: scene label (stored; the look comes from ``seed`` unless ``style`` is given).
        seed: random seed of the scene style and object layout.
        objects: explicit objects instead of a sampled layout.
        size: square image size (224).
        style: an explicit scene style instead of one sampled from ``seed`` (the synth's takes).
    """

    def __init__(self, task: str = "cup_placement", scene: str = "scene00", seed: int = 0,
                 objects: list[SceneObject] | None = None, size: int = 224, style: SceneStyle | None = None) -> None:
        rng = np.random.default_rng(seed)
        self.task, self.scene = task, scene
        self.style = style if style is not None else SceneStyle.sample(scene, rng)
        self.objects = objects if objects is not None else sample_layout(task, rng)
        self._world = WorldRenderer(self.style, self.objects)
        self._head = head_camera(size, size, 90.0)
        self._wrist = wrist_fisheye(size)
        self._T_table_body = pose_inv(T_BODY_TABLE)
        self._T_table_head = robot_head_pose_table()
        self._shoulders = robot_shoulders_table()
        self.cameras = {
            "head": (self._head, T_BODY_TABLE @ self._T_table_head),
            "left_wrist": (self._wrist, emb.T_TCP_CAM),
            "right_wrist": (self._wrist, emb.T_TCP_CAM),
        }

    def render(self, tcp_body: dict[str, np.ndarray], widths: dict[str, float], t: float = 0.0,
               object_poses: dict[str, np.ndarray] | None = None, wipe: float = 0.0,
               views: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """``{"head", "left_wrist", "right_wrist"} -> (H,W,3) uint8 RGB`` at the given arm state.

        ``wipe`` is the fraction of the stain wiped away; ``views`` the cameras to draw (default all three).
        """
        tcp = {a: self._T_table_body @ np.asarray(tcp_body[a], float) for a in ARM_ORDER}
        return self.render_table(tcp, widths, t, object_poses, wipe=wipe, views=views)

    def render_table(self, tcp_table: dict[str, np.ndarray], widths: dict[str, float], t: float = 0.0,
                     object_poses: dict[str, np.ndarray] | None = None, wipe: float = 0.0,
                     views: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """:meth:`render` with TCP poses in the TABLE frame (the synth's takes)."""
        mesh = self._world.mesh(t, "robot", tcp_table, {a: float(widths[a]) for a in ARM_ORDER}, object_poses or {},
                                wipe=wipe, shoulders=self._shoulders)
        cameras = {"head": (self._head, self._T_table_head, -1)}
        for a in ARM_ORDER:
            cameras[f"{a}_wrist"] = (self._wrist, tcp_table[a] @ emb.T_TCP_CAM, emb.WRIST_CAM_GROUP[a])
        unknown = sorted(set(views or ()) - set(cameras))
        if unknown:
            raise ValueError(f"unknown camera views {unknown}; the robot has {sorted(cameras)}")
        return self._world.render(mesh, {k: v for k, v in cameras.items() if views is None or k in views})

    def calibrations(self, T_flange_tcp: np.ndarray) -> dict:
        """:attr:`cameras` as Marvin teleop ``CameraCalibration`` s: head in the body frame, wrists on the FLANGE.

        Args:
            T_flange_tcp: the arm's flange-to-TCP transform (``MarvinKinematics.tool``); the renderer
                mounts the wrist cameras on the TCP, the file format on the flange.
        """
        T_ft = np.asarray(T_flange_tcp, float)
        return {role: CameraCalibration(np.asarray(cam.K, float), np.asarray(cam.dist, float), cam.model,
                                        T_mount if role == "head" else T_ft @ T_mount)
                for role, (cam, T_mount) in self.cameras.items()}
