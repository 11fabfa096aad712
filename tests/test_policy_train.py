"""Stage 2 data mixture and trainer on the tiny synthetic world (real LeRobot datasets, real feature cache)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from test_policy import TinyLam

from umibridge.config import ConfigError
from umibridge.features.store import FeatureStore
from umibridge.policy.data import (
    MixtureConfig,
    MixtureError,
    MixtureSampler,
    Stage2Dataset,
    read_activity_masks,
    select_episodes,
)
from umibridge.policy.regularizer import RegularizerConfig
from umibridge.policy.teacher import LamTeacher
from umibridge.policy.train import PolicyTrainConfig, train_policy


@pytest.fixture(scope="module")
def world(tiny_datasets, tmp_path_factory):
    """The tiny world's datasets + wrist-camera features (10 fps kept) + activity masks."""
    from umibridge.features import extract_features
    from umibridge.pairing.activity import run_filter

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("policy_world")
    extract_features(tiny_datasets["datasets"], root / "features", cameras=["left_wrist", "right_wrist"],
                     keep_fps=10)
    run_filter(tiny_datasets["datasets"], root / "filter")
    return {"datasets": tiny_datasets["datasets"], "features": root / "features", "filter": root / "filter"}


def mixture(world, **kw) -> MixtureConfig:
    base = {"datasets": world["datasets"], "features": world["features"], "filter": world["filter"],
            "feature_kind": "cls"}
    return MixtureConfig(**{**base, **kw})


def test_mixture_config_validation():
    with pytest.raises(ConfigError, match="robot_budget"):
        MixtureConfig(robot_budget=0.3)
    with pytest.raises(ConfigError, match="not both 0"):
        MixtureConfig(umi_weight=0.0, robot_weight=0.0)
    assert MixtureConfig(umi_weight=3, robot_weight=1).weights() == {"umi": 0.75, "robot": 0.25}
    assert MixtureConfig(umi_weight=0).weights() == {"robot": 1.0}


def test_robot_budget_is_seeded_nested_and_nonempty():
    eps = list(range(20))
    quarter, half = select_episodes(eps, 0.25, seed=3), select_episodes(eps, 0.5, seed=3)
    assert len(quarter) == 5 and len(half) == 10 and set(quarter) <= set(half)
    assert quarter == select_episodes(eps, 0.25, seed=3) and quarter != select_episodes(eps, 0.25, seed=4)
    assert select_episodes(eps, 1.0, seed=0) == eps
    assert len(select_episodes([7, 9], 0.25, seed=0)) == 1


def test_sample_joins_lerobot_item_with_its_wrist_features_and_mask(world, tmp_path):
    ds = Stage2Dataset(mixture(world), action_delta_indices=list(range(10)))
    store = FeatureStore(world["features"])
    masks = read_activity_masks(world["filter"], "marvin")
    robot = next(d for d in ds.domains if d.name == "robot")
    offset = int(ds.offsets[[d.name for d in ds.domains].index("robot")])
    checked_mask = checked_end = 0
    for j in range(len(robot)):
        ep, frame, row, nxt = (int(robot.episode[j]), int(robot.frame[j]), int(robot.row[j]),
                               int(robot.next_row[j]))
        if not (j % 37 == 0 or nxt < 0 and checked_end < 1):
            continue
        item = ds[offset + j]
        assert int(item["episode_index"]) == ep and int(item["frame_index"]) == frame
        assert item["action"].shape == (10, 20) and item["observation.state"].shape == (20,)
        assert item["domain_index"].item() == 1
        for k, cam in enumerate(("left_wrist", "right_wrist")):
            rows = store.get("marvin", cam, ep, "cls")
            assert store.frame_indices("marvin", cam, ep)[row] == frame
            assert torch.equal(item["wrist.f_t"][k], torch.from_numpy(np.asarray(rows[row], np.float32)))
            if nxt >= 0:
                assert nxt == row + 10  # Δ = 1 s at 10 kept rows per second
                assert torch.equal(item["wrist.f_next"][k], torch.from_numpy(np.asarray(rows[nxt], np.float32)))
        expect = masks[ep] & (nxt >= 0)
        assert item["wrist.mask"].tolist() == expect.astype(float).tolist()
        checked_mask += int(not masks[ep].all())
        checked_end += int(nxt < 0)
    assert checked_end == 1 and checked_mask >= 1  # an idle arm and an episode end were both exercised
    saved = json.loads(ds.save_selection(tmp_path / "episodes.json").read_text())
    assert saved["episodes"]["robot"]["episodes"] == robot.episodes


def test_task_filters_and_budget(world):
    full = Stage2Dataset(mixture(world))
    robot_task = full.datasets["robot"].meta.episodes[0]["tasks"][0]
    with pytest.raises(MixtureError, match="no robot episodes left"):
        Stage2Dataset(mixture(world, umi_only_tasks=[robot_task], tasks=[robot_task]))
    quarter = Stage2Dataset(mixture(world, robot_budget=0.25, seed=1))
    assert len(quarter.domains[1].episodes) == max(1, int(np.ceil(0.25 * len(full.domains[1].episodes))))
    umi_only = Stage2Dataset(mixture(world, robot_weight=0.0))
    assert [d.name for d in umi_only.domains] == ["umi"]


