"""Stage 1 on the tiny synthetic world: readers, mixture sampler, trainer (resume, DDP, hub, refusal)."""

from __future__ import annotations

import dataclasses
import fnmatch
import os
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
from lam_fixtures import SMALL_MODEL, config  # noqa: I001 - sibling test helpers

from umibridge.features.store import FeatureStore
from umibridge.filtering.activity_masks import ActivityMaskError, ActivityMasks
from umibridge.geometry import pose9d_to_pose, pose_to_pose9d, relative_forward
from umibridge.io import read_json, read_jsonl
from umibridge.lam import train
from umibridge.lam.checkpoint import FeatureStoreMismatchError
from umibridge.lam.config_lam import LamTrainConfig
from umibridge.lam.sampling import SOURCES, MixtureSampler, PoseTable, SamplerConfig, feistel_permute
from umibridge.pairing.paired_dataset import PairedDatasetError, read_paired_dataset


def sampler(world, tmp_path, rank=0, world_size=1, **cfg) -> MixtureSampler:
    store = FeatureStore.open(world["features"])
    return MixtureSampler(
        store=store, cfg=SamplerConfig(**{"batch_size": 4, **cfg}), umi_dataset="hifi_umi", ego_dataset="egodex",
        poses=PoseTable.open(world["datasets"] / "hifi_umi", tmp_path / "cache"),
        masks=ActivityMasks(world["filter"]), paired=read_paired_dataset(world["pairs"]), rank=rank,
        world_size=world_size)


# ----------------------------------------------------------------------------- readers
def test_store_row_api_matches_episode_rows(lam_world):
    store = FeatureStore.open(lam_world["features"])
    ep = store.episodes("hifi_umi", "left_wrist")[0]
    frames = store.frame_indices("hifi_umi", "left_wrist", ep)
    rows = store.get("hifi_umi", "left_wrist", ep, kind="pooled")
    pick = frames[[3, 0, 3]]
    np.testing.assert_array_equal(store.rows_at("hifi_umi", "left_wrist", ep, pick), rows[[3, 0, 3]])
    starts = store.valid_starts("hifi_umi", "left_wrist", ep, 1.0)
    assert starts[-1] + 10 * store.stride("hifi_umi", "left_wrist") == frames[-1]
    assert store.fingerprint() == FeatureStore.open(lam_world["features"]).fingerprint()
    with pytest.raises(LookupError):
        store.rows_at("hifi_umi", "left_wrist", ep, [1])  # not a kept frame (stride 3)


def test_paired_and_mask_readers(lam_world, tmp_path):
    paired = read_paired_dataset(lam_world["pairs"])
    assert len(paired) > 0 and paired.umi_dataset == "hifi_umi" and paired.camera == "head"
    assert (paired.arrays["ego_frame_t_delta"] > paired.arrays["ego_frame_t"]).all()
    masks = ActivityMasks(lam_world["filter"])
    assert masks("hifi_umi", 0).shape == (2,)
    with pytest.raises(ActivityMaskError):
        masks("hifi_umi", 999)
    with pytest.raises(PairedDatasetError):
        read_paired_dataset(tmp_path)


# ----------------------------------------------------------------------------- sampler
def test_feistel_is_a_permutation():
    for n in (1, 2, 7, 64, 1000, 4099):
        out = feistel_permute(np.arange(n), n, np.uint64(12345))
        assert sorted(out.tolist()) == list(range(n))
    assert not np.array_equal(feistel_permute(np.arange(100), 100, np.uint64(1)), np.arange(100))


def test_mixture_ratio_and_renormalisation(lam_world, tmp_path):
    s = sampler(lam_world, tmp_path, align_start=90)
    before = [s.source_at(k) for k in range(90)]
    assert before.count("paired") == 0 and before.count("umi") == 2 * before.count("ego")
    after = [s.source_at(90 + k) for k in range(10_000)]
    for name, w in zip(SOURCES, (6, 3, 1), strict=True):
        assert abs(after.count(name) / 10_000 - w / 10) < 0.01


