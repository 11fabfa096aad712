"""Shared fixtures of the Marvin adapter tests: config path, a scripted episode, a tiny dataset."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from umibridge.geometry import ARM_ORDER, make_pose, pack_arm, pose_to_pose9d, relative_forward, relative_to_previous
from umibridge.geometry import rotvec_to_matrix as rv
from umibridge.robots.marvin.kinematics import default_kinematics_config

CFG = default_kinematics_config()
FPS = 30


def require_cfg() -> Path:
    if not CFG.is_file():
        pytest.skip(f"Marvin kinematics config not found at {CFG}")
    return CFG


def scripted_episode(kin, home_deg, n: int = 40):
    """A smooth bimanual TCP path from the home pose (5 cm arcs, small wrist roll, gripper close)."""
    home = np.deg2rad(np.asarray(home_deg, dtype=np.float64))
    q0 = {"left": home[:7], "right": home[7:]}
    T0 = {a: kin.fk(a, q0[a]) for a in ARM_ORDER}
    s = 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, n))  # ease in/out: at most ~2 mm per frame
    q, T, g = {}, {}, {}
    for sign, a in ((1, "left"), (-1, "right")):
        path = []
        for k in range(n):
            dp = np.array([0.05 * s[k], -sign * 0.03 * np.sin(np.pi * s[k]), 0.02 * s[k]])
            R = rv(np.array([0.15 * s[k], 0.0, sign * 0.1 * s[k]])) @ T0[a][:3, :3]
            path.append(make_pose(R, T0[a][:3, 3] + dp))
        q[a] = kin.ik_trajectory(a, np.stack(path), q0[a])
        T[a] = kin.fk_batch(a, q[a])  # the recorded trajectory is FK of the joints, as in a real log
        g[a] = 0.08 - 0.04 * s
    return q, T, g


def episode_columns(T, g):
    """The schema's state / ee_pose / action columns of one episode (umibridge/schema.py semantics)."""
    n = len(T["left"])
    state = np.concatenate([pack_arm(relative_to_previous(T[a]), g[a]) for a in ARM_ORDER], -1)
    ee = np.concatenate([pose_to_pose9d(T[a]) for a in ARM_ORDER], -1)
    act = []
    for a in ARM_ORDER:
        rel = np.empty((n, 4, 4))
        rel[:-1] = relative_forward(T[a][1:], T[a][:-1])
        rel[-1] = np.eye(4)
        ga = np.append(g[a][1:], g[a][-1])
        act.append(pack_arm(rel, ga))
    return state.astype(np.float32), ee.astype(np.float32), np.concatenate(act, -1).astype(np.float32)


def write_dataset(root: Path, T, g, resolution=(64, 64)) -> Path:
    """A one-episode LeRobot v3 dataset written by LeRobot itself."""
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from umibridge.schema import CAMERA_ROLES, image_key, manipulation_features

    state, ee, act = episode_columns(T, g)
    ds = LeRobotDataset.create(repo_id="local/marvin_test", fps=FPS, root=root, robot_type="marvin",
                               features=manipulation_features(resolution=resolution),
                               rgb_encoder=RGBEncoderConfig(vcodec="h264"))
    img = np.zeros((*resolution, 3), dtype=np.uint8)
    for t in range(len(state)):
        frame = {image_key(c): img for c in CAMERA_ROLES}
        frame.update({"observation.state": state[t], "observation.ee_pose": ee[t], "action": act[t], "task": "test"})
        ds.add_frame(frame)
    ds.save_episode()
    ds.finalize()
    return root


def tiny_policy_folder(root: Path, n: int = 20) -> dict[str, Path]:
    """A one-episode Marvin dataset (``root/marvin``) and an untrained tiny SmolVLA folder (``root/policy``) fit to it.

    The same recipe as ``test_deploy_policy.deploy_world``: a LeRobot policy folder with the Marvin's 20-D
    state/action and its three cameras, as ``lerobot-rollout --policy.path`` and ``umibridge deploy`` take it.
    """
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors

    from umibridge.policy.adapters import make_policy
    from umibridge.policy.export import save_policy_folder
    from umibridge.policy.tiny_smolvla import build_tiny_vlm, tiny_smolvla_config
    from umibridge.robots.marvin.config_marvin import MarvinRobotConfig
    from umibridge.robots.marvin.kinematics import MarvinKinematics
    from umibridge.schema import CAMERA_ROLES, image_key

    _, T, g = scripted_episode(MarvinKinematics(require_cfg()), MarvinRobotConfig().home_joints_deg, n=n)
    dataset = write_dataset(root / "marvin", T, g)
    torch.manual_seed(0)
    cfg = tiny_smolvla_config(build_tiny_vlm(root / "vlm", corpus=["test"]), tuple(image_key(c) for c in CAMERA_ROLES))
    policy = make_policy("smolvla", cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=LeRobotDatasetMetadata("marvin", root=dataset).stats)
    return {"dataset": dataset, "policy": save_policy_folder(policy, root / "policy", pre, post)}


def record_fed_states(monkeypatch) -> list:
    """Spy on ``LeRobotPolicy.predict_chunk``: the returned list gains the 20-D state of every observation it reads."""
    from umibridge.deploy.policies import LeRobotPolicy
    from umibridge.robots.marvin.marvin import dict_to_vector

    fed: list = []
    predict = LeRobotPolicy.predict_chunk

    def spy(self, observation):
        fed.append(dict_to_vector(observation))
        return predict(self, observation)

    monkeypatch.setattr(LeRobotPolicy, "predict_chunk", spy)
    return fed
