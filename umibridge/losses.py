"""Torch losses shared by Stage 1 (LAM) and Stage 2 (policy) trainers.

Kept out of :mod:`umibridge.geometry` so that data-only stages never import torch.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

FEATURE_LOSS_BETA = 0.2
"""beta in l_f(a, b) = |a - b|_1 + beta (1 - cos(a, b)) (docs/method.md, Eq. 3)."""


def rot6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """Gram-Schmidt 6-D (first two ROWS) to rotation matrix, differentiable; ``(..., 6) -> (..., 3, 3)``."""
    a1, a2 = d6[..., :3], d6[..., 3:6]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-2)


def geodesic_distance(R1: torch.Tensor, R2: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """SO(3) geodesic angle in [0, pi] between ``(..., 3, 3)`` batches.

    Uses ``atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2)`` of ``R = R1^T R2`` rather than
    ``acos``: acos has an infinite gradient at 0 and pi, atan2 stays finite everywhere
    except the exact identity, which ``eps`` guards.
    """
    R = R1.transpose(-1, -2) @ R2
    cos = (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    vee = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = torch.sqrt((vee * vee).sum(-1) + eps * eps) / 2.0
    return torch.atan2(sin, cos.clamp(-1.0, 1.0))


def huber(pred: torch.Tensor, target: torch.Tensor, delta: float = 1.0, reduction: str = "mean") -> torch.Tensor:
    """Huber loss (smooth L1 scaled by ``delta``), as used for translation and gripper terms."""
    return F.huber_loss(pred, target, delta=delta, reduction=reduction)


def feature_residual_loss(
    pred: torch.Tensor, target: torch.Tensor, beta: float = FEATURE_LOSS_BETA, reduction: str = "mean"
) -> torch.Tensor:
    """l_f(a, b) = ||a - b||_1 + beta (1 - cos(a, b)) over the last dim (docs/method.md, Eq. 3: beta = 0.2).

    The L1 term is the mean absolute error over the feature dimension so that the two terms
    have comparable scale for any feature width D.

    Args:
        pred: predicted feature residuals ``(..., D)``.
        target: true residuals ``(..., D)``.
        beta: weight of the cosine term.
        reduction: "mean", "sum" or "none" over the leading dims.
    """
    l1 = (pred - target).abs().mean(-1)
    cos = F.cosine_similarity(pred, target, dim=-1, eps=1e-8)
    loss = l1 + beta * (1.0 - cos)
    if reduction == "none":
        return loss
    if reduction == "sum":
        return loss.sum()
    if reduction == "mean":
        return loss.mean()
    raise ValueError(f"unknown reduction {reduction!r}")
