"""Scripted bimanual tasks: object layouts, keyframes, min-jerk trajectories and time warps.

Everything is in the TABLE frame: origin at the centre of the table top, x forward (away from
the operator or robot), y left, z up. The tool centre point (TCP) frame of every embodiment has
z along the approach direction, y along the finger opening and x towards the top of the tool;
the default orientation points the tool 29 deg below horizontal-forward (``R_BASE``), the pose
that the Marvin arms reach over the whole workspace (probed with pymarvin IK, see
``umibridge.synth.marvin``). Left arm objects live at y > 0, right arm objects at y < 0.

Names follow the paper's tasks (cup placement on a coaster, snack placement in a tray, stain
wiping, produce sorting, shirt folding).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from umibridge.geometry import ARM_ORDER, make_pose, rotvec_to_matrix

R_BASE = rotvec_to_matrix(np.array([0.0, -0.5, 0.0])) @ np.diag([1.0, -1.0, -1.0])
HOME = {"left": np.array([-0.05, 0.17, 0.15]), "right": np.array([-0.05, -0.17, 0.15])}
OPEN_WIDTH = 0.08  # m, the UMI soft-finger gripper fully open (HiFi-UMI ~0.085)
REST_WIDTH = 0.05
MIN_TCP_Z = 0.02  # keeps the fingers above the table top
# Wrist yaw (rad): grasps align the fingers with an oriented object, places and the wipe turn the
# wrist. With the earlier +-0.15 rad the scripted grippers barely rotated (0.005-0.013 rad of mean
# rotation per action chunk), which no camera shows, so no model could learn rotation from video.
# Turns are slow against the Stage 1 interval (1 s): a wrist that twisted back and forth with each
# 0.35 s wipe stroke left the same view at t and t + 1 s, so its rotation was unobservable (measured:
# held-out right-wrist rotation error 1.08, the mean action's level, after 1,500 updates).
MAX_GRASP_YAW = 0.6
PLACE_YAW = 0.35
WIPE_YAW = 0.3
ORIENTED = frozenset({"snack", "cloth"})  # box-like objects, grasped across their short side


def tcp_pose(pos: np.ndarray, yaw: float) -> np.ndarray:
    """TCP pose at ``pos`` rotated by ``yaw`` about the table z axis."""
    return make_pose(rotvec_to_matrix(np.array([0.0, 0.0, yaw])) @ R_BASE, np.asarray(pos, float))


@dataclass(frozen=True)
class TaskSpec:
    """A task: folder name, instruction text, ``llm_type`` and whether it is reversible."""

    name: str
    instruction: str
    reverse_instruction: str
    objects: str


TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in [
        TaskSpec("cup_placement", "place the cup on the coaster", "take the cup off the coaster", "cup, coaster"),
        TaskSpec("snack_placement", "put the snacks into the tray", "take the snacks out of the tray", "snack, tray"),
        TaskSpec("stain_wiping", "wipe the stain with the cloth", "spread the stain with the cloth", "cloth, stain"),
        TaskSpec("produce_sorting", "sort the produce into the bins", "take the produce out of the bins",
                 "apple, lime, bins"),
        TaskSpec("shirt_folding", "fold the shirt in half", "unfold the shirt", "shirt"),
    ]
}


@dataclass
class SceneObject:
    """A rigid (or cloth) object: ``kind`` picks its mesh, ``T`` its resting pose on the table."""

    name: str
    kind: str  # cup | coaster | tray | snack | cloth | stain | fruit | bin | shirt
    size: tuple[float, ...]
    color: tuple[float, float, float]
    T: np.ndarray
    grasp_height: float = 0.03
    grip_width: float = 0.04


@dataclass
class Keyframe:
    """A TCP waypoint: time (canonical seconds), position, yaw, gripper width (m)."""

    t: float
    pos: np.ndarray
    yaw: float
    width: float


@dataclass(frozen=True)
class PathWobble:
    """A smooth horizontal deviation from an arm's scripted path that the operator keeps correcting.

    A sum of sinusoids per table axis (x, y), faded to zero within ``fade`` canonical seconds of the
    take's start and end, of every grasp and release, and over a wipe, so the demonstration still
    grasps, places and wipes where the script does. Executed and recorded, it gives the data what a
    scripted demonstration lacks: states off the path and the motion back to it (DART, Laskey et al. 2017).
    """

    amplitude: np.ndarray  # (K, 2) metres
    period: np.ndarray  # (K,) canonical seconds
    phase: np.ndarray  # (K, 2) radians
    quiet: tuple[tuple[float, float], ...]  # canonical intervals held on the script: events, the wipe, both ends
    fade: float = 0.6

    @staticmethod
    def sample(rms_m: float, events: list[tuple[float, str, str]], duration: float,
               rng: np.random.Generator, components: int = 3) -> PathWobble:
        """A wobble of about ``rms_m`` per axis for an arm with ``events`` over a take of ``duration``."""
        period = rng.uniform(1.5, 4.0, components)
        amplitude = rng.uniform(0.5, 1.0, (components, 2))
        amplitude *= rms_m * np.sqrt(2.0 / (amplitude**2).sum(0, keepdims=True))
        marks = [t for t, kind, _ in events if kind in ("grasp", "release")]
        quiet = [(t, t) for t in marks] + [(0.0, 0.0), (duration, duration)]
        starts = [t for t, kind, _ in events if kind == "wipe_start"]
        ends = [t for t, kind, _ in events if kind == "wipe_end"]
        quiet += list(zip(starts, ends, strict=True))
        return PathWobble(amplitude, period, rng.uniform(0, 2 * np.pi, (components, 2)), tuple(quiet))

    def __call__(self, u: np.ndarray) -> np.ndarray:
        """``(N, 3)`` offsets at canonical times ``u`` (z is 0)."""
        u = np.asarray(u, float)
        wave = (self.amplitude[None] * np.sin(2 * np.pi * u[:, None, None] / self.period[None, :, None]
                                              + self.phase[None])).sum(1)
        gap = np.min([np.maximum(0.0, np.maximum(a - u, u - b)) for a, b in self.quiet], axis=0)
        envelope = np.clip(gap / self.fade, 0.0, 1.0)
        envelope = envelope**2 * (3 - 2 * envelope)  # smoothstep: no velocity jump where it starts
        return np.concatenate([wave * envelope[:, None], np.zeros((len(u), 1))], 1)


@dataclass
class ArmPlan:
    """One arm's keyframes and its grasp/release events ``(t, "grasp"|"release", object)``.

    ``wobble`` (robot episodes of a world with ``robot_corrections_m``) deviates the sampled path from the
    keyframes' and back; None: the keyframes' path.
    """

    keys: list[Keyframe]
    events: list[tuple[float, str, str]] = field(default_factory=list)
    wobble: PathWobble | None = None

    def sample(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP poses (N,4,4) and widths (N,) at canonical times ``u``: min-jerk between keyframes."""
        u = np.atleast_1d(np.asarray(u, float))
        kt = np.array([k.t for k in self.keys])
        P = np.stack([k.pos for k in self.keys])
        Y = np.array([k.yaw for k in self.keys])
        W = np.array([k.width for k in self.keys])
        if len(kt) == 1:
            i = np.zeros(len(u), int)
            s = np.zeros(len(u))
            j = i
        else:
            i = np.clip(np.searchsorted(kt, u, side="right") - 1, 0, len(kt) - 2)
            j = i + 1
            tau = np.clip((u - kt[i]) / np.maximum(kt[j] - kt[i], 1e-9), 0.0, 1.0)
            s = tau**3 * (10 - 15 * tau + 6 * tau**2)  # minimum-jerk profile (Flash & Hogan 1985)
        pos = P[i] + s[:, None] * (P[j] - P[i])
        if self.wobble is not None:
            pos = pos + self.wobble(u)
        yaw = Y[i] + s * (Y[j] - Y[i])
        width = W[i] + s * (W[j] - W[i])
        T = np.zeros((len(u), 4, 4))
        T[:, :3, :3] = rotvec_to_matrix(np.stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw], 1)) @ R_BASE
        T[:, :3, 3] = pos
        T[:, 3, 3] = 1.0
        return T, width

