"""Appearance and kinematics of the three embodiments (table frame, metres).

* ``hand`` - bare human hands (EgoDex): skin palm + 5 fingers whose curl/spread follows the
  grip opening, forearm in a sleeve. :func:`hand_skeleton` also gives the 68 EgoDex joints.
* ``umi`` - the handheld UMI gripper: grey body, two soft fingers whose gap is the gripper
  width, the GoPro on top, a handle held by the operator's hand.
* ``robot`` - the same gripper on a dark Marvin flange with the arm links up to the shoulder.
"""

from __future__ import annotations

import numpy as np

from umibridge.geometry import make_pose, rotvec_to_matrix
from umibridge.synth.mesh import Mesh

EMBODIMENTS = ("hand", "umi", "robot")
SKIN = (0.93, 0.72, 0.58)
SLEEVE = {"left": (0.25, 0.3, 0.45), "right": (0.25, 0.3, 0.45)}
FINGER = (0.95, 0.55, 0.2)  # the soft fin-ray fingers
GRIPPER_BODY = (0.55, 0.56, 0.6)
GOPRO = (0.1, 0.1, 0.11)
ROBOT_LINK = (0.85, 0.86, 0.88)
ROBOT_DARK = (0.16, 0.17, 0.2)
WRIST_CAM_GROUP = {"left": 1, "right": 2}
# Appearance variants of the study world (``Nuisances.appearance``): skin tones of the bare hands,
# sleeves, and the gloves UMI operators wear. Only :func:`recolor` uses them; the defaults above stay.
SKIN_TONES = ((0.93, 0.72, 0.58), (0.80, 0.58, 0.42), (0.62, 0.42, 0.30), (0.45, 0.30, 0.22), (0.96, 0.80, 0.70))
SLEEVES = ((0.25, 0.3, 0.45), (0.55, 0.15, 0.15), (0.2, 0.45, 0.25), (0.85, 0.85, 0.82), (0.12, 0.12, 0.14),
           (0.6, 0.5, 0.3))
GLOVES = ((0.15, 0.25, 0.75), (0.1, 0.1, 0.12), (0.9, 0.9, 0.9), (0.35, 0.65, 0.35))

# Wrist GoPro mount in the TCP frame: above the fingers (TCP +x), behind the fingertips, looking
# along the approach axis tilted 12 deg towards the fingers so both appear at the image bottom.
_R_TCP_CAM = rotvec_to_matrix(np.array([0.0, -0.14, 0.0])) @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
T_TCP_CAM = make_pose(_R_TCP_CAM, np.array([0.05, 0.0, -0.07]))
"""Wrist camera (OpenCV axes) in the TCP frame, identical for the UMI and robot grippers."""
T_TCP_WRIST = make_pose(np.eye(3), np.array([0.0, 0.0, -0.10]))
"""A bare hand's wrist (EgoDex ``leftHand``/``rightHand``) relative to its grasp point."""

# Human body anchor (table frame): the operator stands at the near edge.
SHOULDER = {"left": np.array([-0.48, 0.19, 0.28]), "right": np.array([-0.48, -0.19, 0.28])}
HEAD_EYE = np.array([-0.38, 0.0, 0.44])


def _t(T: np.ndarray, p) -> np.ndarray:
    return T[:3, :3] @ np.asarray(p, float) + T[:3, 3]


def elbow(shoulder: np.ndarray, wrist: np.ndarray, side: str, up: float = -0.10, out: float = 0.07) -> np.ndarray:
    """A plausible elbow between shoulder and wrist, pushed outwards and down (up > 0 for robots)."""
    s = 1.0 if side == "left" else -1.0
    return shoulder + 0.5 * (wrist - shoulder) + np.array([0.0, s * out, up])


# ----------------------------------------------------------------------------- grippers
def add_gripper(mesh: Mesh, T_tcp: np.ndarray, width: float, side: str) -> None:
    """The UMI soft-finger gripper with its GoPro (the GoPro is the wrist camera's own group)."""
    R = T_tcp[:3, :3]
    g = float(np.clip(width, 0.0, 0.09))
    for s in (-1.0, 1.0):
        mesh.box(make_pose(R, _t(T_tcp, [0.0, s * (g / 2 + 0.009), -0.028])), (0.028, 0.018, 0.075), FINGER)
    mesh.box(make_pose(R, _t(T_tcp, [-0.005, 0.0, -0.095])), (0.032, 0.13, 0.045), GRIPPER_BODY)
    mesh.box(make_pose(R, _t(T_tcp, [0.05, 0.0, -0.095])), (0.045, 0.062, 0.05), GOPRO,
             group=WRIST_CAM_GROUP[side])


