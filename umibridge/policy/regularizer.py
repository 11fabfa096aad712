"""The Stage 2 regularizer: query head P_psi over H_t, L_align, L_policy-dyn and the lambda schedule.

    ẑ_{t,k} = P_psi(H_t, q_k)                                   (one learned query per arm)
    L_align      = E[ Σ_k m_{t,k} (1 − cos(ẑ, z*) + γ ‖ẑ − z*‖²) ]
    L_policy-dyn = E[ Σ_k m_{t,k} ℓ_f(F_omega(f^W_{t,k}, ẑ_{t,k}, e_UW), Δf^W_{t,k}) ]
    L_S2 = L_R + λ_A L_align + λ_D L_policy-dyn

ẑ is never an input of the action expert: the head only reads H_t, so dropping it at export
leaves the stock policy. E[·] is the batch mean of the per-sample sum over arms; a masked arm
(m = 0) is not computed at all, so it contributes exactly zero and no gradient.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from umibridge.config import ConfigError
from umibridge.losses import FEATURE_LOSS_BETA, feature_residual_loss
from umibridge.policy.teacher import FrozenTeacher


@dataclass
class RegularizerConfig:
    """Query head and loss weights."""

    enabled: bool = True
    """False = Naive Co-training (L_R only; no head is built)."""
    use_align: bool = True
    """include L_align (False: an ablation with L_policy-dyn alone)."""
    use_dynamics: bool = True
    """include L_policy-dyn (False: an ablation with L_align alone)."""
    head_width: int = 256
    """width of the query head's attention (H_t is projected to it)."""
    head_layers: int = 2
    """cross-attention layers (two in the paper)."""
    head_heads: int = 4
    """attention heads per layer."""
    gamma: float = 0.0
    """weight of ‖ẑ − z*‖² in L_align. The paper only states γ ≥ 0; 0 keeps the scale-free cosine term alone (the
    squared norm of a 512-D latent grows with its scale)."""
    beta: float = FEATURE_LOSS_BETA
    """cosine weight in ℓ_f (0.2, as Stage 1)."""
    lambda_align: float = 1.0
    """final λ_A."""
    lambda_dyn: float = 1.0
    """final λ_D."""
    warmup_steps: int = 3000
    """updates with L_R alone (3k in the paper)."""
    ramp_steps: int = 2000
    """updates over which λ rises linearly 0 → final (2k in the paper)."""

    def __post_init__(self) -> None:
        if self.head_width <= 0 or self.head_layers <= 0 or self.head_heads <= 0:
            raise ConfigError("head_width, head_layers and head_heads must be positive")
        if self.head_width % self.head_heads:
            raise ConfigError(f"head_width {self.head_width} is not divisible by head_heads {self.head_heads}")
        if min(self.gamma, self.beta, self.lambda_align, self.lambda_dyn) < 0:
            raise ConfigError("gamma, beta, lambda_align and lambda_dyn must be >= 0")
        if self.warmup_steps < 0 or self.ramp_steps < 0:
            raise ConfigError("warmup_steps and ramp_steps must be >= 0")
        if self.enabled and not (self.use_align or self.use_dynamics):
            raise ConfigError("an enabled regularizer needs use_align or use_dynamics (or set enabled=false)")


def ramp_weight(step: int, final: float, warmup_steps: int, ramp_steps: int) -> float:
    """λ at update ``step`` (0-based): 0 for ``step < warmup``, then linear to ``final`` over ``ramp`` updates.

    With the paper's 3k / 2k: λ(0) = λ(2999) = λ(3000) = 0, λ(4000) = final / 2, λ(≥5000) = final.
    """
    if step < warmup_steps:
        return 0.0
    if ramp_steps == 0:
        return float(final)
    return float(final) * min(1.0, (step - warmup_steps) / ramp_steps)


