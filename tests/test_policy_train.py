"""Stage 2 data mixture and trainer on the tiny synthetic world (real LeRobot datasets, real feature cache)."""

from __future__ import annotations

import importlib.util
import json
import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.transforms import ImageTransformsConfig
from safetensors.torch import load_file
from test_policy import TinyLam

from umibridge.config import ConfigError
from umibridge.features.store import FeatureStore
from umibridge.filtering.activity_masks import ActivityMasks
from umibridge.policy import train
from umibridge.policy.config_policy import PolicyTrainConfig
from umibridge.policy.data import (
    MixtureConfig,
    MixtureError,
    MixtureSampler,
    Stage2Dataset,
    select_episodes,
)
from umibridge.policy.regularizer import RegularizerConfig
from umibridge.policy.teacher import LamTeacher


@pytest.fixture(scope="module")
def world(policy_world):
    """The tiny world's datasets + wrist-camera features + activity masks (shared with the study tests)."""
    return policy_world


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
    with pytest.raises(ConfigError, match="backend must be 'dataloader'"):
        MixtureConfig(image_transforms=ImageTransformsConfig(enable=True, backend="gpu"))


def test_image_transforms_augment_training_frames_from_the_torch_generator(world):
    """``--data.image_transforms.enable true``: LeRobot's augmentation on every camera of a training sample."""
    raw = Stage2Dataset(mixture(world))
    augmented = Stage2Dataset(mixture(world, image_transforms=ImageTransformsConfig(enable=True)))
    index = int(raw.offsets[1]) + 3  # a robot frame
    keys = [k for k in raw[index] if k.startswith("observation.images.")]
    assert len(keys) == 3
    torch.manual_seed(0)
    first = augmented[index]
    torch.manual_seed(0)
    again = augmented[index]
    plain = raw[index]
    for k in keys:
        assert first[k].shape == plain[k].shape and not torch.equal(first[k], plain[k])
        assert torch.equal(first[k], again[k])  # the checkpointed generator decides: resumable
    assert all(torch.equal(first[k], plain[k]) if torch.is_tensor(plain[k]) else first[k] == plain[k]
               for k in plain if not k.startswith("observation.images."))


