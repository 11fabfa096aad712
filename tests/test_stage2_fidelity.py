"""Stage 2 as the paper trains it: the regularizer reaches the VLM and can change the policy's actions.

"Auxiliary losses update the query head and VLM prefix, while L_R trains the standard VLA policy path";
"all VLA parameters θ and auxiliary query-head parameters ψ are optimized jointly" (Sec. III). With
SmolVLA's default ``train_expert_only=True`` the VLM was frozen and λ = 1 against λ = 0 moved the
predicted actions by 0.1 % of their spread: these tests would have caught it.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from test_policy import WRIST_KEYS, TinyLam, make_batch, wrist_features  # noqa: I001 - sibling test helpers

from umibridge.policy.adapters import adapt, make_policy, set_trained_parts, trained_parameter_counts
from umibridge.policy.regularizer import LatentRegularizer, RegularizerConfig, stage2_loss
from umibridge.policy.teacher import LamTeacher
from umibridge.policy.tiny_smolvla import TINY_TEXT_LAYERS, build_tiny_vlm, tiny_smolvla_config

REG = RegularizerConfig(head_width=32, warmup_steps=0, ramp_steps=0)


@pytest.fixture(scope="module")
def tiny_vlm(tmp_path_factory):
    return build_tiny_vlm(tmp_path_factory.mktemp("tiny_vlm"))


def _setup(tiny_vlm, seed: int = 0, **parts):
    from lerobot.policies.factory import make_pre_post_processors

    torch.manual_seed(seed)
    cfg = tiny_smolvla_config(tiny_vlm, WRIST_KEYS, **parts)
    policy = make_policy("smolvla", cfg)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=None)
    teacher = LamTeacher(TinyLam())
    reg = LatentRegularizer(64, teacher, REG, init_seed=seed + 1)
    return policy, pre, reg, teacher, adapt(policy)


def _vlm_groups(policy) -> dict[str, list[torch.nn.Parameter]]:
    vlm = policy.model.vlm_with_expert.get_vlm_model()
    groups = {f"text layer {i}": list(layer.parameters()) for i, layer in enumerate(vlm.text_model.layers)}
    groups["connector"] = list(vlm.connector.parameters())
    groups["text embeddings"] = list(vlm.text_model.embed_tokens.parameters())
    groups["vision tower"] = list(vlm.vision_model.parameters())
    return groups


@pytest.mark.parametrize("term", ["align", "dynamics"])
def test_each_auxiliary_loss_reaches_every_vlm_text_layer_and_the_connector(tiny_vlm, term):
    """L_align and L_policy-dyn update the query head and the VLM prefix (Sec. III); never the frozen teacher
    and never the action expert, which reads no ẑ."""
    policy, pre, reg, teacher, adapter = _setup(tiny_vlm)
    out = adapter.forward(pre(make_batch()))
    f_t, f_next = wrist_features()
    getattr(reg(out.prefix, out.prefix_mask, f_t, f_next, torch.ones(2, 2)), term).backward()
    groups = _vlm_groups(policy)
    assert len([g for g in groups if g.startswith("text layer")]) == TINY_TEXT_LAYERS
    for name, params in groups.items():
        norm = sum(float(p.grad.norm()) for p in params if p.grad is not None)
        assert norm > 0, f"L_{term} gives no gradient to the {name}"
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in reg.head.parameters())
    assert all(p.grad is None and not p.requires_grad for p in teacher.model.parameters())  # (c) frozen teacher
    expert = policy.model.vlm_with_expert.lm_expert
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in expert.parameters())
    adapter.close()


def test_trained_parts_follow_the_config(tiny_vlm):
    """Paper default: all θ; ``train_vlm=False`` is SmolVLA's own default (only the expert path trains)."""
    policy, *_, adapter = _setup(tiny_vlm)
    adapter.close()
    counts = trained_parameter_counts(policy)
    assert counts["trained_vlm_params"] > 0 and counts["trained_expert_params"] > 0
    assert all(p.requires_grad for p in policy.model.vlm_with_expert.get_vlm_model().parameters())
    frozen, *_, adapter = _setup(tiny_vlm, train_vlm=False, train_vision_encoder=False)
    adapter.close()
    assert trained_parameter_counts(frozen)["trained_vlm_params"] == 0
    text_only, *_, adapter = _setup(tiny_vlm, train_vision_encoder=False)
    adapter.close()
    vlm = text_only.model.vlm_with_expert.get_vlm_model()
    assert not any(p.requires_grad for p in vlm.vision_model.parameters())
    assert all(p.requires_grad for p in vlm.text_model.parameters())
    head = LatentRegularizer(64, LamTeacher(TinyLam()), REG).head
    assert trained_parameter_counts(policy, head)["trained_head_params"] == sum(p.numel() for p in head.parameters())


