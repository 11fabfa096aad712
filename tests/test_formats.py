"""Raw-format writers and the Marvin teleop reader (umibridge.formats)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from umibridge.formats import egodex as egx
from umibridge.formats import marvin_teleop as mt
from umibridge.formats.umi_zarr import UmiZarrWriter, register_jpegxl, write_umi_meta


def _episode(n_arm: int = 30, n_img: int = 4) -> mt.MarvinEpisode:
    rng = np.random.default_rng(0)
    t = lambda n, dt: (np.arange(n) * dt).astype(np.int64)  # noqa: E731
    img = (rng.uniform(0, 255, (8, 8, 3))).astype(np.uint8)
    import cv2

    jpg = cv2.imencode(".jpg", img)[1].reshape(-1)
    cal = mt.CameraCalibration(np.eye(3), np.zeros(4), "pinhole", np.eye(4))
    fish = mt.CameraCalibration(np.eye(3), np.array([0.1, 0.0, 0.0, 0.0]), "fisheye_kb4", np.eye(4))
    return mt.MarvinEpisode(
        task="wipe", task_name="stain_wiping", scene="scene00", operator="op00", session="s000", success=True,
        fps=30.0, kinematics_config="ccs_m6.MvKDCfg", kinematics_config_sha256="0" * 64,
        arms_t=t(n_arm, 6_666_667), qpos=rng.normal(size=(n_arm, 14)), grippers_t=t(10, 20_000_000),
        width=rng.uniform(0, 80, (10, 2)), cmd_t=t(20, 10_000_000), qpos_cmd=rng.normal(size=(20, 14)),
        width_cmd=rng.uniform(0, 80, (20, 2)),
        images={c: mt.ImageStream(t(n_img, 33_333_333), [jpg] * n_img, 8, 8) for c in mt.CAMERAS},
        cameras={"head": cal, "left_wrist": fish, "right_wrist": fish},
        T_body_base=np.stack([np.eye(4)] * 2), T_flange_tcp=np.eye(4),
    )


def test_marvin_roundtrip(tmp_path):
    ep = _episode()
    p = tmp_path / "episode_000000.hdf5"
    mt.write_marvin_episode(p, ep)
    back = mt.read_marvin_episode(p)
    np.testing.assert_array_equal(back.qpos, ep.qpos)
    np.testing.assert_array_equal(back.cmd_t, ep.cmd_t)
    assert back.cameras["left_wrist"].model == "fisheye_kb4" and back.cameras["left_wrist"].mount == "flange"
    assert back.images["head"].decode(0).shape == (8, 8, 3)
    with h5py.File(p, "r") as f:
        assert f.attrs["joint_unit"] == "deg" and f.attrs["length_unit"] == "mm"
        assert "T_body_cam" in f["cameras/head"] and "T_flange_cam" in f["cameras/right_wrist"]


@pytest.mark.parametrize("damage, match", [
    (lambda f: f.__delitem__("observations/arms/qpos"), "observations/arms/qpos"),
    (lambda f: f.attrs.__setitem__("schema_version", 7), "schema_version"),
    (lambda f: f.attrs.__setitem__("format", "aloha"), "format"),
    (lambda f: f.__delitem__("images/left_wrist"), "images/left_wrist"),
])
def test_marvin_reader_rejects_bad_files(tmp_path, damage, match):
    p = tmp_path / "episode_000001.hdf5"
    mt.write_marvin_episode(p, _episode())
    with h5py.File(p, "a") as f:
        damage(f)
    with pytest.raises(mt.MarvinFormatError, match=match):
        mt.read_marvin_episode(p)


def test_marvin_writer_validates(tmp_path):
    ep = _episode()
    ep.qpos = ep.qpos[:, :7]
    with pytest.raises(mt.MarvinFormatError, match="observations/arms"):
        mt.write_marvin_episode(tmp_path / "bad.hdf5", ep)
    assert not list(tmp_path.iterdir())
    with pytest.raises(mt.MarvinFormatError, match="not a readable HDF5"):
        (tmp_path / "junk.hdf5").write_bytes(b"nope")
        mt.read_marvin_episode(tmp_path / "junk.hdf5")


def test_umi_writer_roundtrip(tmp_path):
    import zarr

    rng = np.random.default_rng(1)
    frames = rng.integers(0, 255, (5, 16, 16, 3), dtype=np.uint8)
    p = tmp_path / "dataset.zarr.zip"
    with UmiZarrWriter(p, 5, image_size=(16, 16)) as w:
        for n in (2, 3):
            for _ in range(n):
                w.write_frame([frames[w._cursor]] * 3)
            low = {f"robot{k}_{key}": np.zeros((n, d)) for k in range(2)
                   for key, d in (("eef_pos", 3), ("eef_rot_axis_angle", 3), ("gripper_width", 1),
                                  ("demo_start_pose", 6), ("demo_end_pose", 6))}
            w.end_episode(low)
    write_umi_meta(tmp_path / "dataset_meta.json", task="t", task_name="t", scene="s", operator="o", session="s0",
                   episodes=[{"episode": 0, "take": "take000"}, {"episode": 1, "take": "take001"}])
    register_jpegxl()
    with zarr.storage.ZipStore(p, mode="r") as store:
        root = zarr.open_group(store, mode="r")
        assert root["meta/episode_ends"][:].tolist() == [2, 5]
        back = root["data/camera2_rgb"][:]
        assert np.abs(back.astype(int) - frames).mean() < 40  # lossy JPEG-XL, as UMI's files
        assert root["data/robot0_demo_start_pose"].dtype == np.float64
    assert json.loads((tmp_path / "dataset_meta.json").read_text())["fps"] == pytest.approx(59.94, abs=0.01)


def test_umi_writer_aborts_on_short_write(tmp_path):
    p = tmp_path / "dataset.zarr.zip"
    with pytest.raises(ValueError, match="wrote 0 of 3"):
        with UmiZarrWriter(p, 3, image_size=(8, 8)):
            pass
    assert not list(tmp_path.iterdir())


def test_egodex_writers(tmp_path):
    import av

    n = 6
    tf = {k: np.broadcast_to(np.eye(4), (n, 4, 4)) for k in ["camera", *egx.EGODEX_JOINTS]}
    K = egx.scaled_intrinsic(320, 180)
    assert K[0, 0] == pytest.approx(736.6339 / 6, rel=1e-5) and K[0, 2] == 160
    egx.write_egodex_hdf5(tmp_path / "0.hdf5", tf, K, {"llm_type": "reversible", "llm_description": "x"})
    with h5py.File(tmp_path / "0.hdf5", "r") as f:
        assert len(f["transforms"]) == 69 and "confidences" not in f
    with pytest.raises(ValueError, match="68 joints"):
        egx.write_egodex_hdf5(tmp_path / "1.hdf5", {"camera": tf["camera"]}, K, {})
    frames = (np.full((180, 320, 3), v, np.uint8) for v in range(0, 60, 10))
    assert egx.write_egodex_mp4(tmp_path / "0.mp4", frames) == n
    with av.open(str(tmp_path / "0.mp4")) as c:
        assert sum(1 for _ in c.decode(video=0)) == n
    assert sorted(p.name for p in tmp_path.iterdir()) == ["0.hdf5", "0.mp4"]