def test_ranks_draw_disjoint_samples_and_resume_continues(lam_world, tmp_path):
    r0, r1 = sampler(lam_world, tmp_path, 0, 2), sampler(lam_world, tmp_path, 1, 2)
    checked = 0
    for _ in range(20):
        a, b = next(r0), next(r1)
        assert a.source == b.source
        if r0.sizes[a.source] >= 2 * 4:  # a global batch larger than its source must wrap into a new epoch
            assert not set(a.index.tolist()) & set(b.index.tolist())
            checked += 1
    assert checked >= 10
    s = sampler(lam_world, tmp_path, seed=3)
    for _ in range(7):
        next(s)
    state = s.state_dict()
    expected = [next(s) for _ in range(5)]
    fresh = sampler(lam_world, tmp_path, seed=3)
    fresh.load_state_dict(state)
    for want in expected:
        got = next(fresh)
        assert got.source == want.source
        np.testing.assert_array_equal(got.index, want.index)
        for v in want.features:
            np.testing.assert_array_equal(got.features[v][0], want.features[v][0])


def test_umi_batch_actions_follow_the_ee_pose(lam_world, tmp_path):
    import pandas as pd

    s = sampler(lam_world, tmp_path, horizon=10)
    batch = next(b for b in s if b.source == "umi")
    _, eps, t = s.locate(s.umi, batch.index[:1])
    files = sorted((lam_world["datasets"] / "hifi_umi/data").glob("**/*.parquet"))
    frame = pd.concat(pd.read_parquet(f) for f in files)
    ep = frame[frame["episode_index"] == eps[0]].sort_values("frame_index")
    pose = np.stack(ep["observation.ee_pose"].to_numpy())
    state = np.stack(ep["observation.state"].to_numpy())
    T0 = pose9d_to_pose(pose[t[0], :9])
    for k, off in enumerate(s.action_offsets):
        rel = pose_to_pose9d(relative_forward(pose9d_to_pose(pose[t[0] + off, :9]), T0))
        np.testing.assert_allclose(batch.actions[0, 0, k, :9], rel, atol=1e-5)
        assert batch.actions[0, 0, k, 9] == pytest.approx(state[t[0] + off, 9], abs=1e-6)
    # One step ahead is exactly the dataset's own action column.
    one = s.poses.action_chunks(eps, t, np.array([1]))
    np.testing.assert_allclose(one[0, 0, 0], ep["action"].iloc[t[0]][:10], atol=1e-5)
    assert {v: a[0].shape for v, a in batch.features.items()}.keys() == {"head", "left_wrist", "right_wrist"}


# ----------------------------------------------------------------------------- trainer
def _model_bytes(out: Path) -> bytes:
    latest = read_json(out / "checkpoints/latest.json")["path"]
    return (out / "checkpoints" / latest / "model.safetensors").read_bytes()


def test_resume_is_bit_for_bit_and_refuses_another_store(lam_world, tmp_path):
    train.run(config(lam_world, tmp_path / "full"))
    train.run(config(lam_world, tmp_path / "split", stop_at=2))
    assert read_json(tmp_path / "split/checkpoints/latest.json")["step"] == 2
    figures = train.run(config(lam_world, tmp_path / "split", resume=True))
    assert _model_bytes(tmp_path / "full") == _model_bytes(tmp_path / "split")
    assert [r["total"] for r in read_jsonl(tmp_path / "full/metrics.jsonl")] == \
        [r["total"] for r in read_jsonl(tmp_path / "split/metrics.jsonl")]
    assert figures["steps"] == 4 and Path(figures["loss_png"]).is_file()
    assert {"held_out_wrist_rmse_left", "held_out_gripper_right", "held_out_mean_action_wrist_rmse"} <= set(figures)
    state_path = tmp_path / "split/checkpoints/step_0000004/state.json"
    state = read_json(state_path)
    state["feature_store_fingerprint"] = "0" * 64
    state_path.write_text(__import__("json").dumps(state))
    with pytest.raises(FeatureStoreMismatchError):
        train.run(config(lam_world, tmp_path / "split", resume=True, steps=6))


def _ddp_worker(rank: int, world_size: int, port: int, cfg: LamTrainConfig) -> None:
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world_size), "MASTER_ADDR": "127.0.0.1",
                       "MASTER_PORT": str(port), "LOCAL_RANK": str(rank)})
    try:
        train.run(cfg)
    finally:
        torch.distributed.destroy_process_group()


