"""Raw values a hostile user slipped past the converters: implausible rates, gripper widths, camera roles.

Each bad input becomes a named rejection of ITS episode (or session); the rest of the tree converts.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_convert_world import KIN_CFG, write_marvin_file, write_umi_session

from umibridge.converters.base import EpisodeRef, RejectedEpisode

needs_kinematics = pytest.mark.skipif(not KIN_CFG.is_file(), reason="Marvin kinematics config absent")


# ----------------------------------------------------------------------------- Marvin
def load_marvin(path: Path):
    from umibridge.converters.marvin.config_marvin import MarvinConfig
    from umibridge.converters.marvin.marvin import MarvinConverter

    cfg = MarvinConfig(src=path.parent, kinematics_config=KIN_CFG, fps=30)
    return MarvinConverter().load(EpisodeRef(f"marvin:{path.stem}", path.name, (path.name,)), cfg)


def marvin_file(tmp_path: Path, edit=None, n_head: int = 6) -> Path:
    p = tmp_path / "episode_000000.hdf5"
    write_marvin_file(p, n_head=n_head)
    if edit is not None:
        with h5py.File(p, "a") as f:
            edit(f)
    return p


def set_fps(fps: float):
    return lambda f: f.attrs.__setitem__("fps", fps)


def rejection(path: Path) -> RejectedEpisode:
    with pytest.raises(RejectedEpisode) as e:
        load_marvin(path)
    return e.value


@needs_kinematics
@pytest.mark.parametrize("fps", [1000.0, 999.0, 25.0, 60.0])
def test_marvin_fps_the_head_camera_does_not_run_at_is_a_named_mismatch(tmp_path, fps):
    e = rejection(marvin_file(tmp_path, set_fps(fps)))
    assert e.reason == "fps_mismatch", e
    assert f"@fps = {fps:g}" in e.detail and "30 Hz" in e.detail, e.detail


@needs_kinematics
@pytest.mark.parametrize("fps", [500.0, 1e4, 0.5])
def test_marvin_fps_no_camera_rig_runs_at_is_bad_fps(tmp_path, fps):
    def edit(f):  # the head camera's timestamps agree with @fps: only the rate itself is implausible
        f.attrs["fps"] = fps
        t = f["images/head/timestamp_ns"]
        t[...] = (np.arange(len(t)) * 1e9 / fps).astype(np.int64)

    e = rejection(marvin_file(tmp_path, edit))
    assert e.reason == "bad_fps" and f"{fps:g}" in e.detail, e.detail


@needs_kinematics
@pytest.mark.parametrize("fps", [30.0, 29.97])
def test_marvin_fps_within_the_tolerance_converts(tmp_path, fps):
    assert load_marvin(marvin_file(tmp_path, set_fps(fps))).n_frames == 6


@needs_kinematics
def test_marvin_jittered_403_frame_episode_keeps_its_403_frames_and_1000_hz_is_refused(tmp_path):
    """The reported case: a jittered 30 Hz head camera whose @fps says 1000 lost a frame to resampling."""
    rng = np.random.default_rng(0)
    n = 403

    def jitter(f):
        t = f["images/head/timestamp_ns"][()]
        t = t + np.round(rng.normal(0, 1.3e6, n)).astype(np.int64)  # 4 % of a 30 Hz period, as the synth world
        t[-1] = min(t[-1], f["images/head/timestamp_ns"][-1])  # the last frame a little early
        f["images/head/timestamp_ns"][...] = np.maximum.accumulate(t)

    p = marvin_file(tmp_path, jitter, n_head=n)
    assert load_marvin(p).n_frames == n  # @fps = 30: head frame k is output frame k
    with h5py.File(p, "a") as f:
        f.attrs["fps"] = 1000.0
    e = rejection(p)
    assert e.reason == "fps_mismatch" and "1000" in e.detail, e.detail


def set_width(value: float, arm: int = 0, sample: int = 3):
    def edit(f):
        w = f["observations/grippers/width"][()]
        w[sample, arm] = value
        f["observations/grippers/width"][...] = w
    return edit


@needs_kinematics
@pytest.mark.parametrize(("mm", "arm", "named"), [(1e6, 0, "left = 1e+06 mm"), (-500.0, 1, "right = -500 mm"),
                                                  (150.0, 0, "left = 150 mm")])
def test_marvin_gripper_width_outside_the_grippers_range_is_rejected(tmp_path, mm, arm, named):
    e = rejection(marvin_file(tmp_path, set_width(mm, arm)))
    assert e.reason == "gripper_out_of_range", e
    assert named in e.detail and "sample 3" in e.detail and "[-10, 100] mm" in e.detail, e.detail


@needs_kinematics
@pytest.mark.parametrize("mm", [-5.0, 0.0, 95.0])
def test_marvin_gripper_width_within_the_slack_converts(tmp_path, mm):
    ep = load_marvin(marvin_file(tmp_path, set_width(mm, sample=0)))
    g = ep.columns["observation.state"][:, 9]  # left gripper, metres, interpolated at the head frames
    assert np.isfinite(g).all() and -0.01 <= g.min() and g.max() <= 0.1


def test_marvin_gripper_range_is_the_robots_default_gripper_config():
    from umibridge.formats.umi_zarr import gripper_width_range_m
    from umibridge.robots.marvin.config_marvin import MarvinSafetyConfig

    s = MarvinSafetyConfig()
    assert gripper_width_range_m() == (-s.gripper_range_slack_m, s.gripper_max_width_m + s.gripper_range_slack_m)


# ----------------------------------------------------------------------------- HiFi-UMI
def edit_sidecar(session: Path, **fields) -> None:
    p = session / "dataset_meta.json"
    meta = json.loads(p.read_text())
    for key, value in fields.items():
        meta[key] = {**meta[key], **value} if isinstance(value, dict) else value
    p.write_text(json.dumps(meta))


def hifi(raw: Path, **options):
    from umibridge.converters import make_config
    from umibridge.converters.registry import get_converter

    return get_converter("hifi_umi"), make_config("hifi_umi", raw, raw.parent / "out", resolution="64x64", **options)


@pytest.fixture(scope="module")
def role_typo_tree(tmp_path_factory):
    """Three HiFi-UMI sessions with a head camera; the third's sidecar calls camera2_rgb the 'tail' camera."""
    raw = tmp_path_factory.mktemp("role_typo") / "raw"
    for s in ("s001", "s002", "s003"):
        write_umi_session(raw / f"wipe/{s}", (8, 9))
    edit_sidecar(raw / "wipe/s003", camera_roles={"camera2_rgb": "tail"})
    return raw