def test_absolute_state_feeds_the_tcp_pose_and_its_folder_records_it(world, tmp_path):
    """``--data.state absolute``: the state's pose fields are ``observation.ee_pose``, in the samples, in the
    normaliser's statistics and in the exported folder's ``umibridge.json``; refused with UMI data (other frame)."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from umibridge.schema import EE_POSE_KEY, STATE_KEY, policy_state_convention

    with pytest.raises(ConfigError, match="umi_frame_in_robot"):
        MixtureConfig(state="absolute")
    with pytest.raises(ConfigError, match="data.state"):
        MixtureConfig(state="world", umi_weight=0.0)
    with pytest.raises(ConfigError, match="6 finite numbers"):
        MixtureConfig(state="absolute", umi_frame_in_robot=[0.42, 0.0, -0.47])
    relative = Stage2Dataset(mixture(world, umi_weight=0.0))
    absolute = Stage2Dataset(mixture(world, umi_weight=0.0, state="absolute"))
    pose = [*range(0, 9), *range(10, 19)]
    ee = absolute[7][EE_POSE_KEY]
    a, r = absolute[7][STATE_KEY], relative[7][STATE_KEY]
    assert torch.equal(a[pose], ee) and torch.equal(a[[9, 19]], r[[9, 19]])  # the grippers stay absolute
    assert not torch.allclose(a[pose], r[pose])
    stats_a, stats_r = absolute.stats()[STATE_KEY], relative.stats((STATE_KEY, EE_POSE_KEY))
    np.testing.assert_allclose(stats_a["mean"][pose], stats_r[EE_POSE_KEY]["mean"], rtol=1e-6)
    np.testing.assert_allclose(stats_a["std"][[9, 19]], stats_r[STATE_KEY]["std"][[9, 19]], rtol=1e-6)
    # With UMI data the table-tag frame's pose in the robot frame maps UMI poses into it: on the synthetic world
    # (T_BODY_TABLE: 0.42 m ahead, 0.47 m below the shoulders) both domains' TCPs then work over the same table.
    shared = Stage2Dataset(mixture(world, state="absolute", umi_frame_in_robot=[0.42, 0.0, -0.47, 0.0, 0.0, 0.0]))
    unmapped = Stage2Dataset(mixture(world))
    umi_row = 3  # index 0.. of the first domain: UMI
    assert shared.locate(umi_row)[0].name == "umi"
    ee_umi = unmapped[umi_row][EE_POSE_KEY]
    got = shared[umi_row][STATE_KEY]
    np.testing.assert_allclose(got[[0, 1, 2]].numpy(), ee_umi[[0, 1, 2]].numpy() + [0.42, 0.0, -0.47], atol=1e-5)
    np.testing.assert_allclose(got[3:9].numpy(), ee_umi[3:9].numpy(), atol=1e-5)  # no rotation between the frames
    xyz = [0, 1, 2, 9, 10, 11]
    robot_xyz = stats_r[EE_POSE_KEY]["mean"][xyz]
    umi_xyz = Stage2Dataset(mixture(world, robot_weight=0.0)).stats((EE_POSE_KEY,))[EE_POSE_KEY]["mean"][xyz]
    assert np.abs(umi_xyz - robot_xyz).max() > 0.4  # in their own frames
    assert np.abs(umi_xyz + np.tile([0.42, 0.0, -0.47], 2) - robot_xyz).max() < 0.1  # mapped: one workspace
    # the trainer's folder says which state it needs; deploy and evaluate-policy read it
    cfg = PolicyTrainConfig(out=tmp_path / "abs", data=mixture(world, umi_weight=0.0, state="absolute"),
                            regularizer=RegularizerConfig(enabled=False), steps=1, batch_size=2, progress=False)
    folder = Path(train.run(cfg, teacher=None)["policy"])
    assert policy_state_convention(folder) == "absolute"
    assert policy_state_convention(Path(tmp_path / "no_such_file")) == "relative"  # every older / stock folder
    policy = SmolVLAPolicy.from_pretrained(folder, strict=True)  # LeRobot loads it unchanged
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(folder))
    normaliser = next(step for step in pre.steps if hasattr(step, "stats") and step.stats)
    np.testing.assert_allclose(np.asarray(normaliser.stats[STATE_KEY]["mean"])[pose], stats_r[EE_POSE_KEY]["mean"],
                               rtol=1e-5)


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
    activity = ActivityMasks(world["filter"])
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
        expect = activity("marvin", ep) & (nxt >= 0)
        assert item["wrist.mask"].tolist() == expect.astype(float).tolist()
        checked_mask += int(not activity("marvin", ep).all())
        checked_end += int(nxt < 0)
    assert checked_end >= 1 and checked_mask >= 1  # an idle arm and an episode end were both exercised
    saved = json.loads(ds.save_selection(tmp_path / "episodes.json").read_text())
    assert saved["episodes"]["robot"]["episodes"] == robot.episodes


def test_held_out_robot_episodes_are_taken_task_by_task_from_the_end():
    """A converted dataset is ordered by task: the held-out set must not be the last task's episodes only."""
    from umibridge.policy.data import held_out_episodes

    tasks = [["cup"]] * 4 + [["shirt"]] * 3 + [["wipe"]] * 2  # episodes 0-3, 4-6, 7-8
    episodes = list(enumerate(tasks))
    assert held_out_episodes(episodes, 1) == [8]
    assert held_out_episodes(episodes, 3) == [3, 6, 8]
    assert held_out_episodes(episodes, 5) == [3, 5, 6, 7, 8]  # the second round: the latest task first again


def test_task_filters_and_budget(world):
    full = Stage2Dataset(mixture(world))
    robot_task = full.datasets["robot"].meta.episodes[0]["tasks"][0]
    with pytest.raises(MixtureError, match="no robot episodes left"):
        Stage2Dataset(mixture(world, umi_only_tasks=[robot_task], tasks=[robot_task]))
    quarter = Stage2Dataset(mixture(world, robot_budget=0.25, seed=1))
    assert len(quarter.domains[1].episodes) == max(1, int(np.ceil(0.25 * len(full.domains[1].episodes))))
    umi_only = Stage2Dataset(mixture(world, robot_weight=0.0))
    assert [d.name for d in umi_only.domains] == ["umi"]
    every = full.domains[1].episodes
    held = Stage2Dataset(mixture(world, robot_held_out=1))  # the deployment test set is never drawn
    assert held.held_out == every[-1:] and held.domains[1].episodes == every[:-1]
    assert held.selection()["held_out"]["robot"]["episodes"] == every[-1:]
    with pytest.raises(MixtureError, match="leaves no robot episode"):
        Stage2Dataset(mixture(world, robot_held_out=len(every)))


