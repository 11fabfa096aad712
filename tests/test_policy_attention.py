"""The attention diagnostic: action-query attention over the head camera's tokens, two checkpoints side by side."""

from __future__ import annotations

import pytest
import torch

from umibridge.policy.attention import AttentionError, _probabilities, attention_figure, head_camera_attention

CAMERAS = ("observation.images.head", "observation.images.left_wrist")


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Two tiny SmolVLA folders (different weights) and a frame."""
    from lerobot.policies.factory import make_pre_post_processors

    from umibridge.policy.adapters import make_policy
    from umibridge.policy.export import save_policy_folder
    from umibridge.policy.tiny_smolvla import build_tiny_vlm, tiny_smolvla_config

    root = tmp_path_factory.mktemp("attention")
    cfg = tiny_smolvla_config(build_tiny_vlm(root / "vlm", corpus=["fold the shirt"]), CAMERAS)
    folders = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        pre, post = make_pre_post_processors(cfg, dataset_stats=None)
        folders.append(save_policy_folder(make_policy("smolvla", cfg), root / f"ckpt{seed}", pre, post))
    g = torch.Generator().manual_seed(0)
    frame = {k: torch.rand(3, 64, 64, generator=g) for k in CAMERAS}
    frame.update({"observation.state": torch.randn(20, generator=g), "task": "fold the shirt"})
    return folders, frame


def test_recomputed_probabilities_are_the_attention_smolvla_applies(checkpoints):
    from umibridge.policy.attention import load_policy

    policy, _ = load_policy(checkpoints[0][0])
    model = policy.model.vlm_with_expert
    heads, kv_heads, dim = model.num_attention_heads, model.num_key_value_heads, 16
    q, k, v = torch.randn(2, 5, heads, dim), torch.randn(2, 7, kv_heads, dim), torch.randn(2, 7, kv_heads, dim)
    mask = torch.rand(2, 5, 7) > 0.3
    mask[..., 0] = True
    out = model.eager_attention_forward(mask, 2, dim, q, k, v)
    probs = _probabilities(mask, dim, q, k, heads, kv_heads)
    mine = torch.einsum("bhqk,bkhd->bqhd", probs, v.repeat_interleave(heads // kv_heads, dim=2)).reshape(2, 5, -1)
    assert torch.allclose(out, mine, atol=1e-5)


def test_head_attention_map_and_side_by_side_png(checkpoints, tmp_path):
    from umibridge.policy.attention import load_policy

    folders, frame = checkpoints
    policy, pre = load_policy(folders[0])
    obs = {k: v for k, v in frame.items() if k.startswith("observation.")}
    obs["task"] = frame["task"]
    grid = head_camera_attention(policy, pre(obs), layer=1, head=0)
    assert grid.shape == (1, 2, 2)  # the tiny vision tower gives 4 tokens per 64x64 image
    assert (grid >= 0).all() and 0 < grid.sum() <= 1 + 1e-6
    assert "eager_attention_forward" not in policy.model.vlm_with_expert.__dict__  # unwrapped afterwards
    with pytest.raises(AttentionError, match="layer"):
        head_camera_attention(policy, pre(obs), layer=99, head=0)
    png = attention_figure(folders, frame, tmp_path / "attention.png", layer=1, head=0, labels=["naive", "ours"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