class CrossAttentionBlock(nn.Module):
    """Pre-norm cross-attention of the arm queries over H_t, then an MLP, both residual.

    The weights live in an ``nn.MultiheadAttention`` (its state-dict layout), but the forward
    calls the projections and ``scaled_dot_product_attention`` directly: the same result bit for
    bit, with ~17 % less time in the head's forward and backward (its input checks and mask
    conversions are per-op overhead at Stage 2's 2-query size; measured on one CPU thread).
    """

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(width)
        self.norm_kv = nn.LayerNorm(width)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm_mlp = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width))

    def forward(self, queries: Tensor, keys: Tensor, attend: Tensor) -> Tensor:
        """``(B, K, W), (B, L, W), (B, 1, 1, L) bool (True = real token) -> (B, K, W)``."""
        attn, width = self.attn, queries.shape[-1]
        q = F.linear(self.norm_q(queries), attn.in_proj_weight[:width], attn.in_proj_bias[:width])
        k, v = F.linear(self.norm_kv(keys), attn.in_proj_weight[width:], attn.in_proj_bias[width:]).chunk(2, -1)

        def split(x: Tensor) -> Tensor:  # (B, N, W) -> (B, heads, N, W / heads)
            return x.unflatten(-1, (attn.num_heads, width // attn.num_heads)).transpose(1, 2)

        out = F.scaled_dot_product_attention(split(q), split(k), split(v), attn_mask=attend)
        queries = queries + F.linear(out.transpose(1, 2).flatten(2), attn.out_proj.weight, attn.out_proj.bias)
        return queries + self.mlp(self.norm_mlp(queries))


class QueryHead(nn.Module):
    """P_psi: one learned query per arm, cross-attending over the real tokens of H_t, to ẑ ∈ R^latent_dim.

    Args:
        prefix_width: width D of H_t.
        latent_dim: width of ẑ (the teacher's latent, 512 in the paper).
        num_arms: number of arms (queries).
        width: attention width.
        layers: number of cross-attention blocks.
        heads: attention heads.
    """

    def __init__(self, prefix_width: int, latent_dim: int, num_arms: int = 2, width: int = 256, layers: int = 2,
                 heads: int = 4) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_arms, width) * width**-0.5)
        self.proj_in = nn.Linear(prefix_width, width)
        self.blocks = nn.ModuleList(CrossAttentionBlock(width, heads) for _ in range(layers))
        self.norm_out = nn.LayerNorm(width)
        self.proj_out = nn.Linear(width, latent_dim)

    def forward(self, prefix: Tensor, prefix_mask: Tensor) -> Tensor:
        """``(B, L, D), (B, L) bool (True = real token) -> (B, num_arms, latent_dim)``."""
        keys = self.proj_in(prefix.float())  # H_t is bf16 under autocast / load_vlm_weights; the head is fp32
        q = self.queries.unsqueeze(0).expand(prefix.shape[0], -1, -1)
        attend = prefix_mask.bool()[:, None, None, :]  # every query and head sees the same real tokens
        for block in self.blocks:
            q = block(q, keys, attend)
        return self.proj_out(self.norm_out(q))


@dataclass
class RegularizerTerms:
    """The unweighted regularizer terms of one batch and the head's prediction."""

    align: Tensor
    dynamics: Tensor
    z_hat: Tensor
    active_arms: int