def add_umi(mesh: Mesh, T_tcp: np.ndarray, width: float, side: str) -> None:
    """The handheld UMI: gripper, handle, the operator's hand on the handle and forearm."""
    add_gripper(mesh, T_tcp, width, side)
    R = T_tcp[:3, :3]
    grip = _t(T_tcp, [-0.065, 0.0, -0.14])
    mesh.box(make_pose(R, _t(T_tcp, [-0.045, 0.0, -0.13])), (0.07, 0.032, 0.035), (0.2, 0.2, 0.22))
    mesh.box(make_pose(R, grip), (0.05, 0.055, 0.06), SKIN)
    wrist = _t(T_tcp, [-0.09, 0.0, -0.19])
    mesh.segment(grip, wrist, 0.045, SKIN)
    mesh.segment(wrist, elbow(SHOULDER[side], wrist, side), 0.06, SLEEVE[side])


def recolor(mesh: Mesh, colors: dict[tuple[float, float, float], tuple[float, float, float]]) -> None:
    """Repaint ``mesh``'s faces of each colour key (e.g. :data:`SKIN`, :data:`SLEEVE`) with its value, in place.

    The hand and UMI meshes are drawn in the module colours; a per-operator look is a repaint of those
    colours, which no scene, object or robot part uses.
    """
    if colors:
        mesh.colors = [colors.get(c, c) for c in mesh.colors]


def add_robot(mesh: Mesh, T_tcp: np.ndarray, width: float, side: str, shoulder: np.ndarray) -> None:
    """The gripper on a Marvin flange, with approximate links back to the shoulder."""
    add_gripper(mesh, T_tcp, width, side)
    R = T_tcp[:3, :3]
    mesh.cylinder(make_pose(R, _t(T_tcp, [0.0, 0.0, -0.175])), 0.036, 0.06, ROBOT_DARK, n=10)
    wrist = _t(T_tcp, [0.0, 0.0, -0.21])
    mesh.segment(_t(T_tcp, [0.0, 0.0, -0.17]), wrist, 0.06, ROBOT_DARK)
    e = elbow(shoulder, wrist, side, up=0.02, out=0.14)
    mesh.segment(wrist, e, 0.065, ROBOT_LINK)
    mesh.sphere(e, 0.045, ROBOT_DARK)
    mesh.segment(e, shoulder, 0.075, ROBOT_LINK)
    mesh.sphere(shoulder, 0.055, ROBOT_DARK)


# ----------------------------------------------------------------------------- hands
_FINGERS = ("Index", "Middle", "Ring", "Little")
_FINGER_Y = (0.026, 0.009, -0.008, -0.024)  # knuckle offsets, thumb side positive
_FINGER_LEN = ((0.045, 0.027, 0.021), (0.049, 0.03, 0.023), (0.046, 0.028, 0.021), (0.037, 0.021, 0.019))
_FINGER_SPREAD = (0.14, 0.04, -0.05, -0.15)


def _rot_y(a: float) -> np.ndarray:
    return rotvec_to_matrix(np.array([0.0, a, 0.0]))


