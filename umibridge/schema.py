"""The common feature schema of every converted dataset, declared once.

UMI (HiFi-UMI) and robot (Marvin) datasets share :func:`manipulation_features`; EgoDex
datasets use :func:`egodex_features` (video and hand poses, NO ``action`` column: EgoDex has
no action labels). Left/right order is :data:`umibridge.geometry.ARM_ORDER` (left first).

Semantics (docs/conventions.md):

* ``observation.state`` (20): per arm ``[dp(3), r6d(6), g(1)]`` where ``(dp, r6d)`` is the
  end-effector pose at frame t relative to the pose at t-1 (``inv(T[t-1]) @ T[t]``, identity
  at t = 0) and ``g`` the ABSOLUTE gripper opening at t, metres.
* ``action`` (20): per arm the pose at t+1 relative to the pose at t
  (``inv(T[t]) @ T[t+1]``), plus the absolute gripper opening at t+1; one row = one frame
  step at the dataset fps. The last row of an episode repeats the identity and the last
  gripper opening (the arm holds still). Longer chunks (UMI: relative to the current pose)
  derive from ``observation.ee_pose``.
* ``observation.ee_pose`` (18): per arm ``[xyz(3), r6d(6)]`` absolute end-effector pose in
  the episode frame (UMI: the table-tag frame; Marvin: the robot body frame), metres.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from umibridge.geometry import ARM_ORDER

CAMERA_ROLES: tuple[str, ...] = ("head", "left_wrist", "right_wrist")
"""Camera roles of UMI and robot datasets; EgoDex has only ``head`` (the ego view)."""

IDENTITY_PATH = "meta/umibridge/episodes.jsonl"
"""Per-episode source identity beside every converted dataset (one JSON record per episode_index)."""

IMAGE_KEY = "observation.images.{role}"
STATE_KEY = "observation.state"
EE_POSE_KEY = "observation.ee_pose"
ACTION_KEY = "action"
DEFAULT_RESOLUTION = (224, 224)  # (height, width), the paper's 224x224 views

ARM_FIELDS = ("dx", "dy", "dz", "r00", "r01", "r02", "r10", "r11", "r12", "gripper")
POSE9_FIELDS = ("x", "y", "z", "r00", "r01", "r02", "r10", "r11", "r12")


STATE_CONVENTIONS = ("relative", "absolute")
"""What a policy's ``observation.state`` pose fields hold. ``relative``: the pose relative to the previous frame, as
the dataset column (the paper's convention, both domains). ``absolute``: the TCP pose itself, ``observation.ee_pose``
(the robot body frame for Marvin): proprioception of where the arm is, which the relative form lacks. The gripper
fields are the absolute opening either way. See docs/policy.md, "The state convention"."""


def state_in_convention(state, ee_pose, convention: str):
    """``observation.state`` rows in ``convention`` (:data:`STATE_CONVENTIONS`): a copy, never the input itself.

    Args:
        state: ``(..., 20)`` dataset state rows (numpy array or torch tensor).
        ee_pose: ``(..., 18)`` the same frames' ``observation.ee_pose``.
        convention: ``relative`` returns a copy of ``state``; ``absolute`` puts each arm's ``[xyz, r6d]`` from
            ``ee_pose`` in the arm's 9 pose fields and keeps its gripper.
    """
    if convention not in STATE_CONVENTIONS:
        raise ValueError(f"state convention must be one of {STATE_CONVENTIONS}, got {convention!r}")
    out = state.clone() if hasattr(state, "clone") else state.copy()
    if convention == "absolute":
        for i in range(len(ARM_ORDER)):
            out[..., 10 * i:10 * i + 9] = ee_pose[..., 9 * i:9 * i + 9]
    return out


POLICY_META_FILE = "umibridge.json"
"""Beside LeRobot's files in a policy folder: what our deploy must know that LeRobot's config does not carry
(``state``, :data:`STATE_CONVENTIONS`). LeRobot ignores it; a folder without it is ``relative``."""


class PolicyMetaError(ValueError):
    """A policy folder's :data:`POLICY_META_FILE` is unreadable or names an unknown state convention."""


def policy_state_convention(folder: str | Path) -> str:
    """The ``observation.state`` convention the policy in ``folder`` was trained on (``relative`` without the file).

    Raises:
        PolicyMetaError: the file is unreadable or names an unknown convention.
    """
    path = Path(folder) / POLICY_META_FILE
    if not path.is_file():
        return "relative"
    try:
        state = json.loads(path.read_text(encoding="utf-8")).get("state", "relative")
    except (OSError, UnicodeDecodeError, ValueError, AttributeError) as e:
        raise PolicyMetaError(f"{path}: not a JSON object ({type(e).__name__}: {e})") from None
    if state not in STATE_CONVENTIONS:
        raise PolicyMetaError(f"{path}: state must be one of {STATE_CONVENTIONS}, got {state!r}")
    return state


def image_key(role: str) -> str:
    """LeRobot feature key of a camera role, e.g. ``observation.images.head``."""
    if role not in CAMERA_ROLES:
        raise ValueError(f"unknown camera role {role!r}; expected one of {CAMERA_ROLES}")
    return IMAGE_KEY.format(role=role)


def _names(fields: tuple[str, ...], groups: tuple[str, ...] = ARM_ORDER) -> list[str]:
    return [f"{g}.{f}" for g in groups for f in fields]


def _video(resolution: tuple[int, int]) -> dict[str, Any]:
    h, w = resolution
    return {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}


def manipulation_features(
    resolution: tuple[int, int] = DEFAULT_RESOLUTION, cameras: tuple[str, ...] = CAMERA_ROLES
) -> dict[str, dict[str, Any]]:
    """LeRobot ``features`` dict shared by the UMI and robot datasets."""
    feats = {image_key(c): _video(resolution) for c in cameras}
    feats[STATE_KEY] = {"dtype": "float32", "shape": (20,), "names": _names(ARM_FIELDS)}
    feats[EE_POSE_KEY] = {"dtype": "float32", "shape": (18,), "names": _names(POSE9_FIELDS)}
    feats[ACTION_KEY] = {"dtype": "float32", "shape": (20,), "names": _names(ARM_FIELDS)}
    return feats


HAND_ORDER = ("leftHand", "rightHand")
"""EgoDex wrist joints, in the toolkit's left-first order."""


def egodex_features(
    resolution: tuple[int, int] = DEFAULT_RESOLUTION, fingertips: bool = False
) -> dict[str, dict[str, Any]]:
    """LeRobot ``features`` dict of EgoDex datasets (no ``action``: EgoDex has no labels).

    * ``observation.hand_pose`` (18): per wrist ``[xyz, r6d]`` in the CAMERA frame
      (``inv(T_camera) @ T_wrist``), metres.
    * ``observation.camera_pose`` (9): camera ``[xyz, r6d]`` in the clip's first camera
      frame (``inv(T_camera[0]) @ T_camera[t]``), so head motion is kept but the arbitrary
      ARKit world origin is not.
    * ``observation.hand_confidence`` (2): ARKit wrist confidences, 0..1 (1.0 when the
      file carries no ``confidences`` group; see ``confidence_present`` in the metadata).
    * ``observation.fingertips`` (30, optional): 5 fingertips x xyz per hand, camera frame.
    """
    feats = {image_key("head"): _video(resolution)}
    hands = ("left", "right")
    feats["observation.hand_pose"] = {"dtype": "float32", "shape": (18,), "names": _names(POSE9_FIELDS, hands)}
    feats["observation.camera_pose"] = {"dtype": "float32", "shape": (9,), "names": list(POSE9_FIELDS)}
    feats["observation.hand_confidence"] = {"dtype": "float32", "shape": (2,), "names": ["left", "right"]}
    if fingertips:
        tips = ("thumb", "index", "middle", "ring", "little")
        names = [f"{h}.{t}.{a}" for h in hands for t in tips for a in "xyz"]
        feats["observation.fingertips"] = {"dtype": "float32", "shape": (30,), "names": names}
    return feats
