"""Inputs that used to convert silently now get a named rejection that says what is wrong."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from test_convert_world import KIN_CFG, frame_image, write_egodex_clip, write_marvin_file

from umibridge.converters.base import EpisodeRef, RejectedEpisode

needs_kinematics = pytest.mark.skipif(not KIN_CFG.is_file(), reason="Marvin kinematics config absent")


def load_marvin(path: Path) -> None:
    from umibridge.converters.marvin.config_marvin import MarvinConfig
    from umibridge.converters.marvin.marvin import MarvinConverter

    cfg = MarvinConfig(src=path.parent, kinematics_config=KIN_CFG)
    MarvinConverter().load(EpisodeRef(f"marvin:{path.stem}", path.name, (path.name,)), cfg)


def damaged_marvin(tmp_path: Path, edit) -> Path:
    p = tmp_path / "episode_000000.hdf5"
    write_marvin_file(p, n_head=4)
    with h5py.File(p, "a") as f:
        edit(f)
    return p


def _set(key: str, fn):
    def edit(f):
        a = f[key][()]
        fn(a)
        f[key][...] = a
    return edit


@needs_kinematics
@pytest.mark.parametrize(("degrees", "joint", "limit"), [(400.0, "left J3", "170"), (-300.0, "left J3", "-170"),
                                                         (1e6, "left J3", "170")])
def test_marvin_joints_beyond_the_kinematics_limits_are_rejected(tmp_path, degrees, joint, limit):
    def edit(a):
        a[5, 2] = degrees

    p = damaged_marvin(tmp_path, _set("observations/arms/qpos", edit))
    with pytest.raises(RejectedEpisode) as e:
        load_marvin(p)
    assert e.value.reason == "joint_out_of_limits"
    assert joint in e.value.detail and f"{degrees:g}" in e.value.detail and limit in e.value.detail


@needs_kinematics
@pytest.mark.parametrize(("edit", "reason", "named"), [
    (_set("cameras/head/K", lambda K: K.__setitem__((0, 0), np.nan)), "bad_intrinsics", "cameras/head/K"),
    (_set("cameras/left_wrist/K", lambda K: K.__setitem__((1, 1), -5.0)), "bad_intrinsics", "cameras/left_wrist/K"),
    (lambda f: f.attrs.__setitem__("fps", np.nan), "bad_fps", "fps"),
    (lambda f: f.attrs.__setitem__("fps", 0.0), "bad_fps", "fps"),
    (_set("robot/T_flange_tcp", lambda T: T.__setitem__((slice(0, 3), slice(0, 3)), 5 * T[:3, :3])),
     "non_rigid_transform", "robot/T_flange_tcp"),
    (_set("robot/T_body_base", lambda T: T.__setitem__((1, 0, 1), 0.7)), "non_rigid_transform", "robot/T_body_base"),
    (_set("cameras/head/T_body_cam", lambda T: T.__setitem__((0, 0), -1.0)), "non_rigid_transform",
     "cameras/head/T_body_cam"),
])
def test_marvin_bad_calibration_is_rejected_by_name(tmp_path, edit, reason, named):
    p = damaged_marvin(tmp_path, edit)
    with pytest.raises(RejectedEpisode) as e:
        load_marvin(p)
    assert e.value.reason == reason and named in e.value.detail, e.value.detail


def egodex_refs(src: Path):
    from umibridge.converters.egodex.config_egodex import EgoDexConfig
    from umibridge.converters.egodex.egodex import EgoDexConverter

    cfg = EgoDexConfig(src=src)
    return EgoDexConverter(), cfg, {r.episode_id: r for r in EgoDexConverter().discover(cfg)}


def egodex_rejection(src: Path, episode_id: str) -> RejectedEpisode:
    conv, cfg, refs = egodex_refs(src)
    with pytest.raises(RejectedEpisode) as e:
        conv.load(refs[episode_id], cfg)
    return e.value


def test_egodex_scaled_rotation_is_a_named_non_rigid_transform(tmp_path):
    d = tmp_path / "part1/pour"
    write_egodex_clip(d, 0)
    with h5py.File(d / "0.hdf5", "a") as f:
        T = f["transforms/rightHand"][()]
        T[:, :3, :3] *= 5
        f["transforms/rightHand"][...] = T
    e = egodex_rejection(tmp_path, "egodex:part1/pour/0")
    assert e.reason == "non_rigid_transform" and "transforms/rightHand[0]" in e.detail, e.detail


@pytest.mark.parametrize(("intrinsic", "reason"), [(np.eye(4), "bad_intrinsics"), (np.ones(3), "bad_intrinsics"),
                                                   (np.full((3, 3), np.nan), "bad_intrinsics"), (None, "missing_key")])
def test_egodex_intrinsic_is_read_and_checked(tmp_path, intrinsic, reason):
    d = tmp_path / "part1/pour"
    write_egodex_clip(d, 0)
    with h5py.File(d / "0.hdf5", "a") as f:
        del f["camera/intrinsic"]
        if intrinsic is not None:
            f["camera/intrinsic"] = intrinsic.astype(np.float32)
    e = egodex_rejection(tmp_path, "egodex:part1/pour/0")
    assert e.reason == reason and "camera/intrinsic" in e.detail, e.detail


def test_egodex_mp4_at_another_rate_than_the_poses_is_a_named_mismatch(tmp_path):
    from umibridge.formats.egodex import write_egodex_mp4

    d = tmp_path / "part1/pour"
    write_egodex_clip(d, 0)
    write_egodex_mp4(d / "0.mp4", (frame_image(54, 96, i, 0) for i in range(20)), fps=25.0)
    e = egodex_rejection(tmp_path, "egodex:part1/pour/0")
    assert e.reason == "fps_mismatch" and "25" in e.detail and "30" in e.detail, e.detail


def test_egodex_orphan_files_get_a_rejection_record(tmp_path):
    d = tmp_path / "part1/pour"
    for i in (6, 7, 8):
        write_egodex_clip(d, i, n=4)
    (d / "7.hdf5").unlink()
    (d / "8.mp4").unlink()
    (d / "8.hdf5").rename(d / "8.HDF5")
    (d / "9.mp4.partial").mkdir()  # an interrupted write is not a clip
    (d / "9.mp4.partial/video.mp4").write_bytes(b"")
    conv, cfg, refs = egodex_refs(tmp_path)
    assert sorted(refs) == ["egodex:part1/pour/6", "egodex:part1/pour/7", "egodex:part1/pour/8"]
    assert refs["egodex:part1/pour/7"].input_files == ("part1/pour/7.mp4",)
    assert egodex_rejection(tmp_path, "egodex:part1/pour/7").reason == "hdf5_missing"
    e = egodex_rejection(tmp_path, "egodex:part1/pour/8")
    assert e.reason == "mp4_missing" and "8.HDF5" in e.detail
    assert conv.load(refs["egodex:part1/pour/6"], cfg).n_frames == 4
