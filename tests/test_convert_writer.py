"""The writer's fast paths keep LeRobot's output: encoder, exact video stats, skipped no-op embedding, zip reads."""

from __future__ import annotations

import numpy as np
import pytest
from test_convert_faults import rewrite_zip  # noqa: I001 - sibling test helper
from test_convert_world import VCODECS, frame_image, write_umi_session

from umibridge.converters.writer import (
    EpisodeVideoEncoder,
    UnitWriteError,
    VideoCheck,
    check_unit_videos,
    file_identity,
    image_stats_from_histogram,
    start_video_check,
)
from umibridge.lerobot_compat import rgb_encoder_config, skip_empty_image_embedding


def _decoded(mp4) -> list[bytes]:
    import av

    with av.open(str(mp4)) as c:
        return [f.to_ndarray(format="rgb24").tobytes() for f in c.decode(video=0)]


def test_histogram_stats_are_exact():
    rng = np.random.default_rng(0)
    frames = rng.integers(20, 230, size=(7, 16, 24, 3), dtype=np.uint8)
    hist = np.stack([np.bincount(frames[..., c].ravel(), minlength=256) for c in range(3)])
    s = image_stats_from_histogram(hist, len(frames))
    px = frames.reshape(-1, 3).astype(np.float64)
    np.testing.assert_array_equal(s["min"], px.min(0))
    np.testing.assert_array_equal(s["max"], px.max(0))
    np.testing.assert_allclose(s["mean"], px.mean(0), rtol=1e-12)
    np.testing.assert_allclose(s["std"], px.std(0), rtol=1e-12)
    for q in (0.01, 0.10, 0.50, 0.90, 0.99):
        np.testing.assert_array_equal(s[f"q{int(q * 100):02d}"], np.quantile(px, q, axis=0, method="inverted_cdf"))
    assert s["count"].tolist() == [7]


@pytest.mark.parametrize("vcodec", VCODECS)
def test_encoder_writes_lerobots_video_and_never_drops_frames(tmp_path, vcodec):
    from lerobot.datasets.video_utils import StreamingVideoEncoder

    frames = [frame_image(64, 64, i, 3) for i in range(40)]
    results = {}
    rgb = rgb_encoder_config(vcodec)
    for name, enc in (("ours", EpisodeVideoEncoder(30, rgb)),
                      ("lerobot", StreamingVideoEncoder(30, rgb_encoder=rgb, drop_on_full=False))):
        (tmp_path / name).mkdir()
        enc.start_episode(["observation.images.head"], tmp_path / name)
        for f in frames:  # ours blocks on a full 8-frame queue instead of dropping: all 40 arrive
            enc.feed_frame("observation.images.head", f)
        results[name] = enc.finish_episode()["observation.images.head"]
    ours, lerobot = _decoded(results["ours"][0]), _decoded(results["lerobot"][0])
    assert len(ours) == len(frames) and ours == lerobot  # same encoder settings, same pixels
    assert results["ours"][1]["count"].tolist() == [len(frames)]


@pytest.mark.parametrize(("n_frames", "hw"), [(150, (16, 24)), (120, (32, 320))])
def test_video_stats_come_from_lerobots_frame_sample(tmp_path, n_frames, hw):
    """What LeRobot's non-streaming ``compute_episode_stats`` samples: ``sample_indices`` frames, and a
    strided copy of frames with a side of 300+ px (``auto_downsample_height_width``); every frame is encoded."""
    from lerobot.datasets.compute_stats import auto_downsample_height_width, sample_indices

    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 256, size=(*hw, 3), dtype=np.uint8) for _ in range(n_frames)]
    enc = EpisodeVideoEncoder(30, rgb_encoder_config("h264"), n_frames=n_frames)
    enc.start_episode(["a"], tmp_path)
    for f in frames:
        enc.feed_frame("a", f)
    mp4, stats = enc.finish_episode()["a"]
    assert len(_decoded(mp4)) == n_frames
    picked = sample_indices(n_frames)
    assert len(picked) < n_frames
    px = np.stack([auto_downsample_height_width(frames[i].transpose(2, 0, 1)) for i in picked])
    px = px.transpose(0, 2, 3, 1).reshape(-1, 3).astype(np.float64)
    if max(hw) >= 300:
        assert px.shape[0] < len(picked) * hw[0] * hw[1]  # strided
    assert stats["count"].tolist() == [len(picked)]
    np.testing.assert_array_equal(stats["min"], px.min(0))
    np.testing.assert_allclose(stats["mean"], px.mean(0), rtol=1e-12)
    np.testing.assert_allclose(stats["std"], px.std(0), rtol=1e-12)
    np.testing.assert_array_equal(stats["q50"], np.quantile(px, 0.5, axis=0, method="inverted_cdf"))