def test_missing_masks_and_features_are_named(world, tmp_path):
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    scored = pq.read_table(world["filter"] / "masks.parquet")
    pq.write_table(scored.filter(pc.not_equal(scored["episode_index"], 0)), tmp_path / "masks.parquet")
    with pytest.raises(MixtureError, match=r"miss episodes \[0\]"):
        Stage2Dataset(mixture(world, filter=tmp_path))
    with pytest.raises(MixtureError, match="not found"):
        Stage2Dataset(mixture(world, filter=tmp_path / "nowhere"))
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


def run_config(world, out: Path, regularizer: RegularizerConfig | None = None, augment: bool = False,
               **kw) -> PolicyTrainConfig:
    """Two updates of batch 2; the teacher is passed to ``train.run`` directly (the path is never read)."""
    kw.setdefault("teacher", out / "unused")
    regularizer = regularizer or RegularizerConfig(head_width=32, warmup_steps=1, ramp_steps=1)
    data = mixture(world, image_transforms=ImageTransformsConfig(enable=augment))
    return PolicyTrainConfig(out=out, data=data, regularizer=regularizer, steps=2, batch_size=2,
                             save_every=1, progress=False, **kw)


def test_resume_after_one_step_equals_uninterrupted_two_steps(world, tmp_path):
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    def teacher():
        torch.manual_seed(123)
        return LamTeacher(TinyLam(feature_dim=FeatureStore(world["features"]).get("marvin", "left_wrist", 0).shape[-1]))

    # with LeRobot's image augmentation on: its draws must resume too
    straight = train.run(run_config(world, tmp_path / "a", augment=True), teacher=teacher())
    first = train.run(run_config(world, tmp_path / "b", augment=True, stop_at=1), teacher=teacher())
    assert first["steps"] == 1
    second = train.run(run_config(world, tmp_path / "b", augment=True, resume=True), teacher=teacher())
    assert second["steps"] == 2 and train.read_summary(tmp_path / "b")["resumed_from"] == 1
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


def _ddp_policy_worker(rank: int, world_size: int, port: int, world: dict[str, Path], out: Path,
                       feature_dim: int) -> None:
    """One rank of a 2-process gloo run; rank 0 writes whether every rank ended with the same weights."""
    import torch.distributed as dist

    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world_size), "MASTER_ADDR": "127.0.0.1",
                       "MASTER_PORT": str(port), "LOCAL_RANK": str(rank)})
    built = {}
    build_optimizer = train.build_optimizer

    def capture(cfg, model):  # the trainer's own model, before DDP wraps it
        built["model"], built["start"] = model, [p.detach().clone() for p in model.parameters()]
        return build_optimizer(cfg, model)

    train.build_optimizer = capture
    try:
        torch.manual_seed(123)  # the same teacher on every rank, as a checkpoint would give
        regularizer = RegularizerConfig(head_width=32, warmup_steps=0, ramp_steps=0)  # λ = 1 from the first update
        train.run(run_config(world, out, regularizer), teacher=LamTeacher(TinyLam(feature_dim=feature_dim)))
        params = list(built["model"].parameters())
        flat = torch.cat([p.detach().flatten() for p in params])
        gathered = [torch.empty_like(flat) for _ in range(world_size)]
        dist.all_gather(gathered, flat)
        moved = {name: not torch.equal(p.detach(), p0) for (name, p), p0 in
                 zip(built["model"].named_parameters(), built["start"], strict=True)}
        if rank == 0:
            (out / "ddp_check.json").write_text(json.dumps({
                "ranks_equal": all(torch.equal(gathered[0], g) for g in gathered[1:]),
                "head_moved": any(v for k, v in moved.items() if k.startswith("regularizer.")),
                "policy_moved": any(v for k, v in moved.items() if k.startswith("policy.")),
            }))
    finally:
        dist.destroy_process_group()


