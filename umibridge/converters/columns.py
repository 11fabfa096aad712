"""The numeric columns of a manipulation episode (state, end-effector pose, action) from absolute poses."""

from __future__ import annotations

import numpy as np

from umibridge.geometry import ARM_ORDER, pack_arm, pose_to_pose9d, relative_to_previous


def manipulation_columns(T: dict[str, np.ndarray], gripper: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``observation.state``, ``observation.ee_pose`` and ``action`` from absolute poses (schema.py).

    Args:
        T: per arm ("left", "right") ``(N, 4, 4)`` absolute end-effector poses in the episode frame.
        gripper: per arm ``(N,)`` absolute opening, metres.
    """
    state, action, ee = [], [], []
    for arm in ARM_ORDER:
        Ta, g = np.asarray(T[arm], dtype=np.float64), np.asarray(gripper[arm], dtype=np.float64)
        rel = relative_to_previous(Ta)  # rel[t] = inv(T[t-1]) @ T[t]
        state.append(pack_arm(rel, g))
        nxt = np.concatenate([rel[1:], np.eye(4)[None]])  # action t: t -> t+1; the last row holds still (schema.py)
        g_next = np.concatenate([g[1:], g[-1:]])
        action.append(pack_arm(nxt, g_next))
        ee.append(pose_to_pose9d(Ta))
    return {
        "observation.state": np.concatenate(state, -1).astype(np.float32),
        "observation.ee_pose": np.concatenate(ee, -1).astype(np.float32),
        "action": np.concatenate(action, -1).astype(np.float32),
    }