def test_ddp_two_cpu_ranks_match_one_process_with_double_batch(lam_world, tmp_path):
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    ddp_cfg = config(lam_world, tmp_path / "ddp", steps=3, val_fraction=0.0)
    torch.multiprocessing.spawn(_ddp_worker, args=(2, port, ddp_cfg), nprocs=2, join=True)
    train.run(dataclasses.replace(ddp_cfg, out=tmp_path / "single", batch_size=8))
    ddp, single = read_jsonl(tmp_path / "ddp/metrics.jsonl"), read_jsonl(tmp_path / "single/metrics.jsonl")
    assert len(ddp) == len(single) == 3
    for a, b in zip(ddp, single, strict=True):
        assert a["total"] == pytest.approx(b["total"], rel=1e-4, abs=1e-5)


def test_cli_pulls_features_from_a_hub_repo(lam_world, tmp_path, monkeypatch, capsys):
    from umibridge.cli import main

    remote = lam_world["features"]

    def fake_snapshot_download(repo_id, repo_type, allow_patterns, cache_dir, local_files_only, revision):
        # Stands in for the Hub: copies the files of a local "remote" that match the patterns.
        dest = tmp_path / "hf" / repo_id.replace("/", "--")
        for f in Path(remote).rglob("*"):
            rel = f.relative_to(remote).as_posix()
            if f.is_file() and (allow_patterns is None or any(fnmatch.fnmatch(rel, p) for p in allow_patterns)):
                (dest / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(f, dest / rel)
        return str(dest)

    monkeypatch.setattr("umibridge.features.store.snapshot_download", fake_snapshot_download)
    args = ["train-lam", "--features", "org/feats", "--datasets", str(lam_world["datasets"]), "--pairs",
            str(lam_world["pairs"]), "--filter", str(lam_world["filter"]), "--out", str(tmp_path / "run"),
            "--steps", "2", "--batch_size", "2", "--variant", "no_eh", "--progress", "false",
            *[f"--{k}={v}" for k, v in SMALL_MODEL.items()]]
    assert main(args) == 0
    assert "train-lam: 2 steps" in capsys.readouterr().out
    assert read_json(tmp_path / "run/summary.json")["steps"] == 2
    with pytest.raises(SystemExit):
        main(["train-lam", "--variant", "nope"])


def test_every_variant_sees_the_same_umi_batches_in_the_same_order(lam_world, tmp_path, monkeypatch):
    """Equal budgets: a variant without L_EH skips its paired steps' updates, it does not draw more UMI batches."""
    drawn: list[tuple[str, tuple[int, ...]]] = []
    real_take = MixtureSampler._take

    def recording_take(self):
        source, index = real_take(self)
        drawn.append((source, tuple(int(i) for i in index)))
        return source, index

    monkeypatch.setattr(MixtureSampler, "_take", recording_take)
    seen, summaries = {}, {}
    for variant in ("full", "no_eh", "dynamics_only"):
        drawn.clear()
        train.run(config(lam_world, tmp_path / variant, variant=variant, steps=12, val_fraction=0.0,
                         checkpoint_every=100))
        seen[variant] = list(drawn)
        summaries[variant] = read_json(tmp_path / variant / "summary.json")
    umi = {v: [i for s, i in d if s == "umi"] for v, d in seen.items()}
    assert len(umi["full"]) >= 6 and umi["full"] == umi["no_eh"] == umi["dynamics_only"]
    assert seen["full"] == seen["no_eh"] == seen["dynamics_only"]  # the whole stream, paired steps included
    n_paired = sum(s == "paired" for s, _ in seen["full"])
    assert n_paired >= 1
    assert summaries["full"]["skipped_this_run"] == 0
    assert summaries["no_eh"]["skipped_this_run"] == summaries["dynamics_only"]["skipped_this_run"] == n_paired
    records = read_jsonl(tmp_path / "no_eh/metrics.jsonl")
    assert [r["step"] for r in records] == list(range(1, 13))
    assert not any(k.startswith("eh_") or k == "total_paired" for r in records for k in r)
