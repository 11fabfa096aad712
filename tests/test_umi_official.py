"""UMI replay buffers we did not write: UMI's own writer (2 and 3 cameras), no sidecar, damaged metadata.

The zips come from :mod:`umi_official` (the zarr calls of UMI's ``07_generate_replay_buffer.py``).
"""

from __future__ import annotations

import json
import shutil
import zipfile

import numpy as np
import pytest
from test_convert_faults import rejections, rewrite_zip
from test_convert_world import write_umi_session
from umi_official import write_official_umi_zip

from umibridge import converters
from umibridge.config import ConfigError
from umibridge.converters import make_config, open_dataset
from umibridge.converters.registry import get_converter
from umibridge.converters.validate import validate_dataset
from umibridge.formats.umi_zarr import UMI_FPS
from umibridge.geometry import pose_to_pose9d
from umibridge.io import read_json, read_jsonl

RES = "64x64"
LENGTHS = (30, 26, 28)  # chunks of 30 rows: episode 1 spans chunks 0-1, episode 2 chunks 1-2 (partial)


@pytest.fixture(scope="module")
def headless_tree(tmp_path_factory):
    """2-camera UMI sessions: a public-style ``<name>.zarr.zip``, and four ``dataset.zarr.zip`` sessions with
    a good sidecar, a sidecar that is not JSON, an implausible fps, and a low-dimensional chunk dropped."""
    raw = tmp_path_factory.mktemp("umi") / "raw"
    truth = write_official_umi_zip(raw / "cup_in_the_wild.zarr.zip", LENGTHS)
    for s in ("s001", "s002", "s003", "s004"):
        write_official_umi_zip(raw / f"wipe/{s}/dataset.zarr.zip", LENGTHS, seed=int(s[-1]))
    sidecar = {"fps": UMI_FPS, "task": "wipe the stain", "camera_roles": {"camera0_rgb": "right_wrist",
               "camera1_rgb": "left_wrist", "camera2_rgb": "head"}}
    (raw / "wipe/s001/dataset_meta.json").write_text(json.dumps(sidecar))
    (raw / "wipe/s002/dataset_meta.json").write_text('{"fps": 59.94, "task": "wipe')  # truncated
    (raw / "wipe/s003/dataset_meta.json").write_text(json.dumps({**sidecar, "fps": 1000}))
    rewrite_zip(raw / "wipe/s004/dataset.zarr.zip", drop_prefix="data/robot1_gripper_width/1.0")
    out = raw.parent / "hifi_umi"
    fig = converters.run(make_config("hifi_umi", raw, out, resolution=RES, vcodec="h264"))
    return {"raw": raw, "out": out, "fig": fig, "truth": truth}


def test_two_camera_umi_converts_without_head_and_damaged_sessions_are_named(headless_tree):
    out = headless_tree["out"]
    assert rejections(out) == {
        **{f"hifi_umi:wipe/s002#{k}": "bad_metadata" for k in range(3)},
        **{f"hifi_umi:wipe/s003#{k}": "bad_metadata" for k in range(3)},
        # rows 30-59 of robot1_gripper_width are gone: episodes 1 and 2 need them, episode 0 does not
        "hifi_umi:wipe/s004#1": "missing_key", "hifi_umi:wipe/s004#2": "missing_key",
    }
    ids = [r["episode_id"] for r in read_jsonl(out / "meta/umibridge/episodes.jsonl")]
    assert ids == [f"hifi_umi:cup_in_the_wild#{k}" for k in range(3)] + [
        f"hifi_umi:wipe/s001#{k}" for k in range(3)] + ["hifi_umi:wipe/s004#0"]
    info = read_json(out / "meta/info.json")
    videos = sorted(k for k, v in info["features"].items() if v["dtype"] == "video")
    assert videos == ["observation.images.left_wrist", "observation.images.right_wrist"]  # no head, not blank
    assert validate_dataset(out) == []
    card = (out / "README.md").read_text()
    assert "cameras: left wrist, right wrist" in card and "| `observation.images.head`" not in card


