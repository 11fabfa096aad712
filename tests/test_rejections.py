"""Inputs that used to convert silently now get a named rejection that says what is wrong."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from test_convert_world import KIN_CFG, write_marvin_file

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
