"""The DINOv2 feature stage on tiny LeRobot datasets written by LeRobot itself, with a tiny real Dinov2.

Frame colours encode (episode, frame, camera) so alignment with LeRobot's rows is checkable pixel by
pixel; the encoder is the stock ``transformers.Dinov2Model`` with seeded random weights (hidden 32,
2 layers, 112x112 input -> 8x8 patches of 14).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from umibridge.config import ConfigError, parse_config
from umibridge.executors import ExecutorConfig
from umibridge.features import extract
from umibridge.features.cache import STORE_INDEX, memmap_shard
from umibridge.features.config_features import FeatureConfig, FeatureExecutorConfig
from umibridge.features.encoder import DinoEncoder, EncoderError, Preprocessing
from umibridge.features.extract import get_encoder, plan_shards
from umibridge.features.source import DatasetVideos, FeatureSourceError, decode_episode
from umibridge.features.store import FeatureStore, FeatureStoreError
from umibridge.io import read_json
from umibridge.schema import manipulation_features

REPO = Path(__file__).resolve().parents[1]
FPS = 10
LENGTHS = (12, 9, 15)
CAMERAS = ("head", "left_wrist")
TINY = {"model": "tiny", "image_size": 112, "progress": False, "batch_size": 8, "decode_workers": 2}


def run_stage(datasets: Path, out: Path, **fields) -> dict:
    """The features stage over the datasets folder ``datasets`` into ``out``; ``fields``: other config fields."""
    return extract.run(FeatureConfig(datasets=datasets, out=out, **fields))


def frame_colour(ep: int, i: int, cam: int, bump: int = 0) -> np.ndarray:
    """Flat colour of frame i of episode ep (h264 keeps flat colours within a few levels)."""
    return np.array([30 + 50 * ep + bump, 10 + 12 * i, 60 + 120 * cam], np.uint8)


def make_dataset(root: Path, bump_episode: int | None = None) -> Path:
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(
        repo_id=f"local/{root.name}",
        fps=FPS,
        root=root,
        robot_type="umi",
        use_videos=True,
        rgb_encoder=RGBEncoderConfig(vcodec="h264"),
        features=manipulation_features(resolution=(64, 64), cameras=CAMERAS),
    )
    for ep, n in enumerate(LENGTHS):
        for i in range(n):
            frame = {
                "task": "wipe",
                **{
                    k: np.zeros(s, np.float32)
                    for k, s in (("observation.state", 20), ("observation.ee_pose", 18), ("action", 20))
                },
            }
            for c, cam in enumerate(CAMERAS):
                img = np.empty((64, 64, 3), np.uint8)
                img[:] = frame_colour(ep, i, c, bump=40 if ep == bump_episode else 0)
                img[:8, : 4 + 4 * i] = 255  # a bar whose length is the frame index: frames differ in space too
                frame[f"observation.images.{cam}"] = img
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="session")
def datasets_dir(tmp_path_factory) -> Path:
    torch.set_num_threads(1)
    base = tmp_path_factory.mktemp("feature_datasets")
    make_dataset(base / "hifi_umi")
    return base


@pytest.fixture(scope="session")
def fp32_store(datasets_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("store_fp32")
    run_stage(datasets_dir, out, dtype="fp32", episodes_per_shard=2, **TINY)
    return out


def lerobot_frames(root: Path, camera: str, ep: int) -> np.ndarray:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")
    start = ds.meta.episodes[ep]["dataset_from_index"]
    items = [ds[start + i][f"observation.images.{camera}"] for i in range(LENGTHS[ep])]
    return (torch.stack(items).permute(0, 2, 3, 1) * 255).round().to(torch.uint8).numpy()


def test_decoded_frames_are_lerobot_rows(datasets_dir):
    videos = DatasetVideos.open(datasets_dir / "hifi_umi")
    for cam in CAMERAS:
        for ep in videos.episodes[cam]:
            chunks = list(decode_episode(ep, chunk=5))
            idx = np.concatenate([c[0] for c in chunks])
            ours = np.concatenate([c[1] for c in chunks])
            assert idx.tolist() == list(range(LENGTHS[ep.episode_index]))
            theirs = lerobot_frames(datasets_dir / "hifi_umi", cam, ep.episode_index)
            assert np.abs(ours.astype(int) - theirs.astype(int)).max() <= 1
            # and the colour code says which (episode, frame) it is
            c = CAMERAS.index(cam)
            expect = np.stack([frame_colour(ep.episode_index, i, c) for i in range(len(idx))])
            assert np.abs(ours[:, 40, 40].astype(int) - expect.astype(int)).max() <= 4


def test_features_read_back_equal_direct_encoding(datasets_dir, fp32_store):
    store = FeatureStore.open(fp32_store, offline=True)
    enc = DinoEncoder.load("tiny", preprocessing=Preprocessing(image_size=112))
    assert store.encoder["encoder_id"] == "umibridge/tiny-random-dinov2@seed0"
    assert store.encoder["weights_sha256"] == enc.identity.weights_sha256
    for cam in CAMERAS:
        for ep in range(len(LENGTHS)):
            frames = lerobot_frames(datasets_dir / "hifi_umi", cam, ep)
            cls_direct, grid_direct = enc(frames)
            np.testing.assert_allclose(store.get("hifi_umi", cam, ep, "cls"), cls_direct, atol=2e-4)
            np.testing.assert_allclose(store.get("hifi_umi", cam, ep, "pooled"), grid_direct, atol=2e-4)
            assert store.frame_indices("hifi_umi", cam, ep).tolist() == list(range(LENGTHS[ep]))
    assert "Random weights" in (fp32_store / "README.md").read_text()


def test_shards_are_plain_safetensors(fp32_store):
    from safetensors.numpy import load_file

    index = read_json(fp32_store / STORE_INDEX)
    shard = fp32_store / index["shards"][0]["path"]
    plain = load_file(str(shard))
    mapped = memmap_shard(shard)
    assert set(plain) == {"frame_index", "episode_index", "cls", "pooled"}
    for name in plain:
        np.testing.assert_array_equal(plain[name], mapped[name])
    assert plain["pooled"].shape == (LENGTHS[0] + LENGTHS[1], 8, 8, 32)


@pytest.mark.parametrize(
    ("pool", "keep_fps", "dtype", "side"),
    [("4x4", 5.0, "fp16", 4), ("2x2", 10.0, "bf16", 2), ("cls", 2.0, "fp16", None)],
)
def test_pooling_and_stride_shapes(datasets_dir, fp32_store, tmp_path, pool, keep_fps, dtype, side):
    run_stage(datasets_dir, tmp_path, cameras=["head"], pool=pool, keep_fps=keep_fps, dtype=dtype, **TINY)
    store = FeatureStore.open(tmp_path)
    ref = FeatureStore.open(fp32_store)
    stride = int(FPS / keep_fps)
    assert store.fps("hifi_umi", "head") == keep_fps and store.cameras("hifi_umi") == ["head"]
    for ep, n in enumerate(LENGTHS):
        rows = -(-n // stride)  # ceil(length / stride), the documented row count
        assert store.frame_indices("hifi_umi", "head", ep).tolist() == list(range(0, n, stride))
        cls_tok = store.get("hifi_umi", "head", ep, "cls")
        assert cls_tok.shape == (rows, 32)
        ref_cls = ref.get("hifi_umi", "head", ep, "cls")[::stride]
        np.testing.assert_allclose(cls_tok.astype(np.float32), ref_cls, rtol=2e-2, atol=2e-2)  # fp16/bf16 rounding
        if side is None:
            with pytest.raises(FeatureStoreError, match="CLS tokens only"):
                store.get("hifi_umi", "head", ep, "pooled")
        else:
            pooled = store.get("hifi_umi", "head", ep, "pooled")
            assert pooled.shape == (rows, side, side, 32)
            full = ref.get("hifi_umi", "head", ep, "pooled")[::stride]
            k = 8 // side
            expect = full.reshape(rows, side, k, side, k, 32).mean(axis=(2, 4))
            np.testing.assert_allclose(pooled.astype(np.float32), expect, rtol=2e-2, atol=2e-2)


def test_cache_keys_change_exactly_when_an_input_changes(datasets_dir, tmp_path):
    def keys(**over):
        cfg = FeatureConfig(
            datasets=over.pop("datasets", datasets_dir), out=tmp_path / "plan", episodes_per_shard=1, **{**TINY, **over}
        )
        return {(p.camera, p.key.episodes): p.key.digest() for p in plan_shards(cfg, get_encoder(cfg))}

    base = keys()
    assert len(base) == len(LENGTHS) * len(CAMERAS)
    assert keys(batch_size=3, decode_workers=1, queue_batches=1, executor=ExecutorConfig(workers=2)) == base  # speed
    for change in (
        {"seed": 1},
        {"pool": "4x4"},
        {"dtype": "bf16"},
        {"keep_fps": 5.0},
        {"image_size": 56},
        {"resize": "processor"},
        {"precision": "bf16"},
    ):
        changed = keys(**change)
        assert all(changed[k] != base[k] for k in base), change
    # the same dataset with episode 1 re-recorded: only episode 1's shards change
    other = tmp_path / "other"
    make_dataset(other / "hifi_umi", bump_episode=1)
    changed = keys(datasets=other)
    assert {k for k in base if changed[k] != base[k]} == {(c, (1, 1)) for c in CAMERAS}


def test_checksum_failure_triggers_rebuild(datasets_dir, tmp_path):
    first = run_stage(datasets_dir, tmp_path, episodes_per_shard=1, **TINY)
    assert first["shards_computed"] == 6
    index = read_json(tmp_path / STORE_INDEX)
    corrupt, truncate = (tmp_path / s["path"] for s in index["shards"][:2])
    data = bytearray(corrupt.read_bytes())
    data[-3] ^= 0xFF
    corrupt.write_bytes(bytes(data))
    with open(truncate, "r+b") as f:
        f.truncate(truncate.stat().st_size - 100)
    assert FeatureStore.open(tmp_path).verify() == [s["path"] for s in index["shards"][:2]]
    again = run_stage(datasets_dir, tmp_path, episodes_per_shard=1, **TINY)
    assert (again["shards_computed"], again["shards_skipped"]) == (2, 4)
    assert FeatureStore.open(tmp_path).verify() == []
    assert read_json(tmp_path / STORE_INDEX)["shards"] == index["shards"]  # bit-identical rebuild


def test_resume_after_sigkill(datasets_dir, tmp_path):
    # The child SIGKILLs itself in the middle of writing its 3rd shard (a real kill, no cleanup runs).
    script = textwrap.dedent(f"""
        import os, signal, torch
        torch.set_num_threads(1)
        from pathlib import Path
        from umibridge.features import cache, extract
        from umibridge.features.config_features import FeatureConfig, FeatureExecutorConfig
        calls = {{"n": 0}}
        real = cache.ShardWriter.write_rows
        def write_rows(self, name, row_start, array):
            calls["n"] += 1
            if calls["n"] == 6 + 6 + 5:  # shards 1-2 take 6 writes each; die in shard 3 after one batch
                os.kill(os.getpid(), signal.SIGKILL)
            real(self, name, row_start, array)
        cache.ShardWriter.write_rows = write_rows
        extract.run(FeatureConfig(datasets=Path({str(datasets_dir)!r}), out=Path({str(tmp_path)!r}),
                                  episodes_per_shard=1, **{TINY!r}))
    """)
    log = tmp_path.parent / f"{tmp_path.name}.log"  # a file, not a pipe: helper processes may outlive the kill
    with open(log, "w") as f:
        # Own session: datatrove's multiprocess Manager server survives its parent's SIGKILL; reap it by group.
        child = subprocess.Popen(
            [sys.executable, "-c", script],
            cwd=REPO,
            stdout=f,
            stderr=subprocess.STDOUT,
            env={**os.environ, "HF_HUB_OFFLINE": "1"},
            start_new_session=True,
        )
        try:
            returncode = child.wait(timeout=120)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(child.pid, signal.SIGKILL)
    assert returncode == -signal.SIGKILL, log.read_text()[-3000:]
    assert not (tmp_path / STORE_INDEX).exists()
    assert list(tmp_path.rglob("*.partial"))  # the killed shard's half-written file
    done = run_stage(datasets_dir, tmp_path, episodes_per_shard=1, **TINY)
    assert (done["shards_skipped"], done["shards_computed"]) == (2, 4)
    assert not list(tmp_path.rglob("*.partial"))
    store = FeatureStore.open(tmp_path)
    assert store.verify() == [] and store.episodes("hifi_umi", "left_wrist") == [0, 1, 2]
    assert run_stage(datasets_dir, tmp_path, episodes_per_shard=1, **TINY)["shards_computed"] == 0


def test_pairs_and_sampler_map_to_lerobot_rows(fp32_store):
    store = FeatureStore.open(fp32_store)
    full = store.get("hifi_umi", "head", 2, "pooled")
    a, b = store.pair("hifi_umi", "head", 2, t=3, delta_s=0.5)
    np.testing.assert_array_equal(a, full[3])
    np.testing.assert_array_equal(b, full[8])
    with pytest.raises(FeatureStoreError, match="leaves"):
        store.pair("hifi_umi", "head", 1, t=5, delta_s=0.5)
    with pytest.raises(FeatureStoreError, match="whole number"):
        store.pair("hifi_umi", "head", 1, t=0, delta_s=0.25)
    batch = store.sample_pairs(64, delta_s=0.5, kind="cls", rng=np.random.default_rng(0))
    assert batch.first.shape == batch.second.shape == (64, 32)
    assert set(batch.sources) == {("hifi_umi", c) for c in CAMERAS}
    for i in range(64):
        d, c = batch.sources[batch.source[i]]
        cls_tok = store.get(d, c, int(batch.episode_index[i]), "cls")
        t = int(batch.frame_index[i])
        assert t + batch.offset[i] < LENGTHS[batch.episode_index[i]]
        np.testing.assert_array_equal(batch.first[i], cls_tok[t])
        np.testing.assert_array_equal(batch.second[i], cls_tok[t + 5])


def test_cli_prints_the_figures(datasets_dir, tmp_path, capsys):
    from umibridge.cli import main

    argv = [
        "features",
        "--dataset",
        str(datasets_dir / "hifi_umi"),
        "--out",
        str(tmp_path / "f"),
        "--model",
        "tiny",
        "--image_size",
        "112",
        "--pool",
        "4x4",
        "--cameras",
        "[head]",
        "--offline",
        "true",
        "--progress",
        "false",
    ]
    assert main(argv) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["frames"] == sum(LENGTHS) and figures["shards"] == 1
    assert figures["stages"]["model_frames_per_s"] > 0
    index = read_json(tmp_path / "f" / STORE_INDEX)
    assert index["pooled_shape"] == [4, 4, 32] and index["random_weights"] is True
    assert index["bytes_per_frame"] > (16 + 1) * 32 * 2
    assert "hifi_umi" in (tmp_path / "f" / "README.md").read_text()


def test_bad_settings_are_named_errors(datasets_dir, tmp_path):
    with pytest.raises(ConfigError, match="pool"):
        FeatureConfig(datasets=datasets_dir, pool="3x4")
    with pytest.raises(ConfigError, match="dtype"):
        FeatureConfig(datasets=datasets_dir, dtype="int8")
    with pytest.raises(ConfigError, match="--datasets"):
        FeatureConfig()
    with pytest.raises(ConfigError, match="--executor.partition"):
        FeatureConfig(datasets=datasets_dir, executor=FeatureExecutorConfig(kind="slurm"))
    # one nested flag keeps the stage's other executor defaults
    argv = ["--datasets", str(datasets_dir), "--executor.workers", "3"]
    nested = parse_config(FeatureConfig, argv, prog="umibridge features").executor
    assert (nested.workers, nested.cpus_per_task, nested.gpus_per_task, nested.time) == (3, 8, 1, "04:00:00")
    with pytest.raises(EncoderError, match="does not divide"):
        run_stage(datasets_dir, tmp_path, pool="3x3", **TINY)
    with pytest.raises(FeatureSourceError, match="divide the dataset fps"):
        run_stage(datasets_dir, tmp_path, keep_fps=3.0, **TINY)
    with pytest.raises(FeatureSourceError, match="not a LeRobot dataset"):
        DatasetVideos.open(tmp_path)
    bad = tmp_path / "copy"
    shutil.copytree(datasets_dir / "hifi_umi", bad / "hifi_umi")
    video = next((bad / "hifi_umi" / "videos").rglob("*.mp4"))
    video.unlink()
    with pytest.raises(FeatureSourceError, match="missing video"):
        run_stage(bad, tmp_path / "o", **TINY)
