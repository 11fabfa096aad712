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


def _textured_rgb(h: int, w: int) -> np.ndarray:
    """Smooth colour gradients plus mild noise: a JPEG of it decodes to real detail at every scale."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([128 + 100 * np.sin(xx / 37), 128 + 100 * np.cos(yy / 23), (xx + yy) % 256], -1)
    return np.clip(img + np.random.default_rng(0).normal(0, 4, img.shape), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("h, w", [(720, 1280), (481, 639), (8, 8), (2, 65500)])
def test_jpeg_frame_size_reads_the_header(h, w):
    import cv2

    buf = mt.encode_jpeg(np.zeros((h, w, 3), np.uint8))
    assert mt.jpeg_frame_size(buf) == (h, w)
    progressive = cv2.imencode(".jpg", np.zeros((h, w, 3), np.uint8), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1]
    assert mt.jpeg_frame_size(progressive.reshape(-1)) == (h, w)  # SOF2
    # an APP1 (EXIF-like) segment before the frame header is skipped by its length
    app1 = np.frombuffer(b"\xff\xe1\x00\x10" + b"Exif\x00\x00" + bytes(8), np.uint8)
    assert mt.jpeg_frame_size(np.concatenate([buf[:2], app1, buf[2:]])) == (h, w)


@pytest.mark.parametrize("buf", [b"", b"\xff\xd8", b"not a jpeg at all", b"\xff\xd8\xff\xe0\x00\x10JFIF"])
def test_jpeg_frame_size_of_garbage_is_none(buf):
    assert mt.jpeg_frame_size(np.frombuffer(buf, np.uint8)) is None


@pytest.mark.parametrize("size_hw, min_hw, scale", [
    ((720, 1280), (224, 224), 2),    # 360x640 still covers 224x224; 180x320 would not
    ((1080, 1920), (224, 224), 4),   # 270x480
    ((1792, 1792), (224, 224), 8),   # exactly 224x224 at 1/8
    ((447, 1280), (224, 224), 1),    # 223 rows at 1/2: one short
    ((224, 224), (224, 224), 1),
    ((720, 1280), (96, 128), 4),     # 180x320
    (None, (224, 224), 1),           # unknown size: full decode
])
def test_jpeg_reduction_keeps_the_output_covered(size_hw, min_hw, scale):
    assert mt.jpeg_reduction(size_hw, min_hw) == scale


def test_reduced_decode_matches_the_full_size_path():
    """A 1280x720 frame for a 224x224 output decodes at 1/2 and lands within 40 dB of the full-size path."""
    from umibridge.converters.frames import resize_frame

    rgb = _textured_rgb(720, 1280)
    stream = mt.ImageStream(np.array([0]), [mt.encode_jpeg(rgb)], 1280, 720)
    reduced = stream.decode(0, min_hw=(224, 224))
    assert reduced.shape == (360, 640, 3)
    full = stream.decode(0)
    assert full.shape == (720, 1280, 3)
    a = resize_frame(full, (224, 224)).astype(np.float64)
    b = resize_frame(reduced, (224, 224)).astype(np.float64)
    psnr = 10 * np.log10(255**2 / np.mean((a - b) ** 2))
    assert psnr > 40, psnr
    # RGB, not BGR: each channel's mean matches the full decode's
    np.testing.assert_allclose(b.mean(axis=(0, 1)), a.mean(axis=(0, 1)), atol=1.0)


def test_decode_without_room_to_reduce_is_the_full_decode():
    rgb = _textured_rgb(300, 400)
    stream = mt.ImageStream(np.array([0]), [mt.encode_jpeg(rgb)], 400, 300)
    np.testing.assert_array_equal(stream.decode(0, min_hw=(224, 224)), stream.decode(0))


def test_undecodable_frame_is_named_with_or_without_a_target_size():
    stream = mt.ImageStream(np.array([0]), [np.frombuffer(b"\xff\xd8garbage", np.uint8)], 8, 8)
    for min_hw in (None, (4, 4)):
        with pytest.raises(mt.MarvinFormatError, match="not a decodable JPEG"):
            stream.decode(0, min_hw=min_hw)