class LatentRegularizer(nn.Module):
    """The trainable query head plus the frozen teacher (held outside the module tree, never saved).

    Args:
        prefix_width: width of H_t.
        teacher: the frozen Stage 1 teacher.
        config: head sizes and loss options.
        num_arms: arms per sample.
        init_seed: initialise the head from its own generator seeded with this, leaving the caller's
            torch RNG exactly where it was (None: from the global RNG, advancing it). Stage 2 passes
            one, so that Naive Co-training (no head) and Ours start from the same policy weights and
            draw the same flow-matching noise: they differ by the regularizer alone. Built from the
            global RNG, the head's init shifted the noise stream of every later update (Ours and
            Dynamics-Only both 0.003 from Naive in every column, with the regularizer unable to act).
    """

    def __init__(self, prefix_width: int, teacher: FrozenTeacher, config: RegularizerConfig, num_arms: int = 2,
                 init_seed: int | None = None) -> None:
        super().__init__()
        self.config = config

        def build() -> QueryHead:
            return QueryHead(prefix_width, teacher.latent_dim, num_arms, config.head_width, config.head_layers,
                             config.head_heads)

        if init_seed is None:
            self.head = build()
        else:
            # built on CPU: only the CPU generator is seeded (torch.manual_seed would reseed CUDA's too)
            with torch.random.fork_rng(devices=[]):
                torch.default_generator.manual_seed(init_seed)
                self.head = build()
        self.__dict__["teacher"] = teacher  # bypasses nn.Module registration: not a submodule, not in state_dict

    def forward(self, prefix: Tensor, prefix_mask: Tensor, f_t: Tensor, f_next: Tensor, arm_mask: Tensor,
                sample_keys: Tensor | None = None) -> RegularizerTerms:
        """L_align and L_policy-dyn of a batch.

        Args:
            prefix: H_t ``(B, L, D)`` from the policy forward.
            prefix_mask: ``(B, L)`` bool, True = real token.
            f_t: wrist features at t per arm, ``(B, K, *F)``.
            f_next: wrist features at t + Δ, same shape.
            arm_mask: ``(B, K)`` activity mask m_{t,k} (0/1 or bool).
            sample_keys: ``(B, C)`` integers naming which cached rows each sample read (the same
                key must mean the same features); with them the frozen teacher's targets are
                computed once per (sample, arm) and then read from its cache.
        """
        z_hat = self.head(prefix, prefix_mask)
        batch, arms = z_hat.shape[:2]
        # Rows of the flattened (sample, arm) axis, in the order (b, k) of the active arms: a gather
        # by one index is ~10x cheaper than boolean or tuple indexing of the 5-D feature tensors on CPU.
        flat = arm_mask.bool().reshape(-1).nonzero().squeeze(1)
        if not flat.numel():
            # Zero-valued but graph-connected: every head parameter gets a (zero) gradient even in a
            # batch with no active arm, which DDP's gradient reducer requires. With an active arm the
            # enabled term(s) already reach every head parameter, so the trick is only built here.
            zero = z_hat.sum() * 0.0
            return RegularizerTerms(align=zero, dynamics=zero, z_hat=z_hat, active_arms=0)
        align = dynamics = z_hat.new_zeros(())  # a disabled term (ablation); the enabled one carries the graph
        everything = flat.numel() == batch * arms
        pick = (lambda x: x.flatten(0, 1)) if everything else (lambda x: x.flatten(0, 1).index_select(0, flat))
        z_sel, arm = pick(z_hat), flat % arms
        f_t_sel, f_next_sel = pick(f_t).float(), pick(f_next).float()
        keys = None
        if sample_keys is not None:
            owners = sample_keys.reshape(batch, -1)[flat // arms].tolist()
            keys = [(*owner, k) for owner, k in zip(owners, arm.tolist(), strict=True)]
        if self.config.use_align:
            z_star = self.teacher.wrist_latent(f_t_sel, f_next_sel, arm, keys)
            per_arm = 1.0 - F.cosine_similarity(z_sel, z_star, dim=-1)
            if self.config.gamma:
                per_arm = per_arm + self.config.gamma * (z_sel - z_star).pow(2).sum(-1)
            align = per_arm.sum() / batch
        if self.config.use_dynamics:
            delta_hat = self.teacher.wrist_residual(f_t_sel, z_sel, arm)
            target = self.teacher.residual_target(f_t_sel, f_next_sel, keys)
            per_arm = feature_residual_loss(delta_hat, target, beta=self.config.beta, reduction="none")
            dynamics = per_arm.reshape(per_arm.shape[0], -1).mean(-1).sum() / batch
        return RegularizerTerms(align=align, dynamics=dynamics, z_hat=z_hat, active_arms=int(flat.numel()))

    def weights(self, step: int) -> tuple[float, float]:
        """(λ_A, λ_D) at update ``step``; a disabled term has weight 0."""
        c = self.config
        lam_a = ramp_weight(step, c.lambda_align, c.warmup_steps, c.ramp_steps) if c.use_align else 0.0
        lam_d = ramp_weight(step, c.lambda_dyn, c.warmup_steps, c.ramp_steps) if c.use_dynamics else 0.0
        return lam_a, lam_d


@dataclass
class StageTwoLoss:
    """L_S2 of one batch and its parts (floats for logging)."""

    total: Tensor
    metrics: dict[str, float]


def stage2_loss(policy_loss: Tensor, terms: RegularizerTerms | None, weights: tuple[float, float]) -> StageTwoLoss:
    """L_S2 = L_R + λ_A L_align + λ_D L_policy-dyn (``terms=None``: L_R alone, Naive Co-training)."""
    metrics = {"loss_R": float(policy_loss.detach())}
    if terms is None:
        metrics["loss"] = metrics["loss_R"]
        return StageTwoLoss(total=policy_loss, metrics=metrics)
    lam_a, lam_d = weights
    total = policy_loss + lam_a * terms.align + lam_d * terms.dynamics
    metrics.update(
        loss=float(total.detach()),
        loss_align=float(terms.align.detach()),
        loss_policy_dyn=float(terms.dynamics.detach()),
        lambda_align=lam_a,
        lambda_dyn=lam_d,
        active_arms=float(terms.active_arms),
    )
    return StageTwoLoss(total=total, metrics=metrics)