def test_hifi_umi_unknown_camera_role_rejects_that_session_only(role_typo_tree):
    conv, cfg = hifi(role_typo_tree)
    refs = conv.discover(cfg)  # was: ConfigError "2 sessions have a head camera ... and 1 do not"
    assert len(refs) == 6 and "observation.images.head" in conv.features(cfg)
    for ref in refs:
        if "s003" in ref.episode_id:
            with pytest.raises(RejectedEpisode) as e:
                conv.load(ref, cfg)
            assert e.value.reason == "bad_metadata", e.value
            assert "'camera2_rgb' to 'tail'" in e.value.detail, e.value.detail
            assert "head, left_wrist, right_wrist" in e.value.detail, e.value.detail
        else:
            assert "observation.images.head" in next(conv.load(ref, cfg).images())


def test_hifi_umi_role_typo_session_is_recorded_and_the_tree_converts(role_typo_tree, tmp_path):
    from umibridge import converters
    from umibridge.io import read_jsonl

    _, cfg = hifi(role_typo_tree, vcodec="h264")
    cfg.out = tmp_path / "out"
    fig = converters.run(cfg)
    assert fig["episodes"] == 4 and fig["rejections"] == 2
    excluded = {r["episode_id"]: r for r in read_jsonl(tmp_path / "out/exclusions.jsonl")}
    assert sorted(excluded) == ["hifi_umi:wipe/s003#0", "hifi_umi:wipe/s003#1"]
    assert {r["reason"] for r in excluded.values()} == {"bad_metadata"}
    assert all("tail" in r["detail"] for r in excluded.values())


@pytest.mark.parametrize("roles", [{"robot0": "rigth"}, {"camera0_rgb": "right-wrist"}])
def test_hifi_umi_role_typos_name_the_valid_roles(tmp_path, roles):
    raw = tmp_path / "raw"
    write_umi_session(raw / "wipe/s001", (8,))
    key = "robot_roles" if "robot0" in roles else "camera_roles"
    edit_sidecar(raw / "wipe/s001", **{key: roles})
    conv, cfg = hifi(raw)
    with pytest.raises(RejectedEpisode) as e:
        conv.load(conv.discover(cfg)[0], cfg)
    valid = "left, right" if key == "robot_roles" else "head, left_wrist, right_wrist"
    assert e.value.reason == "bad_metadata" and key in e.value.detail and valid in e.value.detail, e.value.detail


def test_hifi_umi_valid_sessions_with_and_without_a_head_still_need_a_views_choice(tmp_path):
    from umibridge.config import ConfigError

    raw = tmp_path / "raw"
    write_umi_session(raw / "wipe/s001", (8,))
    write_umi_session(raw / "wipe/s002", (8,))
    p = raw / "wipe/s002/dataset_meta.json"  # valid roles, no head: camera2_rgb is left out of the mapping
    meta = json.loads(p.read_text())
    del meta["camera_roles"]["camera2_rgb"]
    p.write_text(json.dumps(meta))
    conv, cfg = hifi(raw)
    with pytest.raises(ConfigError, match="1 sessions have a head camera .* and 1 do not"):
        conv.discover(cfg)


@pytest.mark.parametrize(("width", "named"), [(50.0, "[11] = 50 m (frame 3 of"), (-0.5, "[11] = -0.5 m (frame 3 of"),
                                              (0.2, "[11] = 0.2 m (frame 3 of")])
def test_hifi_umi_gripper_width_outside_the_grippers_range_is_rejected(tmp_path, width, named):
    import zipfile

    raw = tmp_path / "raw"
    write_umi_session(raw / "wipe/s001", (8, 9))
    # Our writer stores each low-dimensional array as one uncompressed float32 chunk: the zip is rebuilt with
    # robot1's (left) widths changed at row 8 + 3, frame 3 of episode 1.
    zp, rebuilt = raw / "wipe/s001/dataset.zarr.zip", tmp_path / "rebuilt.zarr.zip"
    chunk = "data/robot1_gripper_width/0.0"
    with zipfile.ZipFile(zp) as zin, zipfile.ZipFile(rebuilt, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename == chunk:
                g = np.frombuffer(data, dtype=np.float32).copy()
                g[8 + 3] = width
                data = g.tobytes()
            zout.writestr(info, data)
    rebuilt.replace(zp)
    conv, cfg = hifi(raw)
    refs = conv.discover(cfg)
    conv.load(refs[0], cfg)  # episode 0 is untouched
    with pytest.raises(RejectedEpisode) as e:
        conv.load(refs[1], cfg)
    assert e.value.reason == "gripper_out_of_range", e.value
    assert "left data/robot1_gripper_width" in e.value.detail and named in e.value.detail, e.value.detail
    assert "[-0.01, 0.1] m" in e.value.detail, e.value.detail
