"""Activity filter: idle arms excluded, active kept, on real LeRobot datasets written by LeRobot itself."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from umibridge.config import ConfigError
from umibridge.filtering import activity
from umibridge.filtering.activity import ActivityInputError, mean_displacement
from umibridge.filtering.activity_masks import ActivityMasks
from umibridge.filtering.cli import main
from umibridge.filtering.config_filter import FilterConfig
from umibridge.geometry import IDENTITY_ROT6D

FPS = 10
N_FRAMES = 40


def run_stage(datasets: Path, out: Path, **fields) -> dict:
    """The filter stage over the datasets folder ``datasets`` into ``out``; ``fields``: other config fields."""
    return activity.run(FilterConfig(datasets=datasets, out=out, **fields))


def _track(rng, active: bool) -> np.ndarray:
    """A (N, 3) end-effector track: a moving arm sweeps ~10 cm/s, an idle one jitters by ~1 mm."""
    if active:
        t = np.arange(N_FRAMES) / FPS
        return np.stack([0.1 * np.sin(t), 0.1 * np.cos(0.7 * t), 0.05 * t], 1) + 0.001 * rng.normal(size=(N_FRAMES, 3))
    return np.array([0.3, 0.0, 0.2]) + 0.001 * rng.normal(size=(N_FRAMES, 3))


def _pose18(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    rot = np.tile(IDENTITY_ROT6D, (len(left), 1))
    return np.concatenate([left, rot, right, rot], 1).astype(np.float32)


def _make_dataset(root, name, pose_key, idle_plan, rng, extra=None):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {pose_key: {"dtype": "float32", "shape": (18,), "names": None}}
    if extra:
        features["observation.camera_pose"] = {"dtype": "float32", "shape": (9,), "names": None}
    ds = LeRobotDataset.create(repo_id=f"local/{name}", fps=FPS, features=features, root=root / name, use_videos=False)
    records, index = [], []
    for ep, idle in enumerate(idle_plan):
        pose = _pose18(_track(rng, "left" not in idle), _track(rng, "right" not in idle))
        cam = extra(ep) if extra else None
        for t in range(N_FRAMES):
            frame = {pose_key: pose[t], "task": "demo"}
            if cam is not None:
                frame["observation.camera_pose"] = cam[t]
            ds.add_frame(frame)
        ds.save_episode()
        eid = f"{name}:ep{ep}"
        records.append({"episode_index": ep, "episode_id": eid})
        index.append({"source": name, "episode_id": eid, "idle_arms": sorted(idle)})
    ds.finalize()
    meta = root / name / "meta/umibridge"
    meta.mkdir(parents=True, exist_ok=True)
    (meta / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return index


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("activity")
    rng = np.random.default_rng(0)
    index = _make_dataset(
        root / "datasets", "hifi_umi", "observation.ee_pose", [set(), {"left"}, {"right"}, set()], rng
    )

    index += _make_dataset(root / "datasets", "egodex", "observation.hand_pose", [{"right"}, set()], rng)
    gt = root / "ground_truth"
    gt.mkdir()
    (gt / "index.json").write_text(json.dumps(index))
    return root


def test_idle_arms_excluded_active_kept(world):
    root = world
    out = root / "out"
    summary = run_stage(root / "datasets", out, ground_truth=root / "ground_truth")
    assert summary["eval_idle_excluded_fraction"] == 1.0
    assert summary["eval_active_kept_fraction"] == 1.0
    assert summary["n_arm_trajectories"] == 12 and summary["n_excluded"] == 3
    masks = json.loads((out / "masks.json").read_text())
    assert masks["hifi_umi"]["1"] == {"left": 0, "right": 1}
    assert masks["egodex"]["0"] == {"left": 1, "right": 0}
    exclusions = [json.loads(line) for line in (out / "exclusions.jsonl").read_text().splitlines()]
    assert {e["reason"] for e in exclusions} == {"idle_arm"} and len(exclusions) == 3
    table = pd.read_parquet(out / "masks.parquet")
    assert set(table.columns) >= {"dataset", "episode_index", "arm", "active", "mean_displacement_m"}
    assert (out / "plots/activity_hist.png").stat().st_size > 0
    masks = ActivityMasks(out)  # the reader the trainers use
    assert masks("hifi_umi", 1).tolist() == [False, True] and masks("egodex", 0).tolist() == [True, False]


def test_threshold_is_configurable_and_resume_skips(world, tmp_path):
    root = world
    everything = run_stage(root / "datasets", tmp_path, threshold_m=10.0)
    assert everything["n_excluded"] == everything["n_arm_trajectories"]
    stamp = (tmp_path / "masks.parquet").stat().st_mtime_ns
    assert run_stage(root / "datasets", tmp_path, threshold_m=10.0) == everything
    assert (tmp_path / "masks.parquet").stat().st_mtime_ns == stamp


def test_cli_and_include(world, tmp_path, capsys):
    root = world
    assert main(["--datasets", str(root / "datasets"), "--out", str(tmp_path), "--include", "[hifi_umi]"]) == 0
    assert "2/8 arm trajectories excluded" in capsys.readouterr().out
    with pytest.raises(ActivityInputError):
        run_stage(root / "datasets", tmp_path / "x", include=["marvin"])


def test_camera_frame_motion_is_removed_with_camera_pose(tmp_path):
    rng = np.random.default_rng(1)
    cam = np.concatenate(
        [
            np.stack([0.2 * np.arange(N_FRAMES) / FPS, np.zeros(N_FRAMES), np.zeros(N_FRAMES)], 1),
            np.tile(IDENTITY_ROT6D, (N_FRAMES, 1)),
        ],
        1,
    ).astype(np.float32)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.hand_pose": {"dtype": "float32", "shape": (18,), "names": None},
        "observation.camera_pose": {"dtype": "float32", "shape": (9,), "names": None},
    }
    ds = LeRobotDataset.create(
        repo_id="local/egodex", fps=FPS, features=features, root=tmp_path / "d/egodex", use_videos=False
    )
    still = np.array([0.3, 0.0, 0.2]) + 0.001 * rng.normal(size=(N_FRAMES, 3))
    hand_in_camera = still - cam[:, :3]  # a resting hand seen from a walking head
    pose = _pose18(hand_in_camera, hand_in_camera)
    for t in range(N_FRAMES):
        ds.add_frame({"observation.hand_pose": pose[t], "observation.camera_pose": cam[t], "task": "demo"})
    ds.save_episode()
    ds.finalize()
    world_frame = run_stage(tmp_path / "d", tmp_path / "w")
    camera_frame = run_stage(tmp_path / "d", tmp_path / "c", egodex_world_frame=False)
    assert world_frame["n_excluded"] == 2 and camera_frame["n_excluded"] == 0


def test_non_finite_pose_is_an_exclusion_record(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {"observation.ee_pose": {"dtype": "float32", "shape": (18,), "names": None}}
    ds = LeRobotDataset.create(
        repo_id="local/umi", fps=FPS, features=features, root=tmp_path / "d/umi", use_videos=False
    )
    pose = _pose18(_track(np.random.default_rng(2), True), _track(np.random.default_rng(3), True))
    pose[5, 0] = np.nan
    for t in range(N_FRAMES):
        ds.add_frame({"observation.ee_pose": pose[t], "task": "demo"})
    ds.save_episode()
    ds.finalize()
    summary = run_stage(tmp_path / "d", tmp_path / "out")
    assert summary["excluded_by_reason"] == {"non_finite_pose": 1}


def test_bad_config():
    assert mean_displacement(np.array([[0, 0, 0], [0, 0, 1.0], [0, 0, 2.0]]), 1) == pytest.approx(1.0)
    with pytest.raises(ConfigError):
        FilterConfig(delta_s=0)
    with pytest.raises(ConfigError):
        FilterConfig(threshold_m=-1)