def test_ddp_two_cpu_ranks_train_the_regularized_policy_in_sync(world, tmp_path):
    """``torchrun``'s path on CPU (gloo): both ranks end with identical policy and head weights; rank 0 writes."""
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy


    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    feature_dim = FeatureStore(world["features"]).get("marvin", "left_wrist", 0).shape[-1]
    out = tmp_path / "ddp"
    torch.multiprocessing.spawn(_ddp_policy_worker, args=(2, port, world, out, feature_dim), nprocs=2, join=True)
    check = json.loads((out / "ddp_check.json").read_text())
    assert check == {"ranks_equal": True, "head_moved": True, "policy_moved": True}
    summary = train.read_summary(out)
    assert summary["world_size"] == 2 and summary["steps"] == 2
    metrics = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in metrics] == [0, 1] and all(m["lambda_align"] == 1.0 for m in metrics)
    assert all(np.isfinite(m[k]) for m in metrics for k in ("loss_R", "loss_align", "loss_policy_dyn"))
    SmolVLAPolicy.from_pretrained(summary["policy"], strict=True)


def test_naive_cotraining_needs_no_teacher(world, tmp_path):
    figures = train.run(run_config(world, tmp_path / "naive", RegularizerConfig(enabled=False), teacher=None))
    assert figures["regularizer"] is False and set(figures["final"]) == {"loss", "loss_R"}
    with pytest.raises(ConfigError, match="teacher"):
        PolicyTrainConfig(out=tmp_path, data=mixture(world))


def test_video_backend_is_checked_and_defaults_to_what_loads_here(world, tmp_path):
    from umibridge.lerobot_compat import default_video_backend

    with pytest.raises(ConfigError, match="video_backend"):
        PolicyTrainConfig(out=tmp_path, data=mixture(world), regularizer=RegularizerConfig(enabled=False),
                          video_backend="opencv")
    ds = Stage2Dataset(mixture(world, umi_weight=0.0))
    assert {d._video_backend for d in ds.datasets.values()} == {default_video_backend()}  # 0.7: no public name


def test_loader_workers_default_by_device(monkeypatch):
    cpu, cuda = torch.device("cpu"), torch.device("cuda", 0)  # no GPU needed: only the device type is read
    assert train.loader_workers(3, cpu) == 3 and train.loader_workers(0, cuda) == 0
    assert train.loader_workers(None, cpu) == 0
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(16)), raising=False)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "1")
    assert train.loader_workers(None, cuda) == 4
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "8")  # 2 cores per rank
    assert train.loader_workers(None, cuda) == 1
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    assert train.loader_workers(None, cuda) == 0


def test_wrist_lookup_from_index_matches_the_mixture(world):
    """lerobot-train batches carry index + episode_index only; the lookup finds the same features and masks."""
    from umibridge.policy.data import WristFeatureLookup

    ds = Stage2Dataset(mixture(world, umi_weight=0.0))
    lookup = WristFeatureLookup(world["features"], world["datasets"] / "marvin", "marvin", world["filter"], 1.0, "cls")
    robot = ds.domains[0]
    picks = [0, 5, len(robot) - 1]
    items = [ds[j] for j in picks]
    got = lookup(torch.stack([it["episode_index"] for it in items]), torch.stack([it["index"] for it in items]))
    for i, it in enumerate(items):
        assert torch.equal(got["wrist.f_t"][i], it["wrist.f_t"]) and torch.equal(got["wrist.mask"][i], it["wrist.mask"])
    not_cached = lookup(items[0]["episode_index"][None], items[0]["index"][None] + 1)  # stride 3: frame 1 is not kept
    assert not_cached["wrist.mask"].sum() == 0


def test_wrist_lookup_pulls_a_hub_repo_id(world, monkeypatch):
    """The plugin's checkpoints keep a hub id as given: the lookup pulls that cache's wrist shards of its dataset."""
    from umibridge.policy import data as policy_data

    asked = []
    monkeypatch.setattr(policy_data, "pull_wrist_features",
                        lambda repo, datasets: asked.append((repo, tuple(datasets))) or world["features"])
    lookup = policy_data.WristFeatureLookup("org/umibridge-features", world["datasets"] / "marvin", "marvin",
                                            world["filter"], 1.0, "cls")
    assert asked == [("org/umibridge-features", ("marvin",))] and lookup.store.root == world["features"]


