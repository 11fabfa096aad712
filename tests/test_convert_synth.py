"""All three converters on the synthetic tiny world, checked against its ground-truth sidecar."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_convert_world import KIN_CFG  # noqa: I001

from umibridge.converters import open_dataset
from umibridge.geometry import geodesic_distance_np, interpolate_poses, pose9d_to_pose
from umibridge.io import read_jsonl

# Tolerances per source, with what limits them (measured on seed 0):
# UMI is resampled with the same lerp/slerp as the truth -> float32 storage only (< 1e-3 mm, < 1e-3 deg);
# EgoDex is a pure frame change -> float32 only; Marvin frames carry the cameras' <= 0.4 ms receive
# jitter after the trigger the truth is sampled at, and joints are interpolated between 200 Hz samples:
# measured <= 0.08 mm, <= 0.009 deg, gripper <= 0.85 mm.
TOL = {"hifi_umi": (0.01, 0.01, 0.01), "egodex": (0.01, 0.01, None), "marvin": (0.5, 0.05, 1.5)}  # mm, deg, grip mm


@pytest.fixture(scope="session")
def synth_world(tiny_datasets):
    if not KIN_CFG.is_file():
        pytest.skip("Marvin kinematics config absent")
    return tiny_datasets  # the shared tiny world, converted once (tests/conftest.py)


def _rows(path: Path) -> dict[str, np.ndarray]:
    import pyarrow.parquet as pq

    t = pq.read_table(sorted((path / "data").rglob("*.parquet"))[0])
    return {c: np.asarray(t.column(c).to_pylist()) for c in t.column_names}


def _errors(T_got: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    mm = float(np.abs(T_got[:, :3, 3] - T_true[:, :3, 3]).max() * 1000)
    deg = float(np.rad2deg(geodesic_distance_np(T_got[:, :3, :3], T_true[:, :3, :3]).max()))
    return mm, deg


@pytest.mark.parametrize("name", ["egodex", "hifi_umi", "marvin"])
def test_synth_world_matches_ground_truth(synth_world, name):
    path = synth_world["datasets"] / name
    ds = open_dataset(path)
    truth = {k: v for k, v in synth_world["index"].items() if v["source"] == name}
    recs = read_jsonl(path / "meta/umibridge/episodes.jsonl")
    assert sorted(r["episode_id"] for r in recs) == sorted(truth)
    assert ds.num_episodes == len(truth) and read_jsonl(path / "exclusions.jsonl") == []
    assert ("action" in ds.features) == (name != "egodex")
    cols = _rows(path)
    tol_mm, tol_deg, tol_grip = TOL[name]
    for rec in recs:
        gt = truth[rec["episode_id"]]
        a = np.load(synth_world["raw"] / "ground_truth" / gt["arrays"], allow_pickle=False)
        rows = cols["episode_index"] == rec["episode_index"]
        assert rec["task_name"] == gt["task"]
        assert (rec["operator"], rec["scene"], rec["session"]) == (gt["operator"], gt["scene"], gt["session"])
        t_src = a["t"] - a["t"][0]
        if name == "hifi_umi":  # 59.94 Hz -> 30 fps
            assert rows.sum() == int(np.floor(t_src[-1] * 30 + 1e-6)) + 1
            t_out = np.arange(rows.sum()) / 30.0
            T_true = {arm: interpolate_poses(t_src, a[f"T_{arm}"], t_out) for arm in ("left", "right")}
            g_true = np.stack([np.interp(t_out, t_src, a["gripper"][:, k]) for k in range(2)], -1)
        else:  # native 30 Hz: row i is raw frame i
            assert rows.sum() == gt["n_frames"]
            T_true, g_true = {arm: a[f"T_{arm}"] for arm in ("left", "right")}, a["gripper"]
        for k, arm in enumerate(("left", "right")):
            if name == "egodex":  # hand_pose is camera-frame; the truth is ARKit-world: go back through the camera
                with h5py.File(synth_world["raw"] / "egodex" / rec["source_file"]) as f:
                    cam0 = f["transforms/camera"][0].astype(np.float64)
                cam = pose9d_to_pose(cols["observation.camera_pose"][rows])
                T_got = cam0 @ cam @ pose9d_to_pose(cols["observation.hand_pose"][rows][:, 9 * k: 9 * k + 9])
            else:
                T_got = pose9d_to_pose(cols["observation.ee_pose"][rows][:, 9 * k: 9 * k + 9])
            mm, deg = _errors(T_got, T_true[arm])
            assert mm < tol_mm and deg < tol_deg, (rec["episode_id"], arm, mm, deg)
        if tol_grip is not None:
            grip_mm = np.abs(cols["observation.state"][rows][:, [9, 19]] - g_true).max() * 1000
            assert grip_mm < tol_grip, (rec["episode_id"], grip_mm)
    item = ds[0]
    assert item["observation.images.head"].shape == (3, 96, 96)
    assert isinstance(item["task"], str) and item["task"]


def test_convert_figures_reach_the_report(synth_world):
    fig = synth_world["figures"]
    assert set(fig["sources"]) == {"egodex", "hifi_umi", "marvin"}
    assert fig["episodes"] == len(synth_world["index"]) and fig["rejections"] == 0
    assert json.loads(synth_world["report"].read_text())["convert"]["frames"] == fig["frames"]