def test_missing_masks_and_features_are_named(world, tmp_path):
    (tmp_path / "masks.json").write_text(json.dumps({"hifi_umi": {}, "marvin": {}}))
    with pytest.raises(MixtureError, match="miss episodes"):
        Stage2Dataset(mixture(world, filter=tmp_path))
    with pytest.raises(MixtureError, match="not found"):
        read_activity_masks(tmp_path / "nowhere", "marvin")
    with pytest.raises(MixtureError, match="not a LeRobot dataset"):
        Stage2Dataset(mixture(world, robot_dataset="no_such"))


def test_sampler_is_deterministic_resumable_rank_aware_and_weighted(world):
    ds = Stage2Dataset(mixture(world, umi_weight=3.0, robot_weight=1.0))
    a = MixtureSampler(ds, 8, seed=5)
    stream = [b for _, b in zip(range(6), a, strict=False)]
    resumed = MixtureSampler(ds, 8, seed=5)
    resumed.load_state_dict({**a.state_dict(), "start_step": 4})
    assert [b for _, b in zip(range(2), resumed, strict=False)] == stream[4:6]
    assert MixtureSampler(ds, 8, seed=5, rank=1, world_size=2).batch(0) != MixtureSampler(
        ds, 8, seed=5, rank=0, world_size=2).batch(0)
    draws = np.concatenate([a.batch(s) for s in range(500)])
    umi_fraction = float(np.mean(draws < ds.offsets[1]))
    assert abs(umi_fraction - 0.75) < 0.03  # 4000 draws: 3 sigma of a binomial is 0.02
    with pytest.raises(MixtureError, match="seed"):
        MixtureSampler(ds, 8, seed=6).load_state_dict(a.state_dict())


def run_config(world, out: Path, regularizer: RegularizerConfig | None = None, **kw) -> PolicyTrainConfig:
    """Two updates of batch 2; the teacher is passed to ``train_policy`` directly (the path is never read)."""
    kw.setdefault("teacher", out / "unused")
    regularizer = regularizer or RegularizerConfig(head_width=32, warmup_steps=1, ramp_steps=1)
    return PolicyTrainConfig(out=out, data=mixture(world), regularizer=regularizer, steps=2, batch_size=2,
                             save_every=1, progress=False, **kw)


def test_resume_after_one_step_equals_uninterrupted_two_steps(world, tmp_path):
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    def teacher():
        torch.manual_seed(123)
        return LamTeacher(TinyLam(feature_dim=FeatureStore(world["features"]).get("marvin", "left_wrist", 0).shape[-1]))

    straight = train_policy(run_config(world, tmp_path / "a"), teacher=teacher())
    first = train_policy(run_config(world, tmp_path / "b", stop_at=1), teacher=teacher())
    assert first["steps"] == 1
    second = train_policy(run_config(world, tmp_path / "b", resume=True), teacher=teacher())
    assert second["resumed_from"] == 1 and second["steps"] == 2
    a = load_file(str(tmp_path / "a/checkpoints/step_000002/model.safetensors"))
    b = load_file(str(tmp_path / "b/checkpoints/step_000002/model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    opt_a = load_file(str(tmp_path / "a/checkpoints/step_000002/optimizer.safetensors"))
    opt_b = load_file(str(tmp_path / "b/checkpoints/step_000002/optimizer.safetensors"))
    assert all(torch.equal(opt_a[k], opt_b[k]) for k in opt_a)
    metrics_a = [json.loads(x) for x in (tmp_path / "a/metrics.jsonl").read_text().splitlines()]
    metrics_b = [json.loads(x) for x in (tmp_path / "b/metrics.jsonl").read_text().splitlines()]
    assert metrics_a == metrics_b and [m["step"] for m in metrics_a] == [0, 1]
    assert metrics_a[1]["lambda_align"] == 0.0 and "loss_policy_dyn" in metrics_a[1]
    assert Path(straight["losses_png"]).stat().st_size > 0
    # The artifact is the stock policy: no head keys, loads with the stock class, acts on a real frame.
    policy_dir = Path(straight["policy"])
    head = {k for k in a if k.startswith("regularizer.")}
    assert head and set(load_file(str(policy_dir / "model.safetensors"))) == {
        k.removeprefix("policy.") for k in a if k.startswith("policy.")}
    policy = SmolVLAPolicy.from_pretrained(policy_dir, strict=True)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(policy_dir))
    frame = Stage2Dataset(mixture(world)).datasets["robot"][5]
    obs = {k: v for k, v in frame.items() if k.startswith("observation.")}
    obs["task"] = frame["task"]
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 20) and torch.isfinite(action).all()


def test_naive_cotraining_needs_no_teacher(world, tmp_path):
    summary = train_policy(run_config(world, tmp_path / "naive", RegularizerConfig(enabled=False), teacher=None))
    assert summary["regularizer"] is False and set(summary["final"]) == {"loss", "loss_R"}
    with pytest.raises(ConfigError, match="teacher"):
        PolicyTrainConfig(out=tmp_path, data=mixture(world))