def test_plugin_policy_forward_adds_the_regularizer_and_exports_stock(world, tmp_path):
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from umibridge.policy.data import WristFeatureLookup
    from umibridge.policy.lerobot_plugin import UmibridgeSmolVLAConfig, UmibridgeSmolVLAPolicy, export_stock_smolvla
    from umibridge.policy.regularizer import LatentRegularizer
    from umibridge.policy.tiny_smolvla import build_tiny_vlm, tiny_smolvla_config

    stock = tiny_smolvla_config(build_tiny_vlm(tmp_path / "vlm"), ["observation.images.left_wrist",
                                                                   "observation.images.right_wrist"])
    cfg = UmibridgeSmolVLAConfig(**{f: getattr(stock, f) for f in ("vlm_model_name", "load_vlm_weights",
        "num_vlm_layers", "num_expert_layers", "self_attn_every_n_layers", "expert_width_multiplier",
        "resize_imgs_with_padding", "chunk_size", "n_action_steps", "num_steps", "input_features",
        "output_features", "device", "push_to_hub")})
    policy = UmibridgeSmolVLAPolicy(cfg)
    dim = FeatureStore(world["features"]).get("marvin", "left_wrist", 0, "cls").shape[-1]
    policy.regularizer = LatentRegularizer(64, LamTeacher(TinyLam(feature_dim=dim)),
                                           RegularizerConfig(head_width=32, warmup_steps=0, ramp_steps=0))
    policy.__dict__["_lookup"] = WristFeatureLookup(world["features"], world["datasets"] / "marvin", "marvin",
                                                    world["filter"], 1.0, "cls")
    data = Stage2Dataset(mixture(world, umi_weight=0.0), action_delta_indices=list(range(10)))
    pre, post = make_pre_post_processors(cfg, dataset_stats=data.stats())
    batch = torch.utils.data.default_collate([data[0], data[3]])
    for k in ("wrist.f_t", "wrist.f_next", "wrist.mask"):
        batch.pop(k)
    policy.train()
    loss, info = policy.forward(pre(batch))
    assert {"loss_R", "loss_align", "loss_policy_dyn"} <= set(info) and int(policy.reg_step) == 1
    assert loss.item() == pytest.approx(info["loss_R"] + info["loss_align"] + info["loss_policy_dyn"], rel=1e-5)
    loss.backward()
    assert policy.regularizer.head.proj_out.weight.grad is not None
    policy.save_pretrained(tmp_path / "plugin_ckpt")
    pre.save_pretrained(tmp_path / "plugin_ckpt")
    post.save_pretrained(tmp_path / "plugin_ckpt")
    out = export_stock_smolvla(tmp_path / "plugin_ckpt", tmp_path / "stock")
    loaded = SmolVLAPolicy.from_pretrained(out, strict=True)
    trained = {k: v for k, v in policy.state_dict().items() if not k.startswith(("regularizer.", "reg_step"))}
    assert loaded.state_dict().keys() == trained.keys()
    assert all(torch.equal(loaded.state_dict()[k], trained[k]) for k in trained)


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("umibridge.lam.model") is None,
                    reason="the Stage 1 model (umibridge.lam.model) is not on this branch yet")