def hand_skeleton(T_tcp: np.ndarray, width: float, side: str) -> dict[str, np.ndarray]:
    """Wrist + 24 finger joint poses (EgoDex names) of a hand grasping at ``T_tcp``.

    The opening ``width`` (m, 0..0.08 like the gripper) sets the finger curl and spread; joint
    rotations are the wrist rotation bent about the hand's y axis (palm towards -x).
    """
    o = float(np.clip(width / 0.08, 0.0, 1.0))
    thumb = -1.0 if side == "right" else 1.0  # thumb on the table-left of a right hand, palm down
    W = T_tcp @ T_TCP_WRIST
    out = {f"{side}Hand": W}
    curl = 0.15 + 0.95 * (1.0 - o)
    for name, y, lens, spread in zip(_FINGERS, _FINGER_Y, _FINGER_LEN, _FINGER_SPREAD, strict=True):
        phi = thumb * spread * (0.3 + 0.7 * o)
        out[f"{side}{name}FingerMetacarpal"] = W @ make_pose(np.eye(3), np.array([0.0, thumb * y * 0.5, 0.012]))
        p = np.array([0.0, thumb * y, 0.085])
        out[f"{side}{name}FingerKnuckle"] = W @ make_pose(np.eye(3), p)
        ang = 0.0
        for part, L in zip(("IntermediateBase", "IntermediateTip", "Tip"), lens, strict=True):
            ang += curl
            d = np.array([-np.sin(ang) * np.cos(phi), np.sin(phi), np.cos(ang) * np.cos(phi)])
            p = p + L * d
            out[f"{side}{name}Finger{part}"] = W @ make_pose(_rot_y(-ang), p)
    # Thumb: from the palm side, opposing the index finger when closed.
    d_open = np.array([-0.25, thumb * 0.8, 0.55])
    d_closed = np.array([-0.55, thumb * 0.25, 0.8])
    d = o * d_open + (1 - o) * d_closed
    d /= np.linalg.norm(d)
    p = np.array([-0.012, thumb * 0.022, 0.025])
    out[f"{side}ThumbKnuckle"] = W @ make_pose(np.eye(3), p)
    for k, (part, L) in enumerate(zip(("IntermediateBase", "IntermediateTip", "Tip"), (0.038, 0.032, 0.026),
                                      strict=True)):
        bend = _rot_y(-0.25 * (1 - o) * (k + 1))
        p = p + L * (bend @ d)
        out[f"{side}Thumb{part}"] = W @ make_pose(bend, p)
    return out


def human_arm_joints(wrist: np.ndarray, side: str) -> dict[str, np.ndarray]:
    """``<side>Shoulder`` (clavicle), ``<side>Arm`` (shoulder), ``<side>Forearm`` (elbow) poses."""
    sh = SHOULDER[side]
    e = elbow(sh, wrist, side)
    s = 1.0 if side == "left" else -1.0

    def frame(p0, p1):
        z = (p1 - p0) / np.linalg.norm(p1 - p0)
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= max(np.linalg.norm(x), 1e-9)
        return make_pose(np.stack([x, np.cross(z, x), z], 1), p0)

    return {
        f"{side}Shoulder": frame(np.array([-0.48, s * 0.05, 0.31]), sh),
        f"{side}Arm": frame(sh, e),
        f"{side}Forearm": frame(e, wrist),
    }


def body_joints(head_eye: np.ndarray) -> dict[str, np.ndarray]:
    """Spine and neck joints below the head (EgoDex ``hip``, ``spine1..7``, ``neck1..4``)."""
    base = np.array([head_eye[0] - 0.06, head_eye[1], -0.35])
    top = head_eye + np.array([-0.05, 0.0, -0.12])
    out = {}
    names = ["hip"] + [f"spine{i}" for i in range(1, 8)] + [f"neck{i}" for i in range(1, 5)]
    for i, n in enumerate(names):
        out[n] = make_pose(np.eye(3), base + (top - base) * i / (len(names) - 1))
    return out


def add_hand(mesh: Mesh, joints: dict[str, np.ndarray], side: str) -> None:
    """Draw a hand from its skeleton: palm box, finger bars, forearm."""
    W = joints[f"{side}Hand"]
    mesh.box(W @ make_pose(np.eye(3), np.array([-0.004, 0.0, 0.05])), (0.026, 0.082, 0.09), SKIN)
    for name in _FINGERS:
        chain = [f"{side}{name}Finger{p}" for p in ("Knuckle", "IntermediateBase", "IntermediateTip", "Tip")]
        for a, b in zip(chain[:-1], chain[1:], strict=True):
            mesh.segment(joints[a][:3, 3], joints[b][:3, 3], 0.017, SKIN, up=W[:3, 0])
    chain = [f"{side}Thumb{p}" for p in ("Knuckle", "IntermediateBase", "IntermediateTip", "Tip")]
    for a, b in zip(chain[:-1], chain[1:], strict=True):
        mesh.segment(joints[a][:3, 3], joints[b][:3, 3], 0.02, SKIN, up=W[:3, 0])
    # The sleeve starts 3 cm up the forearm so the bare wrist shows.
    wrist, e = W[:3, 3], joints[f"{side}Forearm"][:3, 3]
    cuff = wrist + 0.03 * (e - wrist) / np.linalg.norm(e - wrist)
    mesh.segment(wrist, cuff, 0.045, SKIN)
    mesh.segment(cuff, e, 0.058, SLEEVE[side])