@pytest.mark.parametrize("vcodec", VCODECS)
def test_encoder_cancel_leaves_nothing(tmp_path, vcodec):
    enc = EpisodeVideoEncoder(30, rgb_encoder_config(vcodec))
    enc.start_episode(["a", "b"], tmp_path)
    for i in range(5):
        enc.feed_frame("a", frame_image(64, 64, i, 0))
    enc.cancel_episode()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("vcodec", VCODECS)
@pytest.mark.parametrize("failure", ["size_changes", "folder_gone"])
def test_an_encoder_failure_is_a_unit_write_error_and_leaves_nothing(tmp_path, vcodec, failure):
    import shutil

    from umibridge.converters.writer import UnitWriteError

    enc = EpisodeVideoEncoder(30, rgb_encoder_config(vcodec))
    enc.start_episode(["a"], tmp_path)
    if failure == "size_changes":  # PyAV would rescale the frame to the stream's size without a word
        enc.feed_frame("a", frame_image(64, 64, 0, 0))
        bad = frame_image(32, 64, 1, 0)
    else:  # the encoder cannot open its file
        for folder in tmp_path.iterdir():
            shutil.rmtree(folder)
        bad = frame_image(64, 64, 0, 0)
    with pytest.raises(UnitWriteError, match="encoder of a failed"):  # inline: at once; threaded: at the flush
        enc.feed_frame("a", bad)
        enc.finish_episode()
    enc.cancel_episode()
    assert list(tmp_path.iterdir()) == []


def test_embedding_shortcut_only_skips_tables_without_images():
    import datasets
    import lerobot.datasets.dataset_writer as dataset_writer

    skip_empty_image_embedding()
    plain = datasets.Dataset.from_dict({"x": [1.0, 2.0]})
    assert dataset_writer.embed_images(plain) is plain
    with_images = datasets.Dataset.from_dict({"img": [frame_image(8, 8, 0, 0)]},
                                             features=datasets.Features({"img": datasets.Image()}))
    embedded = dataset_writer.embed_images(with_images)
    assert embedded is not with_images and embedded.with_format("arrow")[:]["img"][0]["bytes"].as_py()


def test_zip_frame_reads_equal_zarr_and_a_missing_chunk_is_rejected(tmp_path):
    import zipfile

    from umibridge import converters
    from umibridge.converters import make_config
    from umibridge.converters.hifi_umi.hifi_umi import FrameChunks, open_replay_buffer
    from umibridge.io import read_jsonl

    write_umi_session(tmp_path / "raw/wipe/s001", (24, 30))
    zp = tmp_path / "raw/wipe/s001/dataset.zarr.zip"
    arr = open_replay_buffer(zp)["data/camera2_rgb"]
    chunks = FrameChunks(zp, arr)
    assert chunks.direct
    with zipfile.ZipFile(zp) as zf:
        got = chunks.read(zf, [0, 5, 53])
    np.testing.assert_array_equal(np.stack(got), np.asarray(arr.oindex[[0, 5, 53]]))

    rewrite_zip(zp, drop_prefix="data/camera2_rgb/4.0.0.0")  # a frame of episode 0 the 30 fps grid keeps
    out = tmp_path / "umi"
    converters.run(make_config("hifi_umi", tmp_path / "raw", out, resolution="32x32", vcodec="h264"))
    assert [(r["episode_id"], r["reason"]) for r in read_jsonl(out / "exclusions.jsonl")] == [
        ("hifi_umi:wipe/s001#0", "image_unreadable")]
    assert [r["episode_id"] for r in read_jsonl(out / "meta/umibridge/episodes.jsonl")] == ["hifi_umi:wipe/s001#1"]