def test_stock_lerobot_train_runs_the_plugin(world, tmp_path):
    """``lerobot-train`` itself (subprocess, unmodified) trains the regularized policy for 2 updates."""
    import os
    import subprocess
    import sys

    from safetensors.torch import save_file

    from umibridge.io import atomic_write_json
    from umibridge.policy.tiny_smolvla import build_tiny_vlm

    lam = importlib.import_module("umibridge.lam.model")
    grid = FeatureStore(world["features"]).get("marvin", "left_wrist", 0, "pooled").shape
    model = lam.LatentActionModel(lam.LamModelConfig(feature_dim=grid[-1], grid=grid[1]))
    step = tmp_path / "lam/checkpoints/step_0000001"
    step.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(step / "model.safetensors"))
    atomic_write_json(step / "state.json", {"model_config": model.config_dict(), "config": {"delta_s": 1.0}})
    atomic_write_json(step.parent / "latest.json", {"step": 1, "path": step.name})
    vlm = build_tiny_vlm(tmp_path / "vlm")
    marvin = world["datasets"] / "marvin"
    args = [
        "--policy.discover_packages_path=umibridge.policy.lerobot_plugin", "--policy.type=umibridge_smolvla",
        f"--policy.vlm_model_name={vlm}", "--policy.load_vlm_weights=false", "--policy.num_vlm_layers=4",
        "--policy.num_expert_layers=-1", "--policy.self_attn_every_n_layers=2",
        "--policy.expert_width_multiplier=0.75", "--policy.resize_imgs_with_padding=[64,64]",
        "--policy.chunk_size=10", "--policy.n_action_steps=10", "--policy.num_steps=4",
        f"--policy.teacher_path={tmp_path / 'lam'}", f"--policy.features_path={world['features']}",
        f"--policy.dataset_root={marvin}", f"--policy.filter_path={world['filter']}",
        "--policy.reg_head_width=32", "--policy.reg_warmup_steps=0", "--policy.reg_ramp_steps=1",
        "--policy.device=cpu", "--policy.push_to_hub=false", "--dataset.repo_id=local/marvin",
        f"--dataset.root={marvin}", "--dataset.video_backend=pyav", "--steps=2", "--batch_size=2",
        "--num_workers=0", "--save_freq=2", "--trackio.enable=false", f"--output_dir={tmp_path / 'run'}",
    ]
    repo = Path(__file__).parents[1]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": f"{repo}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    script = "import sys; from lerobot.scripts.lerobot_train import main; sys.argv[0] = 'lerobot-train'; main()"
    proc = subprocess.run([sys.executable, "-c", script, *args], env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = tmp_path / "run/checkpoints/000002/pretrained_model"
    weights = load_file(str(ckpt / "model.safetensors"))
    assert int(weights["reg_step"]) == 2 and any(k.startswith("regularizer.head.") for k in weights)
    assert json.loads((ckpt / "config.json").read_text())["type"] == "umibridge_smolvla"


def test_the_loss_figure_has_a_title_readable_names_and_two_distinct_lambda_lines(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    figs = []
    monkeypatch.setattr(plt, "close", figs.append)  # plot_losses closes the figure it wrote: keep it to read
    ramp = [min(1.0, max(0.0, (s - 3) / 4)) for s in range(1, 13)]
    records = [{"step": s, "loss": 1.0, "loss_R": 1.0 / s, "loss_align": 0.5 / s, "loss_policy_dyn": 0.02,
                "lambda_align": lam, "lambda_dyn": lam} for s, lam in zip(range(1, 13), ramp, strict=True)]
    assert Path(train.plot_losses(tmp_path / "losses.png", records)).stat().st_size > 0
    fig = figs[-1]
    assert "Stage 2" in fig.get_suptitle() and "λ_A" in fig.get_suptitle()
    ax_loss, ax_lam = fig.axes
    names = [t.get_text() for t in ax_loss.get_legend().get_texts()]
    assert [n.split(" ")[0] for n in names] == ["L_R", "L_align", "L_policy-dyn"] and all("(" in n for n in names)
    lam_a, lam_d = ax_lam.get_lines()
    assert lam_a.get_label().startswith("λ_A") and lam_d.get_label().startswith("λ_D")
    assert "= λ_A" in lam_d.get_label()  # the same schedule: said, as one line lies on the other
    assert (lam_a.get_linestyle(), lam_a.get_linewidth()) != (lam_d.get_linestyle(), lam_d.get_linewidth())
    assert lam_d.get_marker() not in (None, "None", "")
    # Naive co-training: L_R alone, and the λ panel says why it is empty
    train.plot_losses(tmp_path / "naive.png", [{"step": s, "loss": 1.0 / s, "loss_R": 1.0 / s} for s in (1, 2)])
    fig = figs[-1]
    assert "no regularizer" in fig.get_suptitle() and not fig.axes[1].get_lines()
    assert "Naive" in fig.axes[1].texts[0].get_text()
