"""``umibridge validate`` catches damaged datasets by name."""

from __future__ import annotations

import json
import shutil

import pytest
from test_convert_world import write_umi_session  # noqa: I001

from umibridge import converters
from umibridge.converters import make_config
from umibridge.converters.config_validate import ValidateConfig
from umibridge.converters.validate import main, run, validate_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("validate")
    write_umi_session(root / "raw/wipe/s001", (24, 30))
    out = root / "ds"
    converters.run(make_config("hifi_umi", root / "raw", out, resolution="64x64", vcodec="h264"))
    return out


def codes(path):
    return {f.code for f in validate_dataset(path)}


def test_clean_dataset_passes(dataset, capsys):
    assert main([str(dataset)]) == 0
    assert "OK" in capsys.readouterr().out


def test_totals_mismatch(dataset, tmp_path, capsys):
    d = shutil.copytree(dataset, tmp_path / "d")
    info = json.loads((d / "meta/info.json").read_text())
    info["total_episodes"] = 3
    (d / "meta/info.json").write_text(json.dumps(info))
    assert "episode_count_mismatch" in codes(d)
    figures = run(ValidateConfig(dataset=d, decode=False))
    assert figures["valid"] is False and figures["dataset"] == str(d)
    assert "episode_count_mismatch" in {x["code"] for x in figures["findings"]}
    capsys.readouterr()
    assert main([str(d), "--json", "true"]) == 1
    assert json.loads(capsys.readouterr().out) == run(ValidateConfig(dataset=d))["findings"]


def test_missing_rows_and_truncated_video(dataset, tmp_path):
    import pyarrow.parquet as pq

    d = shutil.copytree(dataset, tmp_path / "d")
    p = next((d / "data").rglob("*.parquet"))
    t = pq.read_table(p)
    pq.write_table(t.slice(0, t.num_rows - 2), p)
    mp4 = next((d / "videos/observation.images.head").rglob("*.mp4"))
    mp4.write_bytes(mp4.read_bytes()[:-2000])
    found = codes(d)
    assert "frame_count_mismatch" in found
    assert found & {"video_frame_count_mismatch", "video_undecodable"}


def test_not_a_dataset(tmp_path):
    assert codes(tmp_path) == {"missing_info"}


def test_a_dataset_written_by_lerobot_itself(tmp_path):
    """Any LeRobot v3 dataset, not only ours: LeRobot's own writer, several episodes per mp4, an image column."""
    import numpy as np
    import pyarrow.parquet as pq
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    hwc = ["height", "width", "channels"]
    features = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["a", "b", "c"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "observation.images.cam": {"dtype": "video", "shape": (32, 48, 3), "names": hwc},
        "observation.images.wrist": {"dtype": "image", "shape": (16, 16, 3), "names": hwc},
    }
    root = tmp_path / "lerobot"
    ds = LeRobotDataset.create("someone/native", fps=10, features=features, root=root, use_videos=True,
                               rgb_encoder=RGBEncoderConfig(vcodec="h264"))
    rng = np.random.default_rng(0)
    for episode in range(3):
        for _ in range(8 + episode):
            ds.add_frame({"observation.state": rng.normal(size=3).astype(np.float32),
                          "action": rng.normal(size=2).astype(np.float32),
                          "observation.images.cam": rng.integers(0, 255, (32, 48, 3), dtype=np.uint8),
                          "observation.images.wrist": rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
                          "task": f"task {episode % 2}"})
        ds.save_episode()
    ds.finalize()
    assert len(list((root / "videos/observation.images.cam").rglob("*.mp4"))) == 1  # the 3 episodes share a file
    assert validate_dataset(root) == [] and validate_dataset(root, decode=False) == []

    episodes = next((root / "meta/episodes").rglob("*.parquet"))
    t = pq.read_table(episodes)
    ts = t.column("videos/observation.images.cam/to_timestamp").to_pylist()
    ts[1] += 0.5  # episode 1's video span now claims 5 frames that belong to nobody
    pq.write_table(t.set_column(t.column_names.index("videos/observation.images.cam/to_timestamp"),
                                "videos/observation.images.cam/to_timestamp", [ts]), episodes)
    assert "video_frame_count_mismatch" in codes(root)
