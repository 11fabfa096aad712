"""The Stage 1 latent action model: IDM Q_φ, FDM F_ω and the linear action decoder D_U.

* ``encode(f_t, f_next) -> z (B, 2, d)``: the IDM reads one token per patch of the cached pooled
  grid, ``[f_t, f_{t+Δ} − f_t]`` projected, plus a position embedding, and one learned query
  token per arm (left, right); the query outputs are the per-arm latents. It is
  view-agnostic (no view embedding): a head or ego view yields both arms' latents, a wrist view
  is read at its own arm's query.
* ``predict_residual(f_t, z, view, slots) -> Δf̂ (B, g², D)``: the FDM reads the tokens of f_t,
  the view embedding e_v (v in E, UH, UW) and one token per present arm latent (``slots``
  marks which of the two arm slots are filled: a wrist view fills only its own).
* ``decode_actions(z) -> (…, H, 10)``: D_U, one linear map per latent to the arm's chunk
  ``[dp, r6d, g]`` per step, with dp and g in normalised units (``ActionNormalizer``).

Inputs are the store's pooled grids ``(B, n, n, D)``; the model average-pools them to its own
``token_grid`` (a divisor of n) first, and its residual targets live on that grid too.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from umibridge.geometry import ARM_DIM, ARM_ORDER
from umibridge.lam.losses import stage1_losses
from umibridge.losses import geodesic_distance, rot6d_to_matrix

MIN_ANGLE_SCALE = 0.01  # rad (~0.6 degrees): an arm that never turns keeps its rotation term finite and small
VIEWS = ("ego", "head", "wrist")
"""View embeddings e_v: EgoDex head camera (E), UMI head (UH), UMI wrist (UW)."""


class ModelConfigError(ValueError):
    """Model sizes that do not fit together (token grid not dividing the cache grid...)."""


@dataclass
class LamModelConfig:
    """Sizes of the LAM (presets in :mod:`umibridge.lam.config_lam`).

    Attributes:
        feature_dim: D of the cached patch features (32 for the tiny encoder, 768 for ViT-B/14).
        grid: side n of the cached pooled grid.
        token_grid: side g of the grid the model reads (average-pooled from n; n % g == 0).
        width: transformer width.
        latent_dim: d of each per-arm latent z.
        idm_layers / fdm_layers: transformer depth of Q_φ / F_ω.
        heads: attention heads.
        mlp_ratio: feed-forward width / width.
        horizon: H, steps of the decoded action chunk.
    """

    feature_dim: int = 32
    grid: int = 16
    token_grid: int = 4
    width: int = 64
    latent_dim: int = 64
    idm_layers: int = 2
    fdm_layers: int = 2
    heads: int = 4
    mlp_ratio: int = 4
    horizon: int = 10

    def __post_init__(self) -> None:
        if self.grid % self.token_grid:
            raise ModelConfigError(f"token_grid {self.token_grid} must divide the cached grid {self.grid}")
        if self.width % self.heads:
            raise ModelConfigError(f"width {self.width} must be a multiple of heads {self.heads}")


def _transformer(cfg: LamModelConfig, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(cfg.width, cfg.heads, cfg.mlp_ratio * cfg.width, dropout=0.0,
                                       activation="gelu", batch_first=True, norm_first=True)
    return nn.TransformerEncoder(layer, layers, norm=nn.LayerNorm(cfg.width), enable_nested_tensor=False)


def encoder_forward(encoder: nn.TransformerEncoder, x: torch.Tensor) -> torch.Tensor:
    """``encoder(x)`` for the pre-norm, GELU, dropout-free layers of :func:`_transformer`, in plain ops.

    Bit-identical to calling the module (tested), and faster: ``nn.MultiheadAttention``'s argument
    checks and mask handling are per-call overhead at the LAM's sizes. Measured on one CPU thread
    beside a running ``make demo``, 2 FDM layers over 16 rows x 17 tokens of width 64: forward +
    backward 23.6 -> 18.4 ms, which Stage 2 pays at every update (the backward through the frozen
    FDM) and Stage 1 twice per view.

    Args:
        encoder: a stack built by :func:`_transformer` (no attention mask, no dropout).
        x: ``(B, N, W)`` tokens.
    """
    for layer in encoder.layers:
        attn, width = layer.self_attn, x.shape[-1]
        heads = attn.num_heads
        y = F.layer_norm(x, (width,), layer.norm1.weight, layer.norm1.bias, layer.norm1.eps)
        qkv = F.linear(y, attn.in_proj_weight, attn.in_proj_bias).unflatten(-1, (3, heads, width // heads))
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # 3 x (B, heads, N, W / heads)
        out = F.scaled_dot_product_attention(q, k, v)
        x = x + F.linear(out.transpose(1, 2).flatten(2), attn.out_proj.weight, attn.out_proj.bias)
        y = F.layer_norm(x, (width,), layer.norm2.weight, layer.norm2.bias, layer.norm2.eps)
        x = x + layer.linear2(F.gelu(layer.linear1(y)))
    return encoder.norm(x)


class ActionNormalizer(nn.Module):
    """Per-(arm, step) mean and std of dp (3) and g (1), and the RMS rotation angle, fitted on training chunks.

    Huber on metres would be almost quadratic and vanishing (dp is centimetres per step);
    normalising puts every dimension at unit scale, which is also the scale errors are reported in.
    ``angle`` is the same unit for the rotation: the root-mean-square geodesic angle of the chunk's
    rotation at each step (L_U's rotation term divides its geodesic error by it; r6d itself stays
    raw, since Gram–Schmidt reads it). All are buffers, saved with the model.
    """

    def __init__(self, horizon: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(len(ARM_ORDER), horizon, 4))
        self.register_buffer("std", torch.ones(len(ARM_ORDER), horizon, 4))
        self.register_buffer("angle", torch.ones(len(ARM_ORDER), horizon))

    @staticmethod
    def linear_part(u: torch.Tensor) -> torch.Tensor:
        """``[dp, g]`` of ``(..., 10)`` chunks."""
        return torch.cat([u[..., :3], u[..., 9:10]], -1)

    def fit(self, chunks: torch.Tensor) -> None:
        """Fit on ``(N, 2, H, 10)`` chunks."""
        lin = self.linear_part(chunks.double())
        self.mean.copy_(lin.mean(0).float())
        self.std.copy_(lin.std(0).clamp_min(1e-4).float())
        rot = rot6d_to_matrix(chunks[..., 3:9].double())
        angle = geodesic_distance(torch.eye(3, dtype=rot.dtype).expand_as(rot), rot)
        self.angle.copy_(angle.pow(2).mean(0).sqrt().clamp_min(MIN_ANGLE_SCALE).float())

    def normalize(self, u: torch.Tensor, arm: int | slice = slice(None)) -> torch.Tensor:
        """``(…, H, 10)`` chunks with dp, g normalised (r6d untouched); ``arm`` picks the stats."""
        mean, std = self.mean[arm], self.std[arm]
        lin = (self.linear_part(u) - mean) / std
        return torch.cat([lin[..., :3], u[..., 3:9], lin[..., 3:4]], -1)

    def denormalize(self, u: torch.Tensor, arm: int | slice = slice(None)) -> torch.Tensor:
        """Inverse of :meth:`normalize`."""
        mean, std = self.mean[arm], self.std[arm]
        lin = self.linear_part(u) * std + mean
        return torch.cat([lin[..., :3], u[..., 3:9], lin[..., 3:4]], -1)


class LatentActionModel(nn.Module):
    """Q_φ, F_ω and D_U (see the module docstring).

    Args:
        cfg: sizes.
    """

    def __init__(self, cfg: LamModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        tokens, w = cfg.token_grid**2, cfg.width
        # ---- IDM Q_phi
        self.idm_in = nn.Linear(2 * cfg.feature_dim, w)  # per patch: [f_t, f_{t+delta} - f_t]
        self.idm_pos = nn.Parameter(torch.randn(1, tokens, w) * 0.02)
        self.arm_queries = nn.Parameter(torch.randn(len(ARM_ORDER), w) * 0.02)
        self.idm = _transformer(cfg, cfg.idm_layers)
        self.to_latent = nn.Linear(w, cfg.latent_dim)
        # ---- FDM F_omega
        self.fdm_in = nn.Linear(cfg.feature_dim, w)
        self.fdm_pos = nn.Parameter(torch.randn(1, tokens, w) * 0.02)
        self.view_embedding = nn.Embedding(len(VIEWS), w)
        self.from_latent = nn.Linear(cfg.latent_dim, w)
        self.arm_slots = nn.Parameter(torch.randn(len(ARM_ORDER), w) * 0.02)
        self.fdm = _transformer(cfg, cfg.fdm_layers)
        self.fdm_out = nn.Linear(w, cfg.feature_dim)
        # ---- D_U (linear)
        self.action_decoder = nn.Linear(cfg.latent_dim, cfg.horizon * ARM_DIM)
        # Start D_U at the mean chunk (zero normalised dp and g, identity rotation): a random bias is a
        # random rotation (~1.5 rad of geodesic error), and removing that error first drove every
        # latent to one constant (measured: latent std over a batch 0.07 -> 0.01 in 30 updates).
        with torch.no_grad():
            self.action_decoder.weight.mul_(0.1)
            self.action_decoder.bias.copy_(torch.tensor([0.0, 0, 0, 1, 0, 0, 0, 1, 0, 0]).repeat(cfg.horizon))
        self.action_norm = ActionNormalizer(cfg.horizon)

    def config_dict(self) -> dict:
        """The sizes, for checkpoints."""
        return asdict(self.cfg)

    def tokens(self, f: torch.Tensor) -> torch.Tensor:
        """``(B, n, n, D)`` cached grid -> ``(B, g², D)`` tokens on the model's grid (average pool)."""
        b, n, _, d = f.shape
        if n != self.cfg.grid or d != self.cfg.feature_dim:
            raise ModelConfigError(f"features {tuple(f.shape[1:])} do not match the model "
                                   f"({self.cfg.grid}, {self.cfg.grid}, {self.cfg.feature_dim})")
        g = self.cfg.token_grid
        k = n // g
        if k == 1:
            return f.float().reshape(b, g * g, d)
        # avg_pool2d over a channels-first view: 12x faster on CPU than a mean over the reshaped (k, k) axes
        # (measured in the Stage 2 update, where this runs five times), equal to it within 2e-7
        pooled = F.avg_pool2d(f.float().permute(0, 3, 1, 2), k)
        return pooled.flatten(2).transpose(1, 2)

    def residual_target(self, f_t: torch.Tensor, f_next: torch.Tensor) -> torch.Tensor:
        """Δf = f_{t+Δ} − f_t on the model's token grid, ``(B, g², D)``."""
        return self.tokens(f_next) - self.tokens(f_t)

    def encode(self, f_t: torch.Tensor, f_next: torch.Tensor) -> torch.Tensor:
        """Q_φ: per-arm latents ``(B, 2, d)`` (left, right) from one view's ``(t, t+Δ)`` grids."""
        now = self.tokens(f_t)
        x = self.idm_in(torch.cat([now, self.tokens(f_next) - now], -1)) + self.idm_pos
        q = self.arm_queries.expand(x.shape[0], -1, -1)
        out = encoder_forward(self.idm, torch.cat([q, x], 1))
        return self.to_latent(out[:, : len(ARM_ORDER)])

    def predict_residual(
        self, f_t: torch.Tensor, z: torch.Tensor, view: str, slots: torch.Tensor | None = None
    ) -> torch.Tensor:
        """F_ω: Δf̂ ``(B, g², D)`` from f_t, the arm latents ``z (B, 2, d)`` and the view embedding.

        Args:
            f_t: ``(B, n, n, D)`` cached grid at t.
            z: ``(B, 2, d)`` latents in arm slots (left, right).
            view: one of :data:`VIEWS`.
            slots: ``(2,)`` bool, which arm slots are present (default both); absent slots are
                dropped from the sequence, so their content cannot matter. ``(B, 2)`` bool gives
                each row its own present slots (the same number in every row), so rows with
                different arms share one call.
        """
        x = self.fdm_in(self.tokens(f_t)) + self.fdm_pos
        lat = self.from_latent(z) + self.arm_slots
        if slots is not None:  # absent slots leave the sequence entirely, so they cannot matter
            slots = torch.as_tensor(slots, dtype=torch.bool, device=lat.device)
            if slots.ndim == 1:
                lat = lat[:, slots]
            else:
                present = slots.sum(1)
                if bool((present != present[0]).any()):
                    raise ModelConfigError("per-row slots must have the same number of present arms in every row")
                lat = lat[slots].reshape(lat.shape[0], int(present[0]), lat.shape[-1])
        seq = torch.cat([lat, x], 1) + self.view_embedding.weight[VIEWS.index(view)]
        return self.fdm_out(encoder_forward(self.fdm, seq)[:, lat.shape[1]:])

    def forward(self, source: str, features: dict, actions: torch.Tensor | None, arm_mask: torch.Tensor,
                variant: str = "full", weights=None) -> dict[str, torch.Tensor]:
        """The L_S1 terms of one batch (:func:`umibridge.lam.losses.stage1_losses`); DDP calls this."""
        return stage1_losses(self, source, features, actions, arm_mask, variant, weights)

    def decode_actions(self, z: torch.Tensor) -> torch.Tensor:
        """D_U: ``(…, d) -> (…, H, 10)`` chunk, dp and g normalised (``action_norm.denormalize`` for metres)."""
        return self.action_decoder(z).unflatten(-1, (self.cfg.horizon, ARM_DIM))


def parameter_count(model: nn.Module) -> dict[str, int]:
    """Trainable parameters per part (idm, fdm, action_decoder) and in total."""
    parts = {"idm": ("idm", "idm_in", "idm_pos", "arm_queries", "to_latent"),
             "fdm": ("fdm", "fdm_in", "fdm_pos", "view_embedding", "from_latent", "arm_slots", "fdm_out"),
             "action_decoder": ("action_decoder",)}
    out = {k: 0 for k in parts}
    for name, p in model.named_parameters():
        top = name.split(".")[0]
        for part, prefixes in parts.items():
            if top in prefixes:
                out[part] += p.numel()
    out["total"] = sum(out.values())
    return out
