"""LeRobot's own tools on our datasets: its trainer (``lerobot-train``) and its default video backend.

``lerobot-train`` runs as the console script LeRobot installs (its own entry point, config parsing and
checkpointing), with a stock ACT policy shrunk to train two steps on CPU in seconds.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from umibridge.io import read_json

TRAINABLE = ("hifi_umi", "marvin")  # the converted datasets with an `action` column (EgoDex has none)
# A stock ACT, small: no pretrained backbone (nothing downloaded), a 1+1-layer 32-wide transformer.
TINY_ACT = ["--policy.type=act", "--policy.pretrained_backbone_weights=null", "--policy.dim_model=32",
            "--policy.n_heads=2", "--policy.dim_feedforward=64", "--policy.n_encoder_layers=1",
            "--policy.n_decoder_layers=1", "--policy.chunk_size=4", "--policy.n_action_steps=4",
            "--policy.use_vae=false", "--policy.device=cpu", "--policy.push_to_hub=false"]


def console_script(name: str) -> Path:
    path = Path(sys.executable).parent / name
    if not path.is_file():
        pytest.skip(f"LeRobot's {name} is not installed beside {sys.executable}")
    return path


@pytest.mark.parametrize("name", TRAINABLE)
def test_stock_lerobot_train_trains_and_checkpoints_on_a_converted_dataset(converted_world, tmp_path, name):
    root = converted_world["datasets"] / name
    if not (root / "meta/info.json").is_file():
        pytest.skip(f"{name} was not converted (its inputs are absent)")
    features = read_json(root / "meta/info.json")["features"]
    assert "action" in features
    out = tmp_path / "train"
    cmd = [str(console_script("lerobot-train")), *TINY_ACT, f"--dataset.repo_id=local/{name}",
           f"--dataset.root={root}", "--dataset.video_backend=pyav", "--steps=2", "--batch_size=2",
           "--num_workers=0", "--save_freq=2", "--log_freq=1", "--trackio.enable=false", f"--output_dir={out}"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    run = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    model = out / "checkpoints/000002/pretrained_model"
    assert (model / "model.safetensors").stat().st_size > 0
    inputs = read_json(model / "config.json")["input_features"]
    assert {k for k, v in features.items() if v["dtype"] == "video"} <= set(inputs)


def torchcodec_unavailable() -> str | None:
    """Why torchcodec cannot decode here (None when it can): it loads FFmpeg's shared libraries at import."""
    try:
        from torchcodec.decoders import VideoDecoder  # noqa: F401
    except Exception as e:  # noqa: BLE001 - ImportError, or RuntimeError/OSError for missing FFmpeg libraries
        first = str(e).strip().splitlines()[0][:160] if str(e).strip() else ""
        return f"torchcodec cannot load FFmpeg's shared libraries (apt-get install ffmpeg): {type(e).__name__} {first}"
    return None


def test_torchcodec_backend_decodes_our_videos_frame_exactly_like_pyav(converted_world):
    reason = torchcodec_unavailable()
    if reason:
        pytest.skip(reason)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    for name in ("hifi_umi", "egodex"):
        root = converted_world["datasets"] / name
        by = {b: LeRobotDataset(f"local/{name}", root=root, video_backend=b) for b in ("pyav", "torchcodec")}
        ds = by["pyav"]
        keys = ds.meta.video_keys
        ends = [int(e["dataset_to_index"]) for e in ds.meta.episodes]
        # first, second and last frames of every episode (the episodes share one mp4 per camera)
        picks = sorted({i for e0, e1 in zip([0, *ends[:-1]], ends, strict=True) for i in (e0, e0 + 1, e1 - 1)})
        for i in picks:
            a, b = by["pyav"][i], by["torchcodec"][i]
            assert float(a["timestamp"]) == float(b["timestamp"])
            for k in keys:
                x, y = a[k].numpy(), b[k].numpy()
                # the same frame: closer to PyAV's frame i than PyAV's neighbouring frames are to it
                diff = np.abs(x - y).mean()
                neighbours = [np.abs(x - ds[j][k].numpy()).mean() for j in (i - 1, i + 1)
                              if 0 <= j < len(ds) and int(ds[j]["episode_index"]) == int(a["episode_index"])]
                assert diff < 1e-6 or all(diff < 0.5 * n for n in neighbours), (name, i, k, diff, neighbours)