def _train(tiny_vlm, lam: float, steps: int = 6):
    policy, pre, reg, _, adapter = _setup(tiny_vlm)
    params = [p for p in [*policy.parameters(), *reg.parameters()] if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=3e-3)
    f_t, f_next = wrist_features()
    torch.manual_seed(123)  # the same flow-matching noise in both arms
    for step in range(steps):
        out = adapter.forward(pre(make_batch(seed=step)))
        terms = reg(out.prefix, out.prefix_mask, f_t, f_next, torch.ones(2, 2))
        stage2_loss(out.loss, terms, (lam, lam)).total.backward()
        opt.step()
        opt.zero_grad()
    adapter.close()
    policy.eval()
    obs = {k: v for k, v in pre(make_batch(seed=99)).items() if k != "action"}
    torch.manual_seed(7)  # the same denoising noise for both arms' actions
    with torch.no_grad():
        actions = policy.predict_action_chunk(obs)
    return policy, actions


def test_the_regularizer_changes_vlm_weights_and_held_out_actions(tiny_vlm):
    naive, naive_actions = _train(tiny_vlm, lam=0.0)
    ours, ours_actions = _train(tiny_vlm, lam=1.0)
    moved = [n for (n, a), (_, b) in zip(naive.named_parameters(), ours.named_parameters(), strict=True)
             if n.startswith("model.vlm_with_expert.vlm.model.text_model") and not torch.equal(a, b)]
    assert moved, "λ = 1 and λ = 0 left every VLM text weight identical"
    # measured over 6 updates: 5.9 % of the actions' spread with the VLM trained, 0.12 % with it frozen
    spread = float(naive_actions.std())
    assert float((ours_actions - naive_actions).abs().mean()) > 1e-2 * spread


def test_the_head_init_leaves_the_rng_stream_alone(tiny_vlm):
    """Ours builds the head, Naive may not: with ``init_seed`` the policy's noise stream is the same either way."""
    teacher = LamTeacher(TinyLam())
    torch.manual_seed(0)
    LatentRegularizer(64, teacher, REG, init_seed=5)
    with_head = torch.rand(4)
    torch.manual_seed(0)
    without_head = torch.rand(4)
    assert torch.equal(with_head, without_head)
    a = LatentRegularizer(64, teacher, REG, init_seed=5).head.state_dict()
    b = LatentRegularizer(64, teacher, REG, init_seed=5).head.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_set_trained_parts_maps_onto_lerobot_fields(tiny_vlm):
    cfg = tiny_smolvla_config(tiny_vlm, WRIST_KEYS)
    assert (cfg.train_expert_only, cfg.freeze_vision_encoder) == (False, False)
    set_trained_parts(cfg, train_vlm=False, train_vision_encoder=False)
    assert (cfg.train_expert_only, cfg.freeze_vision_encoder) == (True, True)
    from umibridge.policy.adapters import PolicyAdapterError

    with pytest.raises(PolicyAdapterError, match="vision tower"):  # LeRobot would freeze it anyway
        set_trained_parts(cfg, train_vlm=False, train_vision_encoder=True)


# ---- the trainer: controls, statistics, pretrained weights ----------------------------------------
@pytest.fixture(scope="module")
def world(policy_world):
    return policy_world


def _teacher(world):
    from umibridge.features.store import FeatureStore

    torch.manual_seed(123)
    return LamTeacher(TinyLam(feature_dim=FeatureStore(world["features"]).get("marvin", "left_wrist", 0).shape[-1]))


def _policy_weights(out) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(out / "policy" / "model.safetensors"))


def test_naive_equals_ours_at_lambda_zero_up_to_the_head(world, tmp_path):
    """The head (built only where the regularizer is on) shifts no RNG stream: at λ = 0 the arms coincide."""
    from test_policy_train import run_config

    from umibridge.policy import train

    naive = train.run(run_config(world, tmp_path / "naive", RegularizerConfig(enabled=False), teacher=None))
    zero = RegularizerConfig(head_width=32, lambda_align=0.0, lambda_dyn=0.0, warmup_steps=0, ramp_steps=0)
    ours = train.run(run_config(world, tmp_path / "zero", zero), teacher=_teacher(world))
    a, b = _policy_weights(tmp_path / "naive"), _policy_weights(tmp_path / "zero")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    for figures in (naive, ours):
        assert figures["trained_vlm_params"] > 0 and figures["trained_expert_params"] > 0
    assert naive["trained_vlm_params"] == ours["trained_vlm_params"]  # the same θ trains in every arm
    assert naive["trained_head_params"] == 0 < ours["trained_head_params"]


