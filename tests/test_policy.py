"""Stage 2 regularizer on a real tiny SmolVLA: frozen teacher, gradients, λ schedule, masks, export."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
from torch import nn

from umibridge.config import ConfigError
from umibridge.policy.adapters import PolicyAdapterError, adapt, make_policy, pi05_available
from umibridge.policy.export import ExportError, save_policy_folder
from umibridge.policy.regularizer import LatentRegularizer, RegularizerConfig, ramp_weight, stage2_loss
from umibridge.policy.teacher import LamTeacher, TeacherLoadError, load_teacher
from umibridge.policy.tiny_smolvla import (
    SMOLVLA_VLM_LAYERS,
    SMOLVLM2_500M,
    TINY_VLM,
    build_tiny_vlm,
    tiny_smolvla_config,
)

WRIST_KEYS = ("observation.images.left_wrist", "observation.images.right_wrist")
FEATURE_DIM = 24
LATENT_DIM = 16


class TinyLam(nn.Module):
    """A small real Stage 1 model with the LAM's interface (per-arm IDM latents, slot-conditioned FDM).

    Features of any shape ``(N, *F)`` are flattened; ``feature_dim`` is their flattened width.
    """

    views = ("ego", "head", "wrist")

    def __init__(self, feature_dim: int = FEATURE_DIM, latent_dim: int = LATENT_DIM) -> None:
        super().__init__()
        self.latent_dim = latent_dim
        self.idm = nn.Sequential(nn.Linear(2 * feature_dim, 32), nn.GELU(), nn.Linear(32, 2 * latent_dim))
        self.view_embedding = nn.Embedding(len(self.views), 8)
        self.slot_embedding = nn.Parameter(torch.randn(2, latent_dim))
        self.fdm = nn.Sequential(nn.Linear(feature_dim + latent_dim + 8, 32), nn.GELU(), nn.Linear(32, feature_dim))
        self.dropout = nn.Dropout(0.5)  # must be off in the frozen teacher

    def encode(self, f_t: torch.Tensor, f_next: torch.Tensor) -> torch.Tensor:
        x = torch.cat([f_t.flatten(1), f_next.flatten(1)], -1)
        return self.dropout(self.idm(x)).unflatten(-1, (2, self.latent_dim))

    def predict_residual(self, f_t, z, view, slots=None):
        slots = torch.ones(2, dtype=torch.bool) if slots is None else slots
        slots = slots.expand(z.shape[0], -1) if slots.ndim == 1 else slots  # (2,) for all rows or (N, 2) per row
        lat = ((z + self.slot_embedding) * slots[:, :, None]).sum(1)
        e = self.view_embedding.weight[self.views.index(view)].expand(f_t.shape[0], -1)
        return self.fdm(torch.cat([f_t.flatten(1), lat, e], -1)).view_as(f_t)

    def residual_target(self, f_t, f_next):
        return f_next - f_t


def make_batch(batch_size: int = 2, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    batch = {k: torch.rand(batch_size, 3, 64, 64, generator=g) for k in WRIST_KEYS}
    batch["observation.state"] = torch.randn(batch_size, 20, generator=g)
    batch["action"] = torch.randn(batch_size, 10, 20, generator=g)
    batch["task"] = ["fold the shirt", "put the snack in the tray"][:batch_size]
    return batch


def wrist_features(batch_size: int = 2, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch_size, 2, FEATURE_DIM, generator=g), torch.randn(batch_size, 2, FEATURE_DIM, generator=g)


@pytest.fixture(scope="module")
def tiny_vlm(tmp_path_factory):
    return build_tiny_vlm(tmp_path_factory.mktemp("tiny_vlm"))


@pytest.fixture
def policy_setup(tiny_vlm):
    """A fresh tiny SmolVLA, its processors, adapter and a regularizer with a frozen TinyLam teacher."""
    from lerobot.policies.factory import make_pre_post_processors

    torch.manual_seed(0)
    cfg = tiny_smolvla_config(tiny_vlm, WRIST_KEYS)
    policy = make_policy("smolvla", cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=None)
    teacher = LamTeacher(TinyLam())
    reg = LatentRegularizer(64, teacher, RegularizerConfig(head_width=32, warmup_steps=0, ramp_steps=0))
    adapter = adapt(policy)
    yield {"cfg": cfg, "policy": policy, "pre": pre, "post": post, "teacher": teacher, "reg": reg, "adapter": adapter}
    adapter.close()


@pytest.mark.parametrize(("sizes", "image_tokens"), [(TINY_VLM, 4), (SMOLVLM2_500M, 64)])
def test_vlm_folder_has_the_requested_sizes(tmp_path, sizes, image_tokens):
    """The folder SmolVLA reads describes exactly the requested VLM (the bench's real-size policy uses it)."""
    import json

    from transformers import AutoConfig

    folder = build_tiny_vlm(tmp_path / "vlm", sizes=sizes)
    cfg = AutoConfig.from_pretrained(folder)
    text, vision = cfg.text_config, cfg.vision_config
    assert (text.hidden_size, text.intermediate_size, text.num_hidden_layers) == (
        sizes.text_hidden, sizes.text_intermediate, sizes.text_layers)
    assert (text.num_attention_heads, text.num_key_value_heads, text.head_dim) == (
        sizes.text_heads, sizes.text_kv_heads, sizes.text_hidden // sizes.text_heads)
    assert text.vocab_size == (sizes.text_vocab or text.vocab_size)
    assert (vision.hidden_size, vision.num_hidden_layers, vision.image_size, cfg.scale_factor) == (
        sizes.vision_hidden, sizes.vision_layers, sizes.image_size, sizes.scale_factor)
    assert sizes.image_tokens == image_tokens
    assert json.loads((folder / "processor_config.json").read_text())["image_seq_len"] == image_tokens
    smolvla = tiny_smolvla_config(folder, WRIST_KEYS, image_size=sizes.image_size)
    assert smolvla.resize_imgs_with_padding == (sizes.image_size, sizes.image_size)


def test_smolvla_base_sized_policy_builds(tmp_path):
    """The bench's headline policy is a stock SmolVLA of smolvla_base's size (~450 M parameters).

    As the paper trains it, every parameter but the unused LM head is trained; with SmolVLA's own
    defaults (VLM and vision tower frozen) ~100 M are.
    """
    from umibridge.policy.adapters import set_trained_parts, trained_parameter_counts

    cfg = tiny_smolvla_config(build_tiny_vlm(tmp_path / "vlm", sizes=SMOLVLM2_500M), WRIST_KEYS, chunk_size=50,
                              num_steps=10, text_layers=SMOLVLA_VLM_LAYERS, image_size=SMOLVLM2_500M.image_size)
    policy = make_policy("smolvla", cfg)
    total = sum(p.numel() for p in policy.parameters())
    counts = trained_parameter_counts(policy)
    lm_head = policy.model.vlm_with_expert.vlm.lm_head.weight.numel()
    assert 440e6 < total < 460e6 and counts["trained_vlm_params"] + counts["trained_expert_params"] == total - lm_head
    assert len(policy.model.vlm_with_expert.get_vlm_model().text_model.layers) == SMOLVLA_VLM_LAYERS
    set_trained_parts(cfg, train_vlm=False, train_vision_encoder=False)  # SmolVLA's defaults
    frozen = trained_parameter_counts(make_policy("smolvla", cfg))
    assert frozen["trained_vlm_params"] == 0 and 90e6 < frozen["trained_expert_params"] < 110e6, frozen


def test_lambda_schedule_paper_defaults():
    cfg = RegularizerConfig()
    assert (cfg.warmup_steps, cfg.ramp_steps, cfg.lambda_align, cfg.lambda_dyn) == (3000, 2000, 1.0, 1.0)
    got = {s: ramp_weight(s, 1.0, cfg.warmup_steps, cfg.ramp_steps) for s in (0, 2999, 3000, 4000, 5000, 5001, 60000)}
    assert got == {0: 0.0, 2999: 0.0, 3000: 0.0, 4000: 0.5, 5000: 1.0, 5001: 1.0, 60000: 1.0}
    assert ramp_weight(3500, 2.0, 3000, 2000) == pytest.approx(0.5)
    assert ramp_weight(10, 1.0, 10, 0) == 1.0  # no ramp: a step change at the end of warm-up


def test_regularizer_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="divisible"):
        RegularizerConfig(head_width=30, head_heads=4)
    with pytest.raises(ConfigError, match=">= 0"):
        RegularizerConfig(gamma=-1.0)
    with pytest.raises(ConfigError, match="use_align or use_dynamics"):
        RegularizerConfig(use_align=False, use_dynamics=False)


def test_adapter_gives_loss_and_prefix_of_the_same_forward(policy_setup):
    s = policy_setup
    out = s["adapter"].forward(s["pre"](make_batch()))
    assert out.loss.ndim == 0 and out.loss.requires_grad
    # 2 wrist cameras x 4 image tokens + language + 1 state token, width 64
    assert out.prefix.shape[0] == 2 and out.prefix.shape[2] == 64 and out.prefix.shape[1] > 9
    assert out.prefix_mask.dtype == torch.bool and out.prefix_mask.shape == out.prefix.shape[:2]
    assert not out.prefix_mask.all()  # the shorter instruction is padded
    s["adapter"].close()
    assert "embed_prefix" not in vars(s["policy"].model)  # the policy is left as LeRobot built it


def test_frozen_teacher_gets_no_gradient_and_z_hat_gets_dynamics_gradient(policy_setup):
    s = policy_setup
    out = s["adapter"].forward(s["pre"](make_batch()))
    f_t, f_next = wrist_features()
    terms = s["reg"](out.prefix, out.prefix_mask, f_t, f_next, torch.ones(2, 2))
    terms.z_hat.retain_grad()
    terms.dynamics.backward()
    assert all(p.grad is None and not p.requires_grad for p in s["teacher"].model.parameters())
    assert terms.z_hat.grad is not None and terms.z_hat.grad.abs().sum() > 0
    assert all(p.grad is not None for p in s["reg"].head.parameters())
    # through H_t into the policy's trainable prefix path (state_proj feeds the prefix)
    assert s["policy"].model.state_proj.weight.grad.abs().sum() > 0
    # the teacher is outside every module tree: never saved, never optimised
    assert not any(k.startswith("teacher") for k in s["reg"].state_dict())
    assert s["teacher"].model not in list(s["reg"].modules())


def test_align_target_carries_no_graph(policy_setup):
    s = policy_setup
    f_t, f_next = wrist_features()
    f_t.requires_grad_(True)
    z_star = s["teacher"].wrist_latent(f_t[:, 0], f_next[:, 0], torch.tensor([0, 1]))
    assert not z_star.requires_grad and z_star.shape == (2, LATENT_DIM)
    s["teacher"].model.train()  # a stray .train() must not turn dropout on in the target
    again = s["teacher"].wrist_latent(f_t[:, 0], f_next[:, 0], torch.tensor([0, 1]))
    assert torch.equal(z_star, again) and not s["teacher"].model.training


def test_wrist_residual_puts_each_latent_in_its_own_arm_slot(policy_setup):
    teacher = policy_setup["teacher"]
    f_t, _ = wrist_features(batch_size=3)
    z = torch.randn(3, LATENT_DIM, requires_grad=True)
    arm = torch.tensor([1, 0, 1])
    mixed = teacher.wrist_residual(f_t[:, 0], z, arm)
    for i, k in enumerate(arm.tolist()):
        slots = torch.zeros(2, 2, LATENT_DIM)
        slots[0, k] = z[i].detach()
        one = teacher.model.predict_residual(f_t[i:i + 1, 0], slots[:1], "wrist", torch.arange(2) == k)
        assert torch.allclose(mixed[i:i + 1], one, atol=1e-6)
    mixed.sum().backward()
    assert z.grad.abs().sum(-1).gt(0).all()


@pytest.mark.skipif(importlib.util.find_spec("umibridge.lam.model") is None,
                    reason="the Stage 1 model (umibridge.lam.model) is not on this branch yet")
def test_load_teacher_from_a_stage1_checkpoint(tmp_path):
    from safetensors.torch import save_file

    from umibridge.io import atomic_write_json

    lam = importlib.import_module("umibridge.lam.model")  # by name: absent until the Stage 1 model is merged
    model = lam.LatentActionModel(lam.LamModelConfig(feature_dim=8, grid=4, token_grid=2, width=16, latent_dim=12))
    step = tmp_path / "checkpoints/step_0000003"
    step.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(step / "model.safetensors"))
    atomic_write_json(step / "state.json", {"model_config": model.config_dict(), "config": {"delta_s": 1.0}})
    atomic_write_json(tmp_path / "checkpoints/latest.json", {"step": 3, "path": step.name})
    teacher = load_teacher(tmp_path)
    assert teacher.latent_dim == 12 and teacher.delta_s == 1.0
    assert all(not p.requires_grad for p in teacher.model.parameters())
    f_t, f_next = torch.randn(3, 4, 4, 8), torch.randn(3, 4, 4, 8)
    arm = torch.tensor([0, 1, 1])
    z = teacher.wrist_latent(f_t, f_next, arm)
    assert torch.allclose(z, model.eval().encode(f_t, f_next)[torch.arange(3), arm], atol=1e-5)  # fast path differs
    z_hat = torch.randn(3, 12, requires_grad=True)
    pred = teacher.wrist_residual(f_t, z_hat, arm)
    assert pred.shape == teacher.residual_target(f_t, f_next).shape
    for i, k in enumerate(arm.tolist()):  # one batched call == one call per row with only its arm's slot
        in_slot = torch.zeros(1, 2, 12)
        in_slot[0, k] = z_hat[i].detach()
        one = teacher.model.predict_residual(f_t[i:i + 1], in_slot, "wrist", torch.arange(2) == k)
        assert torch.allclose(pred[i:i + 1], one, atol=1e-6)
    pred.sum().backward()
    assert z_hat.grad is not None and all(p.grad is None for p in teacher.model.parameters())