@dataclass
class TaskPlan:
    """The script of one take: objects, both arms' plans and the canonical duration."""

    task: TaskSpec
    objects: list[SceneObject]
    arms: dict[str, ArmPlan]
    duration: float
    idle_arms: list[str]

    def _tcp_at(self, arm: str, u: float) -> np.ndarray:
        cache = self.__dict__.setdefault("_tcp_cache", {})
        if (arm, u) not in cache:
            cache[(arm, u)] = self.arms[arm].sample(np.array([u]))[0][0]
        return cache[(arm, u)]

    def sample(self, u: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per-arm (TCP poses, widths) at canonical times ``u``."""
        return {arm: self.arms[arm].sample(u) for arm in ARM_ORDER}

    def object_poses(self, u: float, tcp: dict[str, np.ndarray],
                     base: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """Poses at canonical time ``u`` given the TCP poses at ``u``: grasped things ride along.

        ``base`` holds the resting poses (default: the objects'); grasp targets that are not
        objects (the shirt's corners) must be in it.
        """
        poses = dict(base) if base is not None else {o.name: o.T for o in self.objects}
        for arm in ARM_ORDER:
            plan = self.arms[arm]
            for tg, kind, name in plan.events:
                if kind != "grasp" or name not in poses:
                    continue
                tr = next((t for t, k, n in plan.events if k == "release" and n == name and t > tg), np.inf)
                if u < tg:
                    continue
                T_grasp = self._tcp_at(arm, tg)
                T_rel = np.linalg.inv(T_grasp) @ poses[name]
                T_now = tcp[arm] if u < tr else self._tcp_at(arm, tr)
                poses[name] = T_now @ T_rel
        return poses


@dataclass(frozen=True)
class OperatorStyle:
    """How an operator moves: tempo (segment durations x), approach height, yaw habit."""

    tempo: float = 1.0
    approach: float = 0.09
    yaw_bias: float = 0.0

    @staticmethod
    def sample(rng: np.random.Generator) -> OperatorStyle:
        """A random operator."""
        return OperatorStyle(float(rng.uniform(0.85, 1.15)), float(rng.uniform(0.07, 0.11)),
                             float(rng.uniform(-0.12, 0.12)))


def grasp_yaw(obj: SceneObject, rng: np.random.Generator) -> float:
    """Wrist yaw that grasps ``obj``: across an oriented object's short side, else a free choice.

    A box is the same under a half turn, so its yaw is wrapped to the nearest of the two grasps.
    """
    if obj.kind in ORIENTED:
        yaw = np.arctan2(obj.T[1, 0], obj.T[0, 0])
        yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2
        return float(np.clip(yaw, -MAX_GRASP_YAW, MAX_GRASP_YAW))
    return float(rng.uniform(-PLACE_YAW, PLACE_YAW))


class _ArmScript:
    """Builds one arm's keyframes segment by segment (durations scaled by the operator tempo)."""

    def __init__(self, arm: str, style: OperatorStyle, rng: np.random.Generator, t0: float = 0.0) -> None:
        self.arm, self.style, self.rng = arm, style, rng
        self.keys = [Keyframe(0.0, HOME[arm].copy(), style.yaw_bias, REST_WIDTH)]
        self.events: list[tuple[float, str, str]] = []
        if t0 > 0:
            self.hold(t0)

    @property
    def t(self) -> float:
        return self.keys[-1].t

    def go(self, pos, dur: float, width: float | None = None, yaw: float | None = None) -> None:
        last = self.keys[-1]
        pos = np.asarray(pos, float).copy()
        pos[2] = max(pos[2], MIN_TCP_Z)
        self.keys.append(Keyframe(last.t + dur * self.style.tempo, pos, last.yaw if yaw is None else yaw,
                                  last.width if width is None else width))

    def hold(self, dur: float, width: float | None = None) -> None:
        self.go(self.keys[-1].pos, dur, width)

    def pick(self, obj: SceneObject) -> None:
        above = obj.T[:3, 3] + [0, 0, obj.grasp_height + self.style.approach]
        self.go(above, 0.8, OPEN_WIDTH, self.style.yaw_bias + grasp_yaw(obj, self.rng))
        self.go(obj.T[:3, 3] + [0, 0, obj.grasp_height], 0.45)
        self.hold(0.3, obj.grip_width)
        self.events.append((self.t, "grasp", obj.name))
        self.go(above + [0, 0, 0.02], 0.45)

    def place(self, obj: SceneObject, target_xy, z_base: float = 0.0) -> None:
        tgt = np.array([target_xy[0], target_xy[1], z_base + obj.grasp_height])
        # the wrist turns the object to its place orientation on the way (a placed snack squares up
        # with the tray): the carry is where a human demo rotates the most
        self.go(tgt + [0, 0, self.style.approach + 0.02], 0.75,
                yaw=self.style.yaw_bias + float(self.rng.uniform(-PLACE_YAW, PLACE_YAW)))
        self.go(tgt, 0.45)
        self.hold(0.3, OPEN_WIDTH)
        self.events.append((self.t, "release", obj.name))
        self.go(tgt + [0, 0, self.style.approach], 0.4)

    def home(self) -> None:
        self.go(HOME[self.arm], 0.7, REST_WIDTH, self.style.yaw_bias)

    def plan(self) -> ArmPlan:
        return ArmPlan(self.keys, self.events)


def _uni(rng, lo, hi):
    return float(rng.uniform(lo, hi))


def _flat(x, y, yaw=0.0):
    return make_pose(rotvec_to_matrix(np.array([0.0, 0.0, yaw])), np.array([x, y, 0.0]))


def sample_layout(task: str, rng: np.random.Generator) -> list[SceneObject]:
    """Object poses of one take (shared by its bare-hand and UMI versions)."""
    if task == "cup_placement":
        return [
            SceneObject("cup", "cup", (0.033, 0.09), (0.85, 0.25, 0.2), _flat(_uni(rng, -0.04, 0.05),
                        _uni(rng, -0.25, -0.19), _uni(rng, -1, 1)), 0.055, 0.062),
            SceneObject("coaster", "coaster", (0.05, 0.008), (0.2, 0.35, 0.75), _flat(_uni(rng, -0.03, 0.07),
                        _uni(rng, -0.10, -0.065)), 0.0, 0.0),
        ]
    if task == "snack_placement":
        return [
            SceneObject("tray", "tray", (0.16, 0.15, 0.025), (0.9, 0.9, 0.92), _flat(_uni(rng, 0.0, 0.06), 0.0)),
            SceneObject("snack_left", "snack", (0.05, 0.035, 0.03), (0.95, 0.75, 0.1),
                        _flat(_uni(rng, -0.05, 0.06), _uni(rng, 0.16, 0.25), _uni(rng, -0.5, 0.5)), 0.02, 0.03),
            SceneObject("snack_right", "snack", (0.05, 0.035, 0.03), (0.25, 0.7, 0.3),
                        _flat(_uni(rng, -0.05, 0.06), _uni(rng, -0.25, -0.16), _uni(rng, -0.5, 0.5)), 0.02, 0.03),
        ]
    if task == "stain_wiping":
        return [
            SceneObject("stain", "stain", (0.035,), (0.35, 0.22, 0.1), _flat(_uni(rng, 0.0, 0.07),
                        _uni(rng, -0.15, -0.09))),
            SceneObject("cloth", "cloth", (0.08, 0.07, 0.01), (0.3, 0.6, 0.9), _flat(_uni(rng, -0.05, 0.03),
                        _uni(rng, -0.27, -0.21), _uni(rng, -0.4, 0.4)), 0.012, 0.012),
            SceneObject("plate", "coaster", (0.06, 0.012), (0.95, 0.95, 0.95), _flat(_uni(rng, 0.0, 0.07),
                        _uni(rng, 0.1, 0.2))),
        ]
    if task == "produce_sorting":
        return [
            SceneObject("apple", "fruit", (0.027,), (0.85, 0.12, 0.12), _flat(_uni(rng, 0.0, 0.07),
                        _uni(rng, 0.06, 0.12)), 0.027, 0.045),
            SceneObject("lime", "fruit", (0.024,), (0.45, 0.8, 0.15), _flat(_uni(rng, 0.0, 0.07),
                        _uni(rng, -0.12, -0.06)), 0.024, 0.04),
            SceneObject("bin_left", "bin", (0.11, 0.1, 0.04), (0.55, 0.4, 0.7), _flat(_uni(rng, -0.04, 0.02), 0.22)),
            SceneObject("bin_right", "bin", (0.11, 0.1, 0.04), (0.35, 0.55, 0.6), _flat(_uni(rng, -0.04, 0.02), -0.22)),
        ]
    if task == "shirt_folding":
        x = _uni(rng, 0.0, 0.03)
        return [SceneObject("shirt", "shirt", (0.17, 0.26), (0.2, 0.45, 0.8), _flat(x, _uni(rng, -0.01, 0.01)),
                            0.015, 0.008)]
    raise KeyError(task)


def plan_task(task: str, objects: list[SceneObject], style: OperatorStyle, rng: np.random.Generator,
              idle_arm: str | None = None) -> TaskPlan:
    """Keyframes of both arms for ``task`` on ``objects``; ``idle_arm`` holds still at home throughout."""
    by = {o.name: o for o in objects}
    L, R = _ArmScript("left", style, rng), _ArmScript("right", style, rng)
    if task == "cup_placement":
        R.hold(0.3)
        R.pick(by["cup"])
        c = by["coaster"].T[:3, 3]
        R.place(by["cup"], c[:2], by["coaster"].size[1])
        R.home()
        if idle_arm != "left":  # the left hand steadies the coaster's side, then withdraws
            L.hold(0.8)
            L.go(c + [0.0, 0.16, 0.06], 0.9, REST_WIDTH)
            L.hold(1.2)
            L.home()
    elif task == "snack_placement":
        tray = by["tray"].T[:3, 3]
        L.hold(0.3)
        L.pick(by["snack_left"])
        L.place(by["snack_left"], tray[:2] + [0.0, 0.05], by["tray"].size[2] * 0.3)
        L.home()
        R.hold(1.6)
        R.pick(by["snack_right"])
        R.place(by["snack_right"], tray[:2] + [0.0, -0.05], by["tray"].size[2] * 0.3)
        R.home()
    elif task == "stain_wiping":
        s = by["stain"].T[:3, 3]
        R.hold(0.3)
        R.pick(by["cloth"])
        R.go(s + [0, 0, 0.05], 0.7, yaw=style.yaw_bias + WIPE_YAW)  # the wipe's starting turn, on the way
        R.go(s + [-0.02, 0.03, 0.012], 0.35)
        R.events.append((R.t, "wipe_start", "stain"))
        for k in range(4):  # four zig-zag strokes over the stain, the wrist turning steadily across them
            R.go(s + [0.01 * k - 0.02, -0.03 if k % 2 == 0 else 0.03, 0.012], 0.35,
                 yaw=style.yaw_bias + WIPE_YAW * (1.0 - 2.0 * k / 3.0))
        R.events.append((R.t, "wipe_end", "stain"))
        R.place(by["cloth"], s[:2] + [-0.03, -0.09])
        R.home()
        if idle_arm != "left":  # the left hand holds the plate still
            p = by["plate"].T[:3, 3]
            L.hold(0.5)
            L.go(p + [0, 0, 0.07], 0.9, OPEN_WIDTH)
            L.go(p + [0, 0, 0.03], 0.4)
            L.hold(1.6)
            L.home()
    elif task == "produce_sorting":
        L.hold(0.3)
        L.pick(by["apple"])
        L.place(by["apple"], by["bin_left"].T[:2, 3], by["bin_left"].size[2] * 0.3)
        L.home()
        R.hold(1.1)
        R.pick(by["lime"])
        R.place(by["lime"], by["bin_right"].T[:2, 3], by["bin_right"].size[2] * 0.3)
        R.home()
    elif task == "shirt_folding":
        sh = by["shirt"]
        c, (sx, sy) = sh.T[:3, 3], sh.size
        for script, sign in ((L, 1.0), (R, -1.0)):
            corner = c + [-sx / 2 + 0.02, sign * (sy / 2 - 0.03), 0.0]
            script.hold(0.3)
            # the fingers turn outwards to pinch the corner, then back while folding
            script.go(corner + [0, 0, 0.08], 0.8, OPEN_WIDTH, style.yaw_bias + sign * PLACE_YAW)
            script.go(corner + [0, 0, 0.015], 0.45)
            script.hold(0.3, sh.grip_width)
            script.events.append((script.t, "grasp", f"shirt_{'left' if sign > 0 else 'right'}"))
            script.go(c + [0.0, sign * (sy / 2 - 0.03), 0.09], 0.7)
            script.go(c + [sx / 2 - 0.02, sign * (sy / 2 - 0.03), 0.02], 0.7, yaw=style.yaw_bias)
            script.hold(0.3, OPEN_WIDTH)
            script.events.append((script.t, "release", f"shirt_{'left' if sign > 0 else 'right'}"))
            script.home()
    else:
        raise KeyError(task)
    if idle_arm is not None:
        (L if idle_arm == "left" else R).keys[1:] = []
        (L if idle_arm == "left" else R).events.clear()
    duration = max(L.t, R.t) + 0.3
    for s in (L, R):
        if s.t < duration:
            s.go(s.keys[-1].pos, duration - s.t)
    idle = [a for a, s in (("left", L), ("right", R)) if len(s.keys) <= 2]
    return TaskPlan(TASKS[task], objects, {"left": L.plan(), "right": R.plan()}, duration, idle)


@dataclass(frozen=True)
class TimeWarp:
    """A smooth monotonic map from canonical task time u to episode time t.

    ``t(u) = s * (u + a D / (2 pi m) * sin(2 pi m u / D))``, so ``dt/du = s (1 + a cos(.)) > 0``
    for ``a < 1``: a global slow-down ``s`` with a non-uniform ``m``-cycle speed ripple of
    relative amplitude ``a`` (DTW has to undo both).
    """

    duration: float
    scale: float = 1.0
    ripple: float = 0.0
    cycles: int = 1
    phase: float = 0.0

    def __call__(self, u: np.ndarray) -> np.ndarray:
        """Episode time of canonical times ``u``."""
        u = np.asarray(u, float)
        w = 2 * np.pi * self.cycles / self.duration
        return self.scale * (u + self.ripple / w * (np.sin(w * u + self.phase) - np.sin(self.phase)))

    @property
    def total(self) -> float:
        """Episode duration t(D)."""
        return float(self(np.array(self.duration)))

    def inverse(self, t: np.ndarray) -> np.ndarray:
        """Canonical time of episode times ``t`` (dense table lookup; t is monotonic)."""
        grid = np.linspace(0.0, self.duration, 4001)
        return np.interp(np.asarray(t, float), self(grid), grid)