def test_normalisation_statistics_come_from_the_training_episodes_only(world, tmp_path):
    """A held-out robot episode's values cannot move the statistics the policy is normalised with."""
    import shutil

    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq
    from test_policy_train import mixture

    from umibridge.policy.data import Stage2Dataset

    datasets = tmp_path / "datasets"
    for name in ("hifi_umi", "marvin"):
        shutil.copytree(world["datasets"] / name, datasets / name)
    cfg = mixture(world, datasets=datasets, robot_held_out=1)
    before = Stage2Dataset(cfg)
    stats = before.stats()
    held_out = before.held_out
    for path in sorted((datasets / "marvin" / "data").rglob("*.parquet")):  # scale the held-out episode x100
        table = pq.read_table(path)
        held = np.isin(table.column("episode_index").to_numpy(), held_out)
        for key in ("action", "observation.state"):
            values = np.stack(table.column(key).to_numpy(zero_copy_only=False))
            values[held] *= 100.0
            column = pa.array(list(values.astype(np.float32)), type=table.schema.field(key).type)
            table = table.set_column(table.schema.get_field_index(key), key, column)
        pq.write_table(table, path)
    after = Stage2Dataset(cfg).stats()
    for key in ("action", "observation.state"):
        for stat in ("mean", "std", "min", "max"):
            np.testing.assert_array_equal(stats[key][stat], after[key][stat])
    # and they are not LeRobot's whole-dataset statistics, which include the held-out episode
    meta = before.datasets["robot"].meta.stats["action"]["mean"]
    train_only = Stage2Dataset(mixture(world, umi_weight=0.0, robot_held_out=1)).stats()["action"]["mean"]
    assert not np.allclose(np.asarray(meta), train_only)


def test_post_training_starts_from_a_pretrained_policy_folder(world, tmp_path):
    """``--policy.pretrained_path`` loads the weights it names, then post-trains them with the regularizer."""
    from test_policy_train import run_config

    from umibridge.policy import train
    from umibridge.policy.config_policy import PolicySpec

    naive = train.run(run_config(world, tmp_path / "base", RegularizerConfig(enabled=False), teacher=None))
    base = Path(naive["policy"])
    cfg = run_config(world, tmp_path / "post", policy=PolicySpec(pretrained_path=str(base)))
    loaded = train.build_policy(cfg, torch.device("cpu"))
    saved = _policy_weights(tmp_path / "base")
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in saved.items())
    figures = train.run(cfg, teacher=_teacher(world))
    assert figures["pretrained_path"] == str(base) and figures["trained_vlm_params"] > 0
    assert "loss_align" in figures["final"]


def test_a_pretrained_hub_id_is_read_from_the_cache_offline(world, tmp_path, monkeypatch):
    """A hub id goes through the Hugging Face cache (offline here): cached, it loads; absent, a one-line error."""
    import shutil

    from huggingface_hub import constants
    from test_policy_train import run_config

    from umibridge.policy import train
    from umibridge.policy.config_policy import PolicySpec

    naive = train.run(run_config(world, tmp_path / "base", RegularizerConfig(enabled=False), teacher=None))
    cache = tmp_path / "hub"
    snapshot = cache / "models--local--tiny-smolvla" / "snapshots" / ("0" * 40)
    shutil.copytree(naive["policy"], snapshot)
    (cache / "models--local--tiny-smolvla" / "refs").mkdir()
    (cache / "models--local--tiny-smolvla" / "refs" / "main").write_text("0" * 40)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    assert train.resolve_pretrained("local/tiny-smolvla") == snapshot
    cfg = run_config(world, tmp_path / "post", RegularizerConfig(enabled=False), teacher=None,
                     policy=PolicySpec(pretrained_path="local/tiny-smolvla"))
    assert train.run(cfg)["pretrained_path"] == "local/tiny-smolvla"
    with pytest.raises(train.PretrainedPolicyError, match="HF_HUB_OFFLINE") as e:
        train.resolve_pretrained("lerobot/not-cached-here")
    assert "\n" not in str(e.value)
    with pytest.raises(train.PretrainedPolicyError, match="does not exist"):
        train.resolve_pretrained(str(tmp_path / "no" / "such" / "folder"))