def test_masked_arms_contribute_exactly_zero(policy_setup):
    s = policy_setup
    out = s["adapter"].forward(s["pre"](make_batch()))
    prefix = out.prefix.detach()
    f_t, f_next = wrist_features()
    mask = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    base = s["reg"](prefix, out.prefix_mask, f_t, f_next, mask)
    # Whatever sits in a masked arm's features (even NaN) changes nothing.
    f_t2, f_next2 = f_t.clone(), f_next.clone()
    f_t2[0, 1] = float("nan")
    f_next2[1, 0] = 1e6
    f_t2.requires_grad_(True)
    other = s["reg"](prefix, out.prefix_mask, f_t2, f_next2, mask)
    assert torch.equal(base.align, other.align) and torch.equal(base.dynamics, other.dynamics)
    other.dynamics.backward()
    assert torch.all(f_t2.grad[0, 1] == 0) and torch.all(f_t2.grad[1, 0] == 0)
    # No active arm: both terms are exactly zero, yet every head parameter still gets a gradient.
    s["reg"].zero_grad()
    none = s["reg"](prefix, out.prefix_mask, f_t, f_next, torch.zeros(2, 2))
    assert none.align.item() == 0.0 and none.dynamics.item() == 0.0 and none.active_arms == 0
    (none.align + none.dynamics).backward()
    assert all(p.grad is not None and p.grad.abs().sum() == 0 for p in s["reg"].head.parameters())
    # Sum over arms, mean over the batch: one active arm per sample = mean of the two per-arm terms.
    single = s["reg"](prefix[:1], out.prefix_mask[:1], f_t[:1], f_next[:1], mask[:1])
    assert single.align.item() == pytest.approx(
        2 * base.align.item() - s["reg"](prefix[1:], out.prefix_mask[1:], f_t[1:], f_next[1:], mask[1:]).align.item(),
        rel=1e-5)