def test_a_sessions_zip_is_opened_once_per_process_and_again_when_it_changes(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    from umibridge.converters.hifi_umi.hifi_umi import FrameChunks, _identity, _shared_zip, open_replay_buffer

    zp = tmp_path / "raw/wipe/s001/dataset.zarr.zip"
    write_umi_session(zp.parent, (24, 30))
    root = open_replay_buffer(zp)
    assert open_replay_buffer(zp) is root and _shared_zip(*_identity(zp)) is _shared_zip(*_identity(zp))
    chunks = FrameChunks(zp, root["data/camera2_rgb"])
    shared = _shared_zip(*_identity(zp))
    with ThreadPoolExecutor(3) as pool:  # the decode threads share one handle
        got = list(pool.map(lambda i: chunks.read(shared, [i])[0], range(54)))
    np.testing.assert_array_equal(np.stack(got), np.asarray(root["data/camera2_rgb"][:54]))

    rewrite_zip(zp, drop_prefix="data/camera2_rgb/4.0.0.0")
    assert open_replay_buffer(zp) is not root and _shared_zip(*_identity(zp)) is not shared


@pytest.mark.parametrize("shape", [(16, 16, 1), (16, 16)])
def test_encoder_refuses_non_rgb_frames(tmp_path, shape):
    from umibridge.converters.writer import UnitWriteError

    enc = EpisodeVideoEncoder(30, rgb_encoder_config("h264"))
    enc.start_episode(["a"], tmp_path)
    with pytest.raises(UnitWriteError, match="uint8"):
        enc.feed_frame("a", np.zeros(shape, np.uint8))
    enc.cancel_episode()


def test_decode_ahead_keeps_frame_order_and_raises_at_the_failing_block():
    import threading

    from umibridge.converters.base import RejectedEpisode
    from umibridge.converters.frames import decode_cameras_ahead

    calls: list[tuple[str, int, int]] = []

    def decode(cam, indices):
        calls.append((cam, indices[0], indices[-1] + 1))
        return [np.full((2, 2, 3), 10 * i + (cam == "b"), np.int32) for i in indices]

    index = {"a": np.arange(37), "b": np.arange(37)}
    frames = list(decode_cameras_ahead(index, decode, block=8))
    assert len(frames) == 37
    assert [int(f["a"][0, 0, 0]) for f in frames] == [10 * i for i in range(37)]
    assert [int(f["b"][0, 0, 0]) for f in frames] == [10 * i + 1 for i in range(37)]
    assert sorted(calls) == sorted((c, s, min(s + 8, 37)) for c in "ab" for s in range(0, 37, 8))

    def failing(cam, indices):
        if cam == "b" and indices[0] == 16:
            raise RejectedEpisode("image_unreadable", "frame 16")
        return decode(cam, indices)

    got = []
    with pytest.raises(RejectedEpisode, match="frame 16"):
        for frame in decode_cameras_ahead(index, failing, block=8):
            got.append(frame)
    assert len(got) == 16  # every frame before the failing block, none after
    assert not [t for t in threading.enumerate() if t.name.startswith("umibridge-decode")]  # pool shut down


def test_task_index_memo_remembers_only_found_tasks():
    from umibridge.lerobot_compat import known_task_index_memo

    tasks: dict[str, int] = {}
    calls = []

    def get_task_index(task):
        calls.append(task)
        return tasks.get(task)

    lookup = known_task_index_memo(get_task_index)
    assert lookup("wipe") is None  # not added yet: asked again next time
    tasks["wipe"] = 3
    assert [lookup("wipe") for _ in range(5)] == [3] * 5 and calls == ["wipe", "wipe"]


def test_a_started_video_check_counts_only_for_the_same_file(tmp_path):
    from concurrent.futures import Future, ThreadPoolExecutor

    key = "observation.images.head"
    enc = EpisodeVideoEncoder(30, rgb_encoder_config("h264"))
    enc.start_episode([key], tmp_path)
    for i in range(12):
        enc.feed_frame(key, frame_image(32, 32, i, 0))
    temp = enc.finish_episode()[key][0]
    started = enc.video_checks
    assert set(started) == {key} and started[key].frames.result() == 12  # decoded in the background
    final = tmp_path / "videos" / key / "chunk-000" / "file-000.mp4"
    final.parent.mkdir(parents=True)
    temp.rename(final)  # what save_episode does: the same file, so its running count is used
    check_unit_videos(tmp_path, 12, started)
    wrong = Future()
    wrong.set_result(11)
    with pytest.raises(UnitWriteError, match="11 video frames for 12 rows"):
        check_unit_videos(tmp_path, 12, {key: VideoCheck(file_identity(final), wrong)})
    final.write_bytes(final.read_bytes()[:-1000])  # rewritten after the check started: decoded again
    with pytest.raises(UnitWriteError):
        check_unit_videos(tmp_path, 12, started)
    with ThreadPoolExecutor(1) as pool:
        assert start_video_check(tmp_path / "absent.mp4", pool) is None  # no file, no early check
