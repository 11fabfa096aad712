"""The frame store: cameras decoded once at the policy's size, read back bit for bit as the policy would see them."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.transforms import ImageTransformsConfig
from safetensors.torch import load_file

from umibridge.config import ConfigError
from umibridge.policy import train
from umibridge.policy.config_policy import PolicySpec, PolicyTrainConfig
from umibridge.policy.data import MixtureConfig, Stage2Dataset
from umibridge.policy.frame_store import MANIFEST, FrameStore, FrameStoreError, PolicyImageResize
from umibridge.policy.regularizer import RegularizerConfig

RESIZES = {"smolvla": PolicyImageResize("smolvla", 64, 64), "pi05": PolicyImageResize("pi05", 28, 28)}


def robot_only(world) -> MixtureConfig:
    return MixtureConfig(datasets=world["datasets"], umi_weight=0.0)


@pytest.mark.parametrize("convention", sorted(RESIZES))
def test_stored_frames_are_the_decoded_frames_after_the_policy_resize(policy_world, tmp_path, convention):
    resize = RESIZES[convention]
    decoded = Stage2Dataset(robot_only(policy_world))
    stored = Stage2Dataset(robot_only(policy_world), frame_store=tmp_path, image_resize=resize)
    cameras = decoded.datasets["robot"].meta.video_keys
    for index in (0, 7, len(decoded) - 1):
        a, b = decoded[index], stored[index]
        assert a.keys() == b.keys()
        for key in a:
            if key in cameras:  # the policy's own resize of a batch of one, to the bit
                assert b[key].shape == (3, resize.height, resize.width) and b[key].dtype == torch.float32
                assert torch.equal(resize(a[key][None])[0], b[key])
            else:
                assert a[key] == b[key] if isinstance(a[key], str) else torch.equal(a[key], b[key])
    store = stored.frame_stores["robot"]
    manifest = json.loads((store.folder / MANIFEST).read_text())
    assert manifest["episodes"] == stored.domains[0].episodes and manifest["cameras"] == list(cameras)
    assert manifest["resize"] == {"convention": convention, "height": resize.height, "width": resize.width}
    # a pickled copy (a DataLoader worker under spawn) maps the files itself and reads the same item
    assert torch.equal(pickle.loads(pickle.dumps(stored))[7][cameras[0]], stored[7][cameras[0]])


def run_config(world, out: Path, policy_type: str, **kw) -> PolicyTrainConfig:
    """Two Naive Co-training updates of batch 2 (the store does not touch the regularizer's inputs)."""
    data = MixtureConfig(datasets=world["datasets"], features=world["features"], filter=world["filter"],
                         feature_kind="cls")
    return PolicyTrainConfig(out=out, policy=PolicySpec(type=policy_type), data=data, steps=2, batch_size=2,
                             save_every=1, progress=False, device="cpu",
                             regularizer=RegularizerConfig(enabled=False), **kw)


@pytest.mark.parametrize("policy_type", ["smolvla", "pi05"])
def test_training_from_the_store_equals_training_from_the_videos(policy_world, tmp_path, policy_type):
    """Same losses and weights to the last bit; a run started decoding resumes on the store (RESUMABLE)."""
    store = tmp_path / "frames"
    decoded = train.run(run_config(policy_world, tmp_path / "decoded", policy_type))
    stored = train.run(run_config(policy_world, tmp_path / "stored", policy_type, frame_store=store))
    assert decoded["steps"] == stored["steps"] == 2
    metrics = [(tmp_path / run / "metrics.jsonl").read_text() for run in ("decoded", "stored")]
    assert metrics[0] == metrics[1].replace(str(tmp_path / "stored"), str(tmp_path / "decoded"))
    a = load_file(str(tmp_path / "decoded/checkpoints/step_000002/model.safetensors"))
    b = load_file(str(tmp_path / "stored/checkpoints/step_000002/model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    built = sorted(p.relative_to(store).parts[1] for p in store.glob("*/*/store.json"))
    assert built == [RESIZES[policy_type].tag] * 2  # both datasets, at this policy's size
    # started decoding, finished from the store
    train.run(run_config(policy_world, tmp_path / "mixed", policy_type, stop_at=1))
    train.run(run_config(policy_world, tmp_path / "mixed", policy_type, frame_store=store, resume=True))
    c = load_file(str(tmp_path / "mixed/checkpoints/step_000002/model.safetensors"))
    assert all(torch.equal(a[k], c[k]) for k in a)


def test_a_missing_episode_is_rebuilt_and_a_changed_dataset_gets_its_own_folder(policy_world, tmp_path):
    resize = RESIZES["smolvla"]
    first = Stage2Dataset(robot_only(policy_world), frame_store=tmp_path, image_resize=resize)
    store = first.frame_stores["robot"]
    episode = first.domains[0].episodes[-1]
    victim = store.path(store.cameras[0], episode)
    kept = store.path(store.cameras[0], first.domains[0].episodes[0])
    before, stamp = np.load(victim), kept.stat().st_mtime_ns
    victim.unlink()  # a build killed before this file was renamed in
    again = Stage2Dataset(robot_only(policy_world), frame_store=tmp_path, image_resize=resize)
    assert np.array_equal(np.load(victim), before) and kept.stat().st_mtime_ns == stamp  # only the missing one
    assert again.frame_stores["robot"].folder == store.folder
    assert not list(store.folder.rglob("*.partial"))
    # a rewritten video (new modification time) is another dataset: a new folder, never the stale frames
    video = next((Path(first.datasets["robot"].root) / "videos" / store.cameras[0]).rglob("*.mp4"))
    stat = video.stat()
    try:
        os.utime(video, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000_000))
        rewritten = FrameStore(tmp_path, first.datasets["robot"], store.cameras, resize)
        assert rewritten.folder != store.folder and rewritten.missing([episode]) == [episode]
    finally:
        os.utime(video, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # the session's shared world
    # another policy size is another folder beside it
    other = FrameStore(tmp_path, first.datasets["robot"], store.cameras, PolicyImageResize("smolvla", 32, 48))
    assert other.folder.parent == store.folder.parent and other.folder != store.folder
    assert other.missing(first.domains[0].episodes) == first.domains[0].episodes


def test_refusals_are_named(policy_world, tmp_path):
    resize = RESIZES["smolvla"]
    dataset = Stage2Dataset(robot_only(policy_world), frame_store=tmp_path, image_resize=resize)
    store = dataset.frame_stores["robot"]
    episode = dataset.domains[0].episodes[0]
    with pytest.raises(FrameStoreError, match="no frame at"):
        store.read(store.cameras[0], episode, [0.5 / store.fps], tolerance_s=1e-4)  # between two frames
    with pytest.raises(FrameStoreError, match="not built"):
        store.frames(store.cameras[0], 10_000)
    with pytest.raises(FrameStoreError, match="no video cameras"):
        FrameStore(tmp_path, dataset.datasets["robot"], ["observation.images.nope"], resize)
    with pytest.raises(ConfigError, match="exclusive"):
        PolicyTrainConfig(frame_store=tmp_path, regularizer=RegularizerConfig(enabled=False),
                          data=MixtureConfig(image_transforms=ImageTransformsConfig(enable=True)))
    with pytest.raises(ConfigError, match="image_resize"):
        Stage2Dataset(robot_only(policy_world), frame_store=tmp_path)
    with pytest.raises(ConfigError, match="supports the smolvla and pi05"):
        PolicyImageResize.of_policy(type("Config", (), {"type": "act"})())