def test_stage2_loss_weights_and_naive_cotraining(policy_setup):
    s = policy_setup
    out = s["adapter"].forward(s["pre"](make_batch()))
    f_t, f_next = wrist_features()
    terms = s["reg"](out.prefix, out.prefix_mask, f_t, f_next, torch.ones(2, 2))
    full = stage2_loss(out.loss, terms, (1.0, 0.5))
    expect = out.loss + terms.align + 0.5 * terms.dynamics
    assert full.total.item() == pytest.approx(expect.item())
    assert set(full.metrics) >= {"loss", "loss_R", "loss_align", "loss_policy_dyn", "lambda_align", "lambda_dyn"}
    naive = stage2_loss(out.loss, None, (0.0, 0.0))
    assert naive.total is out.loss and naive.metrics["loss"] == naive.metrics["loss_R"]
    warm = RegularizerConfig(warmup_steps=3000, ramp_steps=2000, use_align=False)
    reg = LatentRegularizer(64, s["teacher"], warm)
    assert reg.weights(0) == (0.0, 0.0) and reg.weights(4000) == (0.0, 0.5)


def test_saved_policy_is_stock_and_runs_select_action(policy_setup, tmp_path):
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    s = policy_setup
    params = list(s["policy"].parameters()) + list(s["reg"].parameters())
    opt = torch.optim.AdamW([p for p in params if p.requires_grad], lr=1e-3)
    f_t, f_next = wrist_features()
    for step in range(2):
        out = s["adapter"].forward(s["pre"](make_batch(seed=step)))
        terms = s["reg"](out.prefix, out.prefix_mask, f_t, f_next, torch.ones(2, 2))
        stage2_loss(out.loss, terms, s["reg"].weights(step)).total.backward()
        opt.step()
        opt.zero_grad()
    s["adapter"].close()
    folder = save_policy_folder(s["policy"], tmp_path / "policy", s["pre"], s["post"])
    trained = s["policy"].state_dict()
    combined = {**trained, **{f"head.{k}": v for k, v in s["reg"].head.state_dict().items()}}
    loaded = SmolVLAPolicy.from_pretrained(folder, strict=True)
    saved = loaded.state_dict()
    assert set(saved) == {k for k in combined if not k.startswith("head.")}
    assert all(torch.equal(saved[k], trained[k]) for k in saved)
    pre, post = make_pre_post_processors(loaded.config, pretrained_path=str(folder))
    obs = {k: v[:1] for k, v in make_batch().items() if k != "action"}
    obs["task"] = ["fold the shirt"]
    action = post(loaded.select_action(pre(obs)))
    assert action.shape == (1, 20) and torch.isfinite(action).all()


