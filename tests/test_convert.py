"""Converters on a tiny raw world: LeRobot loads the output, values match the ground truth."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_convert_world import CONVERT_RES as RES
from test_convert_world import KIN_CFG  # noqa: I001 - sibling test helpers

from umibridge import converters
from umibridge.converters import ConvertExecutorConfig, get_converter, make_config, open_dataset
from umibridge.converters.validate import validate_dataset
from umibridge.geometry import (
    geodesic_distance_np,
    interpolate_poses,
    pose9d_to_pose,
    pose_inv,
    relative_to_previous,
    unpack_arm,
)
from umibridge.io import read_json, read_jsonl

ROT_TOL_DEG = 0.05  # float32 storage of rot6d: ~1e-7 rad per element, far below this
POS_TOL_MM = 0.05


def columns(path: Path) -> dict[str, np.ndarray]:
    import pyarrow.parquet as pq

    t = pq.read_table(sorted((path / "data").rglob("*.parquet"))[0])
    return {c: np.asarray(t.column(c).to_pylist()) for c in t.column_names}


def assert_poses_close(T_got, T_true):
    pos_mm = np.abs(T_got[..., :3, 3] - T_true[..., :3, 3]).max() * 1000
    rot_deg = np.rad2deg(geodesic_distance_np(T_got[..., :3, :3], T_true[..., :3, :3]).max())
    assert pos_mm < POS_TOL_MM, pos_mm
    assert rot_deg < ROT_TOL_DEG, rot_deg


@pytest.mark.parametrize("name", ["egodex", "hifi_umi", "marvin"])
def test_output_loads_with_lerobot_and_validates(converted_world, name):
    if name == "marvin" and not KIN_CFG.is_file():
        pytest.skip("Marvin kinematics config absent")
    path = converted_world["datasets"] / name
    ds = open_dataset(path)
    n_true = len(converted_world["truth"][name])
    assert ds.num_episodes == n_true
    item = ds[len(ds) - 1]
    assert item["observation.images.head"].shape == (3, 64, 64)
    assert validate_dataset(path) == []
    ids = [r["episode_id"] for r in read_jsonl(path / "meta/umibridge/episodes.jsonl")]
    assert ids == sorted(converted_world["truth"][name])
    assert (path / "README.md").read_text().count("| `observation.images.head` |") == 1
    assert read_jsonl(path / "exclusions.jsonl") == []


def test_egodex_has_no_action_and_keeps_hand_poses_in_camera_frame(converted_world):
    path = converted_world["datasets"] / "egodex"
    info = json.loads((path / "meta/info.json").read_text())
    assert "action" not in info["features"]
    assert info["fps"] == 30
    cols = columns(path)
    recs = read_jsonl(path / "meta/umibridge/episodes.jsonl")
    for rec in recs:
        tf = converted_world["truth"]["egodex"][rec["episode_id"]]["transforms"]
        rows = cols["episode_index"] == rec["episode_index"]
        assert rows.sum() == rec["n_frames"] == 20
        T_cam = tf["camera"].astype(np.float64)
        for a, hand in enumerate(("leftHand", "rightHand")):
            truth = pose_inv(T_cam) @ tf[hand].astype(np.float64)
            assert_poses_close(pose9d_to_pose(cols["observation.hand_pose"][rows][:, 9 * a: 9 * a + 9]), truth)
        cam = pose9d_to_pose(cols["observation.camera_pose"][rows])
        assert_poses_close(cam, pose_inv(T_cam[0])[None] @ T_cam)
        assert rec["operator"] == "op01" and rec["scene"] == "scene01" and rec["session"] == "s001"
        assert rec["task"] == "pick the cup up"  # reversible, which_llm_description = "2"
        assert rec["confidence_present"] is True
    np.testing.assert_allclose(cols["observation.hand_confidence"], 0.9, atol=1e-6)


def _check_manipulation(cols, rows, T_true: dict, g_true: dict):
    """state / action / ee_pose of one episode against absolute truth poses (left first)."""
    for a, arm in enumerate(("left", "right")):
        ee = pose9d_to_pose(cols["observation.ee_pose"][rows][:, 9 * a: 9 * a + 9])
        assert_poses_close(ee, T_true[arm])
        T_rel, g = unpack_arm(cols["observation.state"][rows][:, 10 * a: 10 * a + 10])
        assert_poses_close(T_rel, relative_to_previous(T_true[arm]))
        np.testing.assert_allclose(g, g_true[arm], atol=1e-5)
        A_rel, ga = unpack_arm(cols["action"][rows][:, 10 * a: 10 * a + 10])
        assert_poses_close(A_rel[:-1], pose_inv(T_true[arm][:-1]) @ T_true[arm][1:])
        assert_poses_close(A_rel[-1:], np.eye(4)[None])
        np.testing.assert_allclose(ga, np.r_[g_true[arm][1:], g_true[arm][-1]], atol=1e-5)


def test_hifi_umi_resampled_to_30fps_matches_truth(converted_world):
    path = converted_world["datasets"] / "hifi_umi"
    cols = columns(path)
    for rec in read_jsonl(path / "meta/umibridge/episodes.jsonl"):
        e = converted_world["truth"]["hifi_umi"][rec["episode_id"]]
        t_out = np.arange(rec["n_frames"]) / 30.0
        assert t_out[-1] <= e["t"][-1] < t_out[-1] + 1 / 30
        rows = cols["episode_index"] == rec["episode_index"]
        T = {arm: interpolate_poses(e["t"], e["T"][arm], t_out) for arm in ("left", "right")}
        g = {arm: np.interp(t_out, e["t"], e["g"][arm]) for arm in ("left", "right")}
        _check_manipulation(cols, rows, T, g)
        assert rec["task"] == "wipe the stain" and rec["operator"] == "op01"
        assert rec["take"] == f"take{rec['episode_in_file']:03d}"


def test_marvin_fk_in_si_matches_truth(converted_world):
    if not KIN_CFG.is_file():
        pytest.skip("Marvin kinematics config absent")
    from umibridge.robots.marvin.kinematics import MarvinKinematics

    kin = MarvinKinematics(KIN_CFG)
    path = converted_world["datasets"] / "marvin"
    cols = columns(path)
    for rec in read_jsonl(path / "meta/umibridge/episodes.jsonl"):
        tr = converted_world["truth"]["marvin"][rec["episode_id"]]
        t = tr["head_ns"] / 1e9
        q = np.stack([np.interp(t, tr["arm_ns"] / 1e9, tr["qpos"][:, j]) for j in range(14)], -1)
        T = {arm: kin.fk_batch(arm, np.deg2rad(q[:, 7 * a: 7 * a + 7])) for a, arm in enumerate(("left", "right"))}
        g = {arm: np.interp(t, tr["g_ns"] / 1e9, tr["width"][:, a]) / 1000 for a, arm in enumerate(("left", "right"))}
        rows = cols["episode_index"] == rec["episode_index"]
        assert rows.sum() == len(t) == rec["n_frames"]
        _check_manipulation(cols, rows, T, g)
        assert rec["task_name"] == "towel_folding" and rec["success"] is True


def test_rerun_is_a_no_op_and_config_change_invalidates_only_that_source(converted_world, tmp_path):
    raw, out = tmp_path / "raw", tmp_path / "ds"
    shutil.copytree(converted_world["raw"] / "egodex", raw / "egodex")
    shutil.copytree(converted_world["raw"] / "hifi_umi", raw / "hifi_umi")
    kw = {"resolution": RES, "vcodec": "h264", "keep_units": True}  # kept: a change re-converts its unit only
    converters.run(make_config("egodex", raw / "egodex", out / "egodex", **kw))
    units = sorted((out / ".egodex.staging" / "units").iterdir())
    before = {u.name: (u / "manifest.json").stat().st_mtime_ns for u in units}
    info_before = (out / "egodex/meta/info.json").read_bytes()
    converters.run(make_config("egodex", raw / "egodex", out / "egodex", **kw))
    assert {u.name: (u / "manifest.json").stat().st_mtime_ns for u in units} == before
    assert (out / "egodex/meta/info.json").read_bytes() == info_before
    # one changed input rebuilds exactly its unit
    clip = raw / "egodex/part1/pick_place/1.hdf5"
    import h5py

    with h5py.File(clip, "a") as f:
        f.attrs["llm_description2"] = "lift the cup"
    converters.run(make_config("egodex", raw / "egodex", out / "egodex", **kw))
    after = {u.name: (u / "manifest.json").stat().st_mtime_ns for u in units}
    changed = [k for k in before if after[k] != before[k]]
    assert len(changed) == 1 and "pick_place_1" in changed[0]
    recs = read_jsonl(out / "egodex/meta/umibridge/episodes.jsonl")
    assert recs[1]["task"] == "lift the cup"
    # a changed content config (fps) invalidates every unit of the source
    converters.run(make_config("egodex", raw / "egodex", out / "egodex", **kw, fps=15))
    final = {u.name: (u / "manifest.json").stat().st_mtime_ns for u in units}
    assert all(final[k] != after[k] for k in after)
    assert json.loads((out / "egodex/meta/info.json").read_text())["fps"] == 15
    assert validate_dataset(out / "egodex") == []


def test_unchanged_inputs_are_not_hashed_again(converted_world, tmp_path, monkeypatch):
    from umibridge.converters import pipeline

    raw, out = tmp_path / "raw", tmp_path / "ds"
    shutil.copytree(converted_world["raw"] / "egodex", raw / "egodex")
    converters.run(make_config("egodex", raw / "egodex", out / "egodex", resolution=RES, vcodec="h264"))
    pipeline._file_sha256.cache_clear()  # a fresh process: nothing cached in memory

    def no_rehash(*args):
        raise AssertionError("an unchanged input was hashed again")

    monkeypatch.setattr(pipeline, "input_sha256", no_rehash)
    info_before = (out / "egodex/meta/info.json").read_bytes()
    converters.run(make_config("egodex", raw / "egodex", out / "egodex", resolution=RES, vcodec="h264"))
    assert (out / "egodex/meta/info.json").read_bytes() == info_before


@pytest.mark.parametrize("src_hw,out_hw", [((360, 640), (224, 224)), ((54, 96), (64, 64)), ((200, 120), (96, 128)),
                                           ((64, 64), (64, 64))])
def test_video_frames_are_scaled_then_cropped_like_resize_frame(src_hw, out_hw):
    """Scaling in YUV then cropping keeps resize_frame's crop policy and colours (smooth image, measured:
    mean error <= 0.99 levels, largest 5, over these four shapes)."""
    import av

    from umibridge.converters.frames import resize_frame, video_frame_to_rgb

    h, w = src_hw
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    rgb = (np.stack([np.sin(3 * xx), np.cos(2 * yy), np.sin(2 * (xx + yy))], -1) * 100 + 128).astype(np.uint8)
    frame = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format="yuv420p")  # as decoded from mp4
    got, want = video_frame_to_rgb(frame, out_hw), resize_frame(frame.to_ndarray(format="rgb24"), out_hw)
    assert got.shape == (*out_hw, 3) and got.dtype == np.uint8 and got.flags.c_contiguous
    diff = got.astype(int) - want
    assert np.abs(diff.reshape(-1, 3).mean(0)).max() < 1.0 and np.abs(diff).mean() < 1.2 and np.abs(diff).max() <= 6


@pytest.mark.parametrize("src_hw, scale", [((720, 1280), 2), ((200, 300), 1)])
def test_marvin_cameras_decode_at_the_coarsest_jpeg_scale_that_covers_the_output(src_hw, scale):
    """A 1280x720 camera for a 224x224 output decodes at 640x360, and the frames keep resize_frame's policy."""
    from types import SimpleNamespace

    from umibridge.converters.frames import resize_frame
    from umibridge.converters.marvin.marvin import _frames
    from umibridge.formats.marvin_teleop import ImageStream, encode_jpeg

    h, w = src_hw
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    rgb = (np.stack([np.sin(9 * xx), np.cos(7 * yy), np.sin(5 * (xx + yy))], -1) * 100 + 128).astype(np.uint8)
    stream = ImageStream(np.arange(3), [encode_jpeg(np.roll(rgb, 5 * i, axis=1)) for i in range(3)], w, h)
    assert stream.decode(0, min_hw=(224, 224)).shape == (h // scale, w // scale, 3)
    frames = list(_frames(SimpleNamespace(images={"head": stream}), {"head": np.array([0, 1, 2, 2])}, (224, 224)))
    assert len(frames) == 4
    for i, frame in zip([0, 1, 2, 2], frames, strict=True):
        (img,) = frame.values()
        assert img.shape == (224, 224, 3)
        np.testing.assert_array_equal(img, resize_frame(stream.decode(i, min_hw=(224, 224)), (224, 224)))
        full = resize_frame(stream.decode(i), (224, 224)).astype(float)
        assert 10 * np.log10(255**2 / max(np.mean((img - full) ** 2), 1e-12)) > 40  # PSNR against full size


@pytest.mark.parametrize(("overrides", "expected"), [
    ({}, None),  # one local worker: the codec's own default (every core)
    ({"executor": ConvertExecutorConfig(workers=2)}, "cores // 2"),
    ({"executor": ConvertExecutorConfig(workers=64)}, 1),  # never below one thread
    ({"executor": ConvertExecutorConfig(workers=2), "encoder_threads": 3}, 3),  # an explicit setting wins
    ({"executor": ConvertExecutorConfig(kind="slurm", workers=8, cpus_per_task=6)}, 6),
])
def test_encoders_share_the_cores_between_workers(tmp_path, overrides, expected):
    import os

    from umibridge.converters.pipeline import default_encoder_threads, source_config_hash

    cfg = make_config("egodex", tmp_path, tmp_path / "out", **overrides)
    if expected == "cores // 2":
        expected = max(1, len(os.sched_getaffinity(0)) // 2)
    assert default_encoder_threads(cfg) == expected
    # the threads change the bitstream: units stay valid exactly while the threads they get are the same
    conv = get_converter("egodex")
    same = make_config("egodex", tmp_path, tmp_path / "o", encoder_threads=expected)
    assert source_config_hash(conv, cfg) == source_config_hash(conv, same)
    other = make_config("egodex", tmp_path, tmp_path / "o", encoder_threads=(expected or 0) + 1)
    assert source_config_hash(conv, cfg) != source_config_hash(conv, other)


def test_each_unit_video_decodes_once_and_the_assembly_only_counts_packets(converted_world, tmp_path, monkeypatch):
    from umibridge.converters import validate, writer

    raw, out = tmp_path / "raw", tmp_path / "ds" / "egodex"
    shutil.copytree(converted_world["raw"] / "egodex", raw / "egodex")
    calls: list[tuple[str, bool]] = []
    real_times = validate.container_frame_times  # what the unit check and the assembly's validation read

    def times(container, decode, threads):
        calls.append((container.name, decode))
        return real_times(container, decode, threads)

    monkeypatch.setattr(validate, "container_frame_times", times)  # the assembly's validation
    monkeypatch.setattr(writer, "container_frame_times", times)  # the unit check
    kw = {"resolution": RES, "vcodec": "h264", "keep_units": True}  # kept: a new episode converts only itself
    converters.run(make_config("egodex", raw / "egodex", out, **kw))
    decoded = sorted(p for p, d in calls if d)
    units = out.with_name(".egodex.staging") / "units"
    n_units = len(list(units.iterdir()))
    assert len(decoded) == len(set(decoded)) == n_units  # one camera: every unit's mp4, once, all in units/
    assert all(str(units) in p for p in decoded)
    assert all(read_json(u / "manifest.json")["video_check"] == "decoded" for u in units.iterdir())
    # a new episode: only its unit decodes; the assembly of the grown dataset counts packets
    src = raw / "egodex/part1/pick_place"
    shutil.copy(src / "0.hdf5", src / "9.hdf5")
    shutil.copy(src / "0.mp4", src / "9.mp4")
    calls.clear()
    converters.run(make_config("egodex", raw / "egodex", out, **kw))
    decoded = [p for p, d in calls if d]
    assert len(decoded) == 1 and "pick_place_9" in decoded[0]
    assert validate_dataset(out) == []  # the full decode, as `umibridge validate` runs it


def test_a_one_worker_run_never_waits_for_other_threads(converted_world, tmp_path, monkeypatch):
    """One worker runs in-process: the fork-safety probe, which waits up to 1 s for threads, is not called."""
    import threading

    from umibridge.converters import pipeline

    def probe():
        raise AssertionError("the start-method probe ran for a one-worker conversion")

    monkeypatch.setattr(pipeline, "cpu_start_method", probe)
    stop = threading.Event()
    other = threading.Thread(target=stop.wait, name="notebook-kernel-thread", daemon=True)
    other.start()
    try:
        fig = converters.run(make_config("egodex", converted_world["raw"] / "egodex", tmp_path / "egodex",
                                         resolution=RES, vcodec="h264", executor=ConvertExecutorConfig(workers=1)))
    finally:
        stop.set()
        other.join()
    assert fig["episodes"] > 0 and fig["rejections"] == 0


def test_a_unit_without_decoded_videos_is_never_committed_and_old_units_are_rebuilt(converted_world, tmp_path,
                                                                                  monkeypatch):
    from umibridge.converters import pipeline
    from umibridge.converters.writer import UnitWriteError

    raw, out = tmp_path / "raw", tmp_path / "ds" / "egodex"
    shutil.copytree(converted_world["raw"] / "egodex", raw / "egodex")
    real_write = pipeline.write_episode_dataset

    def write_then_truncate(episode, root, **kwargs):
        n = real_write(episode, root, **kwargs)
        mp4 = next((root / "videos").rglob("*.mp4"))
        mp4.write_bytes(mp4.read_bytes()[: mp4.stat().st_size // 2])  # a crash of the encoder's own output
        return n

    monkeypatch.setattr(pipeline, "write_episode_dataset", write_then_truncate)
    with pytest.raises(UnitWriteError):
        converters.run(make_config("egodex", raw / "egodex", out, resolution=RES, vcodec="h264"))
    units = out.with_name(".egodex.staging") / "units"
    assert [p.name for p in units.iterdir() if not p.name.endswith(".partial")] == []
    monkeypatch.setattr(pipeline, "write_episode_dataset", real_write)
    converters.run(make_config("egodex", raw / "egodex", out, resolution=RES, vcodec="h264"))
    assert validate_dataset(out) == []
    # a unit committed before its videos were decoded (an older umibridge) is built again
    unit = sorted(units.iterdir())[0]
    manifest = read_json(unit / "manifest.json")
    del manifest["video_check"]
    (unit / "manifest.json").write_text(json.dumps(manifest))
    before = {u.name: (u / "manifest.json").stat().st_mtime_ns for u in units.iterdir()}
    converters.run(make_config("egodex", raw / "egodex", out, resolution=RES, vcodec="h264"))
    after = {u.name: (u / "manifest.json").stat().st_mtime_ns for u in units.iterdir()}
    assert [k for k in before if before[k] != after[k]] == [unit.name]
    assert read_json(unit / "manifest.json")["video_check"] == "decoded"


def test_units_written_under_another_lerobot_release_are_reconverted_never_merged(converted_world, tmp_path,
                                                                                 monkeypatch):
    """The LeRobot release is in each unit's config hash and in the build record: a unit that LeRobot 0.7.1
    wrote is not reused by a run under another release (its parquet and codec settings may differ)."""
    from umibridge.converters import pipeline

    raw, out = tmp_path / "raw", tmp_path / "ds"
    shutil.copytree(converted_world["raw"] / "egodex", raw / "egodex")
    kw = {"resolution": RES, "vcodec": "h264", "keep_units": True}
    converters.run(make_config("egodex", raw / "egodex", out / "egodex", **kw))
    units = sorted((out / ".egodex.staging" / "units").iterdir())
    first = {u.name: json.loads((u / "manifest.json").read_text()) for u in units}
    assert {m["lerobot_version"] for m in first.values()} == {pipeline.installed_lerobot_version()}
    monkeypatch.setattr(pipeline, "installed_lerobot_version", lambda: "0.7.99")
    converters.run(make_config("egodex", raw / "egodex", out / "egodex", **kw))
    second = {u.name: json.loads((u / "manifest.json").read_text()) for u in units}
    assert all(second[k]["config_hash"] != first[k]["config_hash"] for k in first)
    assert {m["lerobot_version"] for m in second.values()} == {"0.7.99"}
    build = json.loads((out / "egodex" / pipeline.BUILD_RECORD).read_text())
    assert build["lerobot_version"] == "0.7.99"
    assert validate_dataset(out / "egodex") == []


def test_the_episode_bar_counts_committed_units_only(tmp_path):
    import io

    from umibridge.converters.base import EpisodeRef
    from umibridge.converters.pipeline import EpisodeProgress, unit_dir

    cfg = make_config("egodex", tmp_path / "raw", tmp_path / "out")
    refs = [EpisodeRef(episode_id=f"ep_{i}", source_file=f"{i}.hdf5", input_files=(f"{i}.hdf5",)) for i in range(3)]
    stale = unit_dir(cfg, "ep_0") / "manifest.json"  # a unit of an earlier run: replaced, not yet counted
    stale.parent.mkdir(parents=True)
    stale.write_text("{}")
    sink = io.StringIO()
    with EpisodeProgress(cfg, refs, desc="convert egodex", interval=3600, disable=False, file=sink) as bar:
        assert bar.poll() == 0
        for i in (0, 1):  # committed the way PartialPath does: a new folder renamed in
            tmp = unit_dir(cfg, f"ep_{i}").with_name(f"ep_{i}.partial")
            tmp.mkdir()
            (tmp / "manifest.json").write_text("{}")
            shutil.rmtree(unit_dir(cfg, f"ep_{i}"), ignore_errors=True)
            tmp.rename(unit_dir(cfg, f"ep_{i}"))
        assert bar.poll() == 2 and bar.poll() == 2  # each unit counted once
    assert "convert egodex" in sink.getvalue() and "2/3" in sink.getvalue()
    quiet = EpisodeProgress(cfg, refs)  # stderr is no terminal under pytest: no bar, no thread
    with quiet:
        assert quiet.bar.disable and quiet._thread is None


def test_a_two_worker_run_draws_one_bar_in_the_launcher(converted_world, tmp_path, monkeypatch):
    """The bar's thread runs while the executor forks its workers; the workers draw no bar of their own."""
    import io

    from umibridge.converters import pipeline

    sink = io.StringIO()

    class Shown(pipeline.EpisodeProgress):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **{**kwargs, "disable": False, "file": sink, "interval": 0.01})

    monkeypatch.setattr(pipeline, "EpisodeProgress", Shown)
    fig = converters.run(make_config("egodex", converted_world["raw"] / "egodex", tmp_path / "egodex",
                                     resolution=RES, vcodec="h264", executor=ConvertExecutorConfig(workers=2)))
    n = fig["episodes"] + fig["rejections"]
    assert n > 1 and "convert egodex: 100%" in sink.getvalue() and f"{n}/{n}" in sink.getvalue()