def test_plain_umi_zip_gets_task_from_its_name_and_the_umi_rate(headless_tree):
    out, truth = headless_tree["out"], headless_tree["truth"]
    recs = {r["episode_id"]: r for r in read_jsonl(out / "meta/umibridge/episodes.jsonl")}
    cup = recs["hifi_umi:cup_in_the_wild#1"]
    assert cup["task"] == "cup in the wild" and cup["task_name"] == "cup_in_the_wild"
    assert cup["source_fps"] == pytest.approx(UMI_FPS) and cup["source_frame_range"] == [30, 56]
    assert recs["hifi_umi:wipe/s001#0"]["task"] == "wipe the stain"
    ds = open_dataset(out)
    ep = next(i for i, r in enumerate(read_jsonl(out / "meta/umibridge/episodes.jsonl"))
              if r["episode_id"] == "hifi_umi:cup_in_the_wild#1")
    start = int(ds.meta.episodes[ep]["dataset_from_index"])
    item = ds[start + 3]
    assert "observation.images.head" not in item and item["observation.images.left_wrist"].shape == (3, 64, 64)
    # frame 3 at 30 fps is t = 0.1 s: the source pose there (interpolated) in the left-first layout
    T = truth["episodes"][1]["T"]
    t_src = np.arange(LENGTHS[1]) / UMI_FPS
    from umibridge.geometry import interpolate_poses

    left = pose_to_pose9d(interpolate_poses(t_src, T["left"], np.array([0.1])))[0]
    np.testing.assert_allclose(item["observation.ee_pose"][:9].numpy(), left, atol=1e-4)


def test_three_camera_zip_at_the_src_root_keeps_the_head_and_takes_task_from_the_flag(tmp_path):
    raw = tmp_path / "fold_cloth"
    write_official_umi_zip(raw / "dataset.zarr.zip", (24, 20), n_cameras=3)
    cfg = make_config("hifi_umi", raw, tmp_path / "out", resolution=RES, task="fold the cloth")
    conv = get_converter("hifi_umi")
    refs = conv.discover(cfg)
    assert [r.episode_id for r in refs] == ["hifi_umi:fold_cloth#0", "hifi_umi:fold_cloth#1"]
    assert "observation.images.head" in conv.features(cfg)
    ep = conv.load(refs[1], cfg)
    assert ep.task == "fold the cloth" and ep.identity["task_name"] == "fold_cloth"
    frame = next(ep.images())
    assert sorted(frame) == ["observation.images.head", "observation.images.left_wrist",
                             "observation.images.right_wrist"]
    no_flag = conv.load(refs[0], make_config("hifi_umi", raw, tmp_path / "out", resolution=RES))
    assert no_flag.task == "fold cloth"  # not "dataset.zarr.zip"
    fig = converters.run(make_config("hifi_umi", raw, tmp_path / "out", resolution=RES, vcodec="h264",
                                     task="fold the cloth"))
    assert fig["episodes"] == 2 and fig["rejections"] == 0
    videos = [k for k, v in read_json(tmp_path / "out/meta/info.json")["features"].items() if v["dtype"] == "video"]
    assert sorted(videos) == ["observation.images.head", "observation.images.left_wrist",
                              "observation.images.right_wrist"]
    assert {r["task"] for r in read_jsonl(tmp_path / "out/meta/umibridge/episodes.jsonl")} == {"fold the cloth"}
    assert validate_dataset(tmp_path / "out") == []


