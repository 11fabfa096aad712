"""Render scripted takes into the three raw formats (one episode in memory at a time).

Each writer returns the ground-truth record and arrays of what it wrote (see
docs/formats/raw_layouts.md "Ground truth"). Ground-truth poses are in each source's own
episode frame: EgoDex wrists in the session's ARKit world frame, UMI TCPs in the table-tag
frame, Marvin TCPs in the robot body frame - the frames the raw files use.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from umibridge.formats import egodex as egx
from umibridge.formats import marvin_teleop as mt
from umibridge.formats.umi_zarr import UMI_FPS, UmiZarrWriter
from umibridge.geometry import ARM_ORDER, make_pose, matrix_to_rotvec
from umibridge.io import sha256_file
from umibridge.robots.marvin.kinematics import IKFailure
from umibridge.synth import embodiment as emb
from umibridge.synth.camera import PinholeCamera, SensorLook, head_camera, look_at, wrist_fisheye
from umibridge.synth.render import (
    HEAD_TARGET,
    T_BODY_TABLE,
    RobotSceneRenderer,
    WorldRenderer,
    object_poses_with_shirt,
    wipe_progress,
)
from umibridge.synth.scene import SceneStyle
from umibridge.synth.tasks import TaskPlan, TimeWarp

Sampler = Callable[[str, str, int, np.ndarray], None]  # contact-sheet hook: (source, view, frame, image)


@dataclass(frozen=True)
class HeadMotion:
    """An operator's own head ego-motion on top of the common ~1 cm sway (the study world's nuisance).

    ``amp`` (m) sways the eye (the gaze target 1.5x as far) at ``hz`` times the base frequencies;
    glances shift the gaze target sideways by ``glance`` m, a smooth square wave of period
    ``glance_period`` s; ``dz``/``dx`` are the operator's eye height and lean offsets.
    """

    amp: float
    hz: float
    glance: float
    glance_period: float
    glance_phase: float
    dz: float
    dx: float


@dataclass
class Take:
    """One scripted take: its plan (layout + keyframes), scene and labels.

    The optional nuisance fields (None: today's world) are set per recording side by the world's
    planner: ``head`` the operator's head motion, ``looks`` a :class:`SensorLook` per view name, ``colors``
    a repaint of the hand/UMI colours (:func:`~umibridge.synth.embodiment.recolor`) and ``nuisance`` the
    JSON record of them all for the ground truth.
    """

    plan: TaskPlan
    style: SceneStyle
    take: str
    sway_phase: float
    head: HeadMotion | None = None
    looks: dict[str, SensorLook] | None = None
    colors: dict[tuple, tuple] | None = None
    nuisance: dict | None = None


def _head_pose(take: Take, t: float) -> np.ndarray:
    """A person's head camera in the table frame, swaying ~1 cm / ~1 deg while they work (plus ``take.head``)."""
    ph = take.sway_phase
    eye = emb.HEAD_EYE + 0.01 * np.array([np.sin(0.9 * t + ph), np.sin(1.3 * t + 2 * ph), 0.5 * np.sin(0.7 * t)])
    tgt = HEAD_TARGET + 0.015 * np.array([np.sin(0.6 * t + ph), np.sin(0.8 * t + 3 * ph), 0.0])
    h = take.head
    if h is not None:
        f = h.hz
        eye = eye + np.array([h.dx, 0.0, h.dz]) + h.amp * np.array(
            [np.sin(1.1 * f * t + 2 * ph), np.sin(1.7 * f * t + ph), 0.4 * np.sin(0.8 * f * t + 3 * ph)])
        glance = h.glance * np.tanh(3.0 * np.sin(2 * np.pi * t / h.glance_period + h.glance_phase)) / np.tanh(3.0)
        tgt = tgt + 1.5 * h.amp * np.array([np.sin(0.7 * f * t + ph), np.sin(0.9 * f * t + 2 * ph), 0.0]) + \
            np.array([0.0, glance, 0.0])
    return look_at(eye, tgt)


def _look(take: Take, view: str, img: np.ndarray, t: float, i: int) -> np.ndarray:
    """``img`` through the take's camera look of ``view`` (unchanged without one)."""
    if take.looks is None or view not in take.looks:
        return img
    return take.looks[view].apply(img, t, i)


def _nuisance_arrays(take: Take, t: np.ndarray, T_frame_table: np.ndarray, views: list[str]) -> dict:
    """Per-frame nuisance ground truth: the head camera pose, its deviation from the still head, exposure gains."""
    T_head = np.stack([_head_pose(take, float(ti)) for ti in t])
    still = look_at(emb.HEAD_EYE, HEAD_TARGET)
    dev_t = T_head[:, :3, 3] - still[:3, 3]
    dev_r = matrix_to_rotvec(np.einsum("ji,njk->nik", still[:3, :3], T_head[:, :3, :3]))
    looks = take.looks or {}
    gains = [looks[v].gain_at(t) if v in looks else np.ones_like(t) for v in views]
    return {"T_head": (T_frame_table @ T_head).astype(np.float64),
            "head_deviation": np.concatenate([dev_t, dev_r], 1).astype(np.float64),
            "exposure_gain": np.stack(gains, 1).astype(np.float64), "exposure_views": np.array(views)}


def nuisance_record(take: Take) -> dict:
    """The take's nuisance parameters as JSON values (``index.json``'s ``nuisance``)."""
    rec = dict(take.nuisance or {})
    if take.head is not None:
        rec["head"] = asdict(take.head)
    if take.looks is not None:
        rec["views"] = {v: look.record() for v, look in take.looks.items()}
    return rec


def _state(take: Take, u: float, T: dict[str, np.ndarray], w: dict[str, float]):
    return object_poses_with_shirt(take.plan, u, T), wipe_progress(take.plan, u)


def _frames(n: int, fps: float) -> np.ndarray:
    return np.arange(n) / fps


def n_frames(warp: TimeWarp, fps: float) -> int:
    """Frames of an episode of duration ``warp.total`` at ``fps`` (both ends included)."""
    return int(np.floor(warp.total * fps)) + 1


# ----------------------------------------------------------------------------- EgoDex
def write_egodex(hdf5: Path, mp4: Path, take: Take, warp: TimeWarp, *, size: tuple[int, int], attrs: dict[str, str],
                 T_world_table: np.ndarray, with_confidences: bool, rng: np.random.Generator,
                 sample: Sampler | None = None) -> dict:
    """Render a bare-hand take from the head camera into ``<i>.hdf5`` + ``<i>.mp4``."""
    W, H = size
    K = egx.scaled_intrinsic(W, H)
    cam = PinholeCamera(K.astype(np.float64), W, H)
    n = n_frames(warp, egx.EGODEX_FPS)
    t = _frames(n, egx.EGODEX_FPS)
    u = warp.inverse(t)
    arms = take.plan.sample(u)
    world = WorldRenderer(take.style, take.plan.objects)
    names = ["camera", *egx.EGODEX_JOINTS]
    tf = {k: np.empty((n, 4, 4)) for k in names}

    def frames() -> Iterator[np.ndarray]:
        for i in range(n):
            T = {a: arms[a][0][i] for a in ARM_ORDER}
            w = {a: float(arms[a][1][i]) for a in ARM_ORDER}
            joints: dict[str, np.ndarray] = {}
            for a in ARM_ORDER:
                joints.update(emb.hand_skeleton(T[a], w[a], a))
                joints.update(emb.human_arm_joints(joints[f"{a}Hand"][:3, 3], a))
            T_head = _head_pose(take, t[i])
            joints.update(emb.body_joints(T_head[:3, 3]))
            poses, wipe = _state(take, u[i], T, w)
            mesh = world.mesh(t[i], "hand", T, w, poses, hand_joints=joints, wipe=wipe)
            if take.colors:
                emb.recolor(mesh, take.colors)
            img = _look(take, "head", world.render(mesh, {"ego": (cam, T_head, -1)})["ego"], t[i], i)
            # OpenCV camera axes (x right, y down, z forward), as the real files: Apple's reprojection code
            # projects inv(T_camera) @ T_joint with K and no axis flip (a z-backwards camera puts every hand behind it).
            tf["camera"][i] = T_world_table @ T_head
            for k in egx.EGODEX_JOINTS:
                tf[k][i] = T_world_table @ joints[k]
            if sample is not None:
                sample("egodex", "head", i, img)
            yield img

    written = egx.write_egodex_mp4(mp4, frames())
    assert written == n
    conf = None
    if with_confidences:  # ARKit-like: high, dipping when a hand is far or occluded
        base = np.clip(0.93 + 0.05 * np.sin(np.linspace(0, 3, n))[:, None] - rng.uniform(0, 0.25, (1, 68)), 0, 1)
        conf = {k: base[:, j] for j, k in enumerate(egx.EGODEX_JOINTS)}
    egx.write_egodex_hdf5(hdf5, tf, K, attrs, conf)
    tcp_world = {a: tf[f"{a}Hand"] for a in ARM_ORDER}
    gt = _gt(t, tcp_world, arms, take.style, T_world_table, take.plan.idle_arms)
    if take.nuisance is not None:
        gt.update(_nuisance_arrays(take, t, T_world_table, ["head"]))
    return gt


def _gt(t: np.ndarray, T: dict[str, np.ndarray], arms, style: SceneStyle, T_frame_table: np.ndarray,
        idle: list[str], t_style: np.ndarray | None = None) -> dict:
    tr = style.tracks(t if t_style is None else t_style)
    tr = tr @ T_frame_table[:3, :3].T + T_frame_table[:3, 3]
    return {
        "t": t.astype(np.float64),
        "T_left": np.asarray(T["left"], np.float64), "T_right": np.asarray(T["right"], np.float64),
        "gripper": np.stack([arms["left"][1], arms["right"][1]], 1).astype(np.float64),
        "distractors": tr.astype(np.float64),
        "screen_rgb": style.screen_rgb(t if t_style is None else t_style).astype(np.float64),
        "idle_arms": list(idle),
    }


# ----------------------------------------------------------------------------- HiFi-UMI
def write_umi_session(path: Path, takes: list[tuple[Take, TimeWarp]], sample: Sampler | None = None) -> list[dict]:
    """Render UMI takes into one ``dataset.zarr.zip`` (camera0 right wrist, camera1 left wrist, camera2 head)."""
    head, fish = head_camera(224, 224, 90.0), wrist_fisheye(224)
    lengths = [n_frames(w, UMI_FPS) for _, w in takes]
    gts = []
    with UmiZarrWriter(path, sum(lengths), effort=1) as writer:  # effort 1: same size, fastest encode
        for k, ((take, warp), n) in enumerate(zip(takes, lengths, strict=True)):
            t = _frames(n, UMI_FPS)
            u = warp.inverse(t)
            arms = take.plan.sample(u)
            world = WorldRenderer(take.style, take.plan.objects)
            for i in range(n):
                T = {a: arms[a][0][i] for a in ARM_ORDER}
                w = {a: float(arms[a][1][i]) for a in ARM_ORDER}
                poses, wipe = _state(take, u[i], T, w)
                mesh = world.mesh(t[i], "umi", T, w, poses, wipe=wipe)
                if take.colors:
                    emb.recolor(mesh, take.colors)
                v = world.render(mesh, {
                    "right_wrist": (fish, T["right"] @ emb.T_TCP_CAM, emb.WRIST_CAM_GROUP["right"]),
                    "left_wrist": (fish, T["left"] @ emb.T_TCP_CAM, emb.WRIST_CAM_GROUP["left"]),
                    "head": (head, _head_pose(take, t[i]), -1),
                })
                if take.looks is not None:
                    v = {view: _look(take, view, img, t[i], i) for view, img in v.items()}
                writer.write_frame([v["right_wrist"], v["left_wrist"], v["head"]])
                if sample is not None and k == 0:
                    for view, img in v.items():
                        sample("hifi_umi", view, i, img)
            low = {}
            for k, arm in (("robot0", "right"), ("robot1", "left")):  # UMI: robot0 = right
                Tk = arms[arm][0]
                pose6 = np.concatenate([Tk[:, :3, 3], matrix_to_rotvec(Tk[:, :3, :3])], 1)
                low[f"{k}_eef_pos"] = pose6[:, :3]
                low[f"{k}_eef_rot_axis_angle"] = pose6[:, 3:]
                low[f"{k}_gripper_width"] = arms[arm][1][:, None]
                low[f"{k}_demo_start_pose"] = np.broadcast_to(pose6[0], pose6.shape)
                low[f"{k}_demo_end_pose"] = np.broadcast_to(pose6[-1], pose6.shape)
            writer.end_episode(low)
            gt = _gt(t, {a: arms[a][0] for a in ARM_ORDER}, arms, take.style, np.eye(4), take.plan.idle_arms)
            if take.nuisance is not None:
                gt.update(_nuisance_arrays(take, t, np.eye(4), ["right_wrist", "left_wrist", "head"]))
            gts.append(gt)
    return gts


# ----------------------------------------------------------------------------- Marvin
ARM_HZ, GRIPPER_HZ, CMD_HZ, CAMERA_HZ = 150.0, 50.0, 100.0, 30.0
COMMAND_LEAD_S = 0.015  # the measured joints trail the commanded targets by ~15 ms
IK_SEED_DEG = {  # a pymarvin IK solution at the home pose, far from the joint limits (probed)
    "left": np.array([2.0, -79.0, 28.0, -99.0, -147.0, -13.0, 65.0]),
    "right": np.array([0.0, -80.0, -29.0, -99.0, 149.0, -14.0, -64.0]),
}
MAX_JOINT_STEP_DEG = 3.0  # between 150 Hz samples; a bigger jump is an IK branch flip


def _clock(duration: float, hz: float, rng: np.random.Generator, offset: float = 0.0) -> np.ndarray:
    """A jittered host clock (ns since episode start) at ``hz`` covering ``duration`` seconds."""
    n = int(np.floor(duration * hz)) + 1
    t = offset + np.arange(n) / hz + rng.normal(0.0, 0.04 / hz, n)
    t = np.clip(t, 0.0, None)
    ns = np.round(t * 1e9).astype(np.int64)
    ns = np.maximum.accumulate(ns)
    ns[1:] = np.maximum(ns[1:], ns[:-1] + 1)
    return ns[ns <= int(duration * 1e9)]


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence the SDK's C-level "Inverse Kinematics Error" prints while we probe for failures."""
    sys.stdout.flush()
    fd = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        yield
    finally:
        os.dup2(fd, 1)
        os.close(fd)
        os.close(null)


def solve_marvin_joints(kin, arms: dict[str, tuple[np.ndarray, np.ndarray]]) -> dict[str, np.ndarray]:
    """IK (radians) of both arms' sampled TCP paths, each step seeded with the previous solution.

    Args:
        kin: the :class:`~umibridge.robots.marvin.kinematics.MarvinKinematics` to solve with.
        arms: ``take.plan.sample(warp.inverse(t_s))`` at the joint-stream times ``t_s``: per arm,
            the (N, 4, 4) TCP poses in the table frame (and the gripper widths, unused here).

    Raises:
        umibridge.robots.marvin.kinematics.IKFailure: unreachable, out of limits, or a branch flip.
    """
    out = {}
    with _quiet_stdout():
        for arm in ARM_ORDER:
            T_body = T_BODY_TABLE @ arms[arm][0]
            q = kin.ik(arm, T_body[0], np.deg2rad(IK_SEED_DEG[arm]))
            q = kin.ik_trajectory(arm, T_body, q)
            if np.rad2deg(np.abs(np.diff(q, axis=0))).max(initial=0.0) > MAX_JOINT_STEP_DEG:
                raise IKFailure(f"IK branch flip on the {arm} arm")
            out[arm] = q
    return out


def write_marvin(path: Path, take: Take, warp: TimeWarp, kin, labels: dict[str, str], rng: np.random.Generator,
                 sample: Sampler | None = None) -> dict:
    """Render a robot take into a Marvin teleop HDF5 (streams at their own jittered rates).

    Cameras, their calibrations and JPEG frames come from :class:`RobotSceneRenderer`, as in the
    simulated robot and its teleop recorder.
    """
    D = warp.total
    t_arm, t_grip, t_cmd = (_clock(D, ARM_HZ, rng), _clock(D, GRIPPER_HZ, rng, 0.002), _clock(D, CMD_HZ, rng, 0.001))
    arms_a = take.plan.sample(warp.inverse(t_arm / 1e9))  # TCP path at the joint-stream times: IK and ground truth
    q = solve_marvin_joints(kin, arms_a)
    qpos = np.rad2deg(np.concatenate([q["left"], q["right"]], 1))
    t_lead = np.clip(t_cmd / 1e9 + COMMAND_LEAD_S, 0, t_arm[-1] / 1e9)
    qpos_cmd = np.stack([np.interp(t_lead, t_arm / 1e9, qpos[:, j]) for j in range(14)], 1)

    def widths_mm(ts: np.ndarray) -> np.ndarray:
        a = take.plan.sample(warp.inverse(ts))
        return 1000.0 * np.stack([a["left"][1], a["right"][1]], 1)

    size = 224
    renderer = RobotSceneRenderer(task=take.plan.task.name, scene=labels["scene"], objects=take.plan.objects,
                                  size=size, style=take.style)
    # The three cameras share one hardware trigger at 30 Hz; each stream's host timestamps carry
    # their own sub-millisecond receive jitter.
    trigger = _clock(D, CAMERA_HZ, rng, 0.003)
    cam_t = {cam: np.maximum.accumulate(trigger + np.round(rng.uniform(0, 4e5, len(trigger))).astype(np.int64))
             for cam in mt.CAMERAS}
    ts = trigger / 1e9
    u = warp.inverse(ts)
    arms = take.plan.sample(u)
    jpegs: dict[str, list[np.ndarray]] = {cam: [] for cam in mt.CAMERAS}
    for i in range(len(ts)):
        T = {a: arms[a][0][i] for a in ARM_ORDER}
        w = {a: float(arms[a][1][i]) for a in ARM_ORDER}
        poses, wipe = _state(take, u[i], T, w)
        for cam, img in renderer.render_table(T, w, ts[i], poses, wipe=wipe).items():
            if sample is not None:
                sample("marvin", cam, i, img)
            jpegs[cam].append(mt.encode_jpeg(img))
    images = {cam: mt.ImageStream(cam_t[cam], jpegs[cam], size, size) for cam in mt.CAMERAS}
    T_flange_tcp = kin.tool
    cameras = renderer.calibrations(T_flange_tcp)
    ep = mt.MarvinEpisode(
        task=take.plan.task.instruction, task_name=take.plan.task.name, scene=labels["scene"],
        operator=labels["operator"], session=labels["session"], success=True, fps=CAMERA_HZ,
        kinematics_config=Path(kin.config_path).name, kinematics_config_sha256=sha256_file(kin.config_path),
        arms_t=t_arm, qpos=qpos, grippers_t=t_grip, width=widths_mm(t_grip / 1e9), cmd_t=t_cmd,
        qpos_cmd=qpos_cmd, width_cmd=widths_mm(np.clip(t_cmd / 1e9 + COMMAND_LEAD_S, 0, D)), images=images,
        cameras=cameras, T_body_base=np.stack([kin.mounts["left"], kin.mounts["right"]]), T_flange_tcp=T_flange_tcp,
    )
    mt.write_marvin_episode(path, ep)
    gt = _gt(ts, {a: T_BODY_TABLE @ arms[a][0] for a in ARM_ORDER}, arms, take.style, T_BODY_TABLE,
             take.plan.idle_arms)  # at the camera trigger times
    gt["arm_t"] = t_arm / 1e9
    gt["arm_T_left"], gt["arm_T_right"] = (T_BODY_TABLE @ arms_a[a][0] for a in ARM_ORDER)
    return gt


def world_frame(rng: np.random.Generator) -> np.ndarray:
    """A session's ARKit world frame: y up, the table somewhere ahead and below the start pose."""
    yaw = rng.uniform(-np.pi, np.pi)
    R_yaw = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    # table x (forward) -> ARKit -z, table y (left) -> ARKit -x, table z (up) -> ARKit +y
    R_arkit_table = np.array([[0.0, -1, 0], [0, 0, 1], [-1, 0, 0]])
    return make_pose(R_yaw @ R_arkit_table, np.array([rng.uniform(-0.5, 0.5), -0.75, rng.uniform(-1.0, -0.3)]))