def test_export_refuses_a_policy_carrying_the_head(policy_setup, tmp_path):
    s = policy_setup
    s["policy"].head = s["reg"].head  # as if someone registered the head on the policy
    with pytest.raises(ExportError, match="training-only"):
        save_policy_folder(s["policy"], tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_teacher_rejects_non_lam_and_missing_checkpoint(tmp_path):
    with pytest.raises(TeacherLoadError, match="lacks"):
        LamTeacher(nn.Linear(2, 2))
    with pytest.raises(TeacherLoadError, match="no Stage 1 checkpoint"):
        load_teacher(tmp_path / "missing")


def test_unknown_policy_type_is_named():
    with pytest.raises(PolicyAdapterError, match="unknown policy type"):
        make_policy("act", None)


def test_pi05_that_does_not_import_says_how_to_install(monkeypatch):
    """LeRobot 0.7 builds pi0.5 on stock transformers (its ``pi`` extra): a failing import names that extra."""
    import sys

    monkeypatch.setitem(sys.modules, "lerobot.policies.pi05.modeling_pi05", None)  # `import` now raises ImportError
    ok, reason = pi05_available()
    assert not ok and "lerobot[pi]" in reason
    with pytest.raises(PolicyAdapterError, match=r"pip install 'lerobot\[pi\]"):
        make_policy("pi05", None)


def test_pi05_adapter_gives_prefix(tmp_path):
    """The stock PI05Policy at the tiny sizes (umibridge.policy.tiny_pi05): H_t is PaliGemma's prefix stream."""
    from umibridge.policy.tiny_pi05 import TINY_PI05, build_tiny_paligemma, tiny_pi05_config

    cfg = tiny_pi05_config(build_tiny_paligemma(tmp_path / "tiny_pi05"), WRIST_KEYS[:1])
    policy = make_policy("pi05", cfg)
    adapter = adapt(policy)
    side = TINY_PI05.image_size
    tokens = torch.ones(1, 8, dtype=torch.long)
    batch = {WRIST_KEYS[0]: torch.rand(1, 3, side, side), "observation.language.tokens": tokens,
             "observation.language.attention_mask": torch.tensor([[True] * 6 + [False] * 2]),
             "action": torch.randn(1, 10, 20)}
    out = adapter.forward(batch)
    # one camera's 4 image tokens + 8 language tokens (the state is in the prompt), PaliGemma's width
    assert out.prefix.shape == (1, TINY_PI05.image_tokens + 8, TINY_PI05.vlm_width)
    assert out.prefix_mask.tolist() == [[True] * (TINY_PI05.image_tokens + 6) + [False] * 2]
    assert out.loss.requires_grad and adapter.hidden_size == TINY_PI05.vlm_width
    adapter.close()
    assert "embed_prefix" not in vars(policy.model)


PIPELINES = Path(__file__).parents[1] / "pipelines"


def test_policy_presets_parse_and_validate():
    """Every preset decodes into PolicyTrainConfig and passes its validation (draccus.load, as --config_path)."""
    import draccus

    from umibridge.policy.config_policy import PolicyTrainConfig

    presets = sorted(PIPELINES.glob("policy_*.yaml"))
    assert len(presets) >= 10
    for path in presets:
        with open(path) as f:
            cfg = draccus.load(PolicyTrainConfig, f)
        assert cfg.regularizer.enabled == (cfg.teacher is not None), path.name
        if "robot_only" in path.name:
            assert cfg.data.weights() == {"robot": 1.0}
        if "umi_only" in path.name:
            assert cfg.data.weights() == {"umi": 1.0}
        if "budget25" in path.name:
            assert cfg.data.robot_budget == 0.25
        if "transfer" in path.name:
            assert cfg.data.umi_only_tasks


def test_train_policy_cli_rejects_a_regularizer_without_teacher(capsys):
    from umibridge.policy.cli import main

    with pytest.raises(SystemExit) as e:
        main(["--steps", "2"])
    assert e.value.code == 2 and "teacher" in capsys.readouterr().err