def test_sessions_with_and_without_a_head_camera_need_a_views_choice(tmp_path):
    raw = tmp_path / "raw"
    write_umi_session(raw / "wipe/s001", (24, 30))  # ours: 3 cameras
    write_official_umi_zip(raw / "wipe/s002/dataset.zarr.zip", (24, 20), n_cameras=2)
    conv = get_converter("hifi_umi")
    with pytest.raises(ConfigError, match="--views"):
        conv.discover(make_config("hifi_umi", raw, tmp_path / "out", resolution=RES))
    from umibridge.converters.cli import main

    assert main(["hifi-umi", "--src", str(raw), "--out", str(tmp_path / "out")]) == 2  # one line, no traceback
    assert not (tmp_path / "out").exists()
    wrists = make_config("hifi_umi", raw, tmp_path / "out", resolution=RES, views="wrists")
    assert len(conv.discover(wrists)) == 4 and "observation.images.head" not in conv.features(wrists)
    ep = conv.load(conv.discover(wrists)[0], wrists)  # our 3-camera session, its head view dropped
    assert "observation.images.head" not in next(ep.images())
    both = make_config("hifi_umi", raw, tmp_path / "out", resolution=RES, views="all")
    with pytest.raises(Exception, match="camera2_rgb"):
        conv.load(conv.discover(both)[2], both)


@pytest.mark.parametrize("fps", [0, 1000, -59.94, "60"])
def test_implausible_sidecar_fps_is_rejected(tmp_path, fps):
    from umibridge.converters.base import RejectedEpisode

    raw = tmp_path / "raw"
    write_umi_session(raw / "wipe/s001", (24,))
    meta = raw / "wipe/s001/dataset_meta.json"
    meta.write_text(json.dumps({**json.loads(meta.read_text()), "fps": fps}))
    cfg = make_config("hifi_umi", raw, tmp_path / "out", resolution=RES)
    conv = get_converter("hifi_umi")
    with pytest.raises(RejectedEpisode) as e:
        conv.load(conv.discover(cfg)[0], cfg)
    assert e.value.reason == "bad_metadata" and "fps" in e.value.detail


@pytest.mark.parametrize("bad", [0.0, 1000.0, float("nan")])
def test_implausible_source_fps_flag_is_a_config_error(tmp_path, bad):
    with pytest.raises(ConfigError, match="source_fps"):
        make_config("hifi_umi", tmp_path, tmp_path / "out", source_fps=bad)


def test_our_writer_stores_all_zero_chunks(tmp_path):
    """An all-black frame or a closed gripper is a chunk equal to zarr's fill value: it must still be stored."""
    raw = tmp_path / "raw"
    write_umi_session(raw / "wipe/s001", (24,))
    names = zipfile.ZipFile(raw / "wipe/s001/dataset.zarr.zip").namelist()
    assert "data/robot0_demo_start_pose/0.0" in names  # written as zeros by write_umi_session
    shutil.rmtree(raw)


def test_downstream_stages_cope_with_a_dataset_without_head_camera(headless_tree, tmp_path):
    """features encodes the wrist views it finds, filter reads poses only, pair names the missing view."""
    import torch
    from test_convert_world import write_egodex_clip

    from umibridge.features import extract
    from umibridge.features.config_features import FeatureConfig
    from umibridge.features.store import FeatureStore
    from umibridge.filtering import activity
    from umibridge.filtering.config_filter import FilterConfig
    from umibridge.pairing import pairing
    from umibridge.pairing.config_pairing import PairConfig
    from umibridge.pairing.descriptors import MissingFeaturesError

    torch.set_num_threads(1)
    datasets = tmp_path / "datasets"
    shutil.copytree(headless_tree["out"], datasets / "hifi_umi")
    for i in range(2):
        write_egodex_clip(tmp_path / "ego/part1/cup", i, seed=i)
    converters.run(make_config("egodex", tmp_path / "ego", datasets / "egodex", resolution=RES, vcodec="h264"))
    extract.run(FeatureConfig(datasets=datasets, out=tmp_path / "features", model="tiny", keep_fps=10))
    store = FeatureStore(tmp_path / "features")
    assert store.cameras("hifi_umi") == ["left_wrist", "right_wrist"] and store.cameras("egodex") == ["head"]
    fig = activity.run(FilterConfig(datasets=datasets, out=tmp_path / "filter"))
    assert fig["n_arm_trajectories"] == 2 * 7 + 2 * 2
    with pytest.raises(MissingFeaturesError, match="hifi_umi has no camera 'head'"):
        pairing.run(PairConfig(datasets=datasets, features=tmp_path / "features", out=tmp_path / "pairs"))
