"""The Stage 2 regularizer's speed paths compute what the plain paths compute: target cache, head attention."""

from __future__ import annotations

import torch
from torch import nn

from umibridge.lam.model import LamModelConfig, LatentActionModel
from umibridge.policy.regularizer import LatentRegularizer, QueryHead, RegularizerConfig
from umibridge.policy.teacher import LamTeacher, TargetCache

GRID, DIM, WIDTH = 4, 8, 16


def make_teacher(cache_bytes: int = 1 << 20) -> LamTeacher:
    torch.manual_seed(0)
    lam = LatentActionModel(LamModelConfig(feature_dim=DIM, grid=GRID, token_grid=2, width=16, latent_dim=12))
    return LamTeacher(lam, cache_bytes=cache_bytes)


def features(batch: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 2, GRID, GRID, DIM, generator=g), torch.randn(batch, 2, GRID, GRID, DIM, generator=g)


def test_keyed_targets_equal_recomputed_ones_and_are_computed_once():
    teacher = make_teacher()
    f_t, f_next = features(3, 0)
    arm = torch.tensor([0, 1, 1])
    keys = [("robot", 0, 5, 15, 0), ("robot", 0, 5, 15, 1), ("umi", 2, 7, 17, 1)]
    plain_z = teacher.wrist_latent(f_t[:, 0], f_next[:, 0], arm)
    plain_delta = teacher.residual_target(f_t[:, 0], f_next[:, 0])
    for _ in range(2):
        z = teacher.wrist_latent(f_t[:, 0], f_next[:, 0], arm, keys)
        delta = teacher.residual_target(f_t[:, 0], f_next[:, 0], keys)
        assert torch.allclose(z, plain_z, atol=1e-6) and torch.allclose(delta, plain_delta, atol=1e-6)
        assert not z.requires_grad and not delta.requires_grad
    assert (teacher.latent_cache.misses, teacher.latent_cache.hits) == (3, 3)
    # a batch mixing seen and unseen keys computes only the unseen rows, in their places
    mixed = teacher.wrist_latent(f_t[:, 0], f_next[:, 0], arm, [keys[2], ("umi", 9, 0, 10, 0), keys[0]])
    assert torch.allclose(mixed[0], plain_z[2], atol=1e-6) and torch.allclose(mixed[2], plain_z[0], atol=1e-6)
    assert teacher.latent_cache.misses == 4


def test_target_cache_stays_within_its_budget():
    cache = TargetCache(max_bytes=2 * 4 * 4)  # two rows of four float32
    cpu = torch.device("cpu")
    rows = cache.lookup(list(range(3)), lambda i: i.float()[:, None].expand(-1, 4), cpu)
    assert rows[:, 0].tolist() == [0.0, 1.0, 2.0]
    assert len(cache) == 2 and cache.bytes == 32
    again = cache.lookup([2, 0], lambda i: i.float()[:, None].expand(-1, 4) + 10, cpu)  # 2 was never stored
    assert again[:, 0].tolist() == [10.0, 0.0]


def test_regularizer_with_sample_keys_gives_the_same_losses_and_gradients():
    teacher = make_teacher()
    torch.manual_seed(1)
    reg = LatentRegularizer(WIDTH, teacher, RegularizerConfig(head_width=16, head_heads=2, gamma=0.1))
    prefix = torch.randn(3, 5, WIDTH)
    prefix_mask = torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1], [1, 1, 0, 0, 0]], dtype=torch.bool)
    f_t, f_next = features(3, 2)
    arm_mask = torch.tensor([[1, 0], [1, 1], [0, 1]], dtype=torch.float32)
    sample_keys = torch.tensor([[0, 4, 14], [1, 4, 14], [0, 9, 19]])
    results = []
    for keys in (None, sample_keys, sample_keys):  # plain, first visit (fills the cache), cache hit
        reg.zero_grad(set_to_none=True)
        terms = reg(prefix, prefix_mask, f_t, f_next, arm_mask, keys)
        (terms.align + terms.dynamics).backward()
        results.append((terms.align.detach(), terms.dynamics.detach(), [p.grad.clone() for p in reg.parameters()]))
    assert teacher.latent_cache.hits == 4 and teacher.latent_cache.misses == 4  # 4 active arms
    for align, dynamics, grads in results[1:]:
        assert torch.allclose(align, results[0][0], atol=1e-6) and torch.allclose(dynamics, results[0][1], atol=1e-6)
        assert all(torch.allclose(g, g0, atol=1e-6) for g, g0 in zip(grads, results[0][2], strict=True))


def test_query_head_attention_equals_torch_multihead_attention():
    torch.manual_seed(0)
    head = QueryHead(WIDTH, 12, num_arms=2, width=16, layers=2, heads=4)
    prefix = torch.randn(3, 7, WIDTH)
    mask = torch.ones(3, 7, dtype=torch.bool)
    mask[0, 4:] = False
    ours = head(prefix, mask)
    keys = head.proj_in(prefix)
    q = head.queries.unsqueeze(0).expand(3, -1, -1)
    for block in head.blocks:  # the reference: nn.MultiheadAttention's own forward on the same weights
        kv = block.norm_kv(keys)
        attn: nn.MultiheadAttention = block.attn
        q = q + attn(block.norm_q(q), kv, kv, key_padding_mask=~mask, need_weights=False)[0]
        q = q + block.mlp(block.norm_mlp(q))
    assert torch.allclose(ours, head.proj_out(head.norm_out(q)), atol=1e-6)


def test_precompute_caches_every_active_arm_identically_and_freezes():
    f_t, f_next = features(5, 3)
    mask = torch.tensor([[1, 1], [0, 1], [0, 0], [1, 0], [1, 1]], dtype=torch.float32)
    samples = [{"wrist.f_t": f_t[i], "wrist.f_next": f_next[i], "wrist.mask": mask[i],
                "wrist.key": torch.tensor([7, 0, i, i + 10])} for i in range(5)]
    caches = []
    for batch_size in (2, 2):  # two runs over the same samples
        teacher = make_teacher()
        assert teacher.precompute(iter(samples), batch_size=batch_size) == 6
        caches.append(teacher)
    a, b = caches
    for key in a.latent_cache._rows:
        assert torch.equal(a.latent_cache._rows[key], b.latent_cache._rows[key])
        assert torch.equal(a.residual_cache._rows[key], b.residual_cache._rows[key])
    plain = a.wrist_latent(f_t[:, 1], f_next[:, 1], torch.ones(5, dtype=torch.long))
    assert torch.allclose(a.latent_cache._rows[(7, 0, 4, 14, 1)], plain[4], atol=1e-6)
    a.wrist_latent(f_t[:1, 0], f_next[:1, 0], torch.zeros(1, dtype=torch.long), [(7, 0, 9, 19, 0)])
    assert len(a.latent_cache) == 6  # frozen: an unseen key is computed, not stored
