"""The Stage 1 objective L_S1 = L_dyn + L_U + λ_HW L_HW + λ_EH L_EH (docs/method.md, docs/lam.md).

Each batch is one source, so each call computes the terms that source carries:

* ``umi``: L_dyn on the head and both wrists, L_U on the head latents (both arms) and each wrist's
  latent (its own arm), L_HW's four exchange terms (head↔left, head↔right, both directions;
  never wrist↔wrist);
* ``ego``: L_dyn on the ego view;
* ``paired``: L_EH's two directions (UMI head FDM driven by the ego latents, ego FDM driven by
  the UMI head latents).

Per-arm terms are multiplied by the arm's activity mask and averaged over the batch size (not
over the active count), so an idle arm contributes exactly zero loss and zero gradient, and the
mean over DDP ranks of per-rank losses equals the loss of the concatenated batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from umibridge.geometry import ARM_ORDER
from umibridge.lam.config_lam import VARIANTS
from umibridge.losses import FEATURE_LOSS_BETA, feature_residual_loss, geodesic_distance, huber, rot6d_to_matrix

WRIST_VIEWS = ("left_wrist", "right_wrist")  # index = arm index in ARM_ORDER


@dataclass
class LossWeights:
    """λ's of L_S1 and L_U (the paper's λ_HW = λ_EH = 1; λ_p, λ_r, λ_g default 1).

    Attributes:
        position / rotation / gripper: λ_p, λ_r, λ_g of L_U.
        hw / eh: λ_HW, λ_EH.
        huber_delta: δ of the Huber terms (on normalised dp and g, and on the scaled rotation angle).
        rotation_loss: ``scaled`` (default): Huber of the geodesic angle d_SO(3)(R̂, R) divided by the
            training chunks' RMS angle at that step (``ActionNormalizer.angle``), the unit dp and g are
            scored in; ``geodesic``: the angle itself, in radians.
    """

    position: float = 1.0
    rotation: float = 1.0
    gripper: float = 1.0
    hw: float = 1.0
    eh: float = 1.0
    huber_delta: float = 1.0
    rotation_loss: str = "scaled"
    feature_l1: str = "mean"


def feature_loss(pred: torch.Tensor, target: torch.Tensor, l1: str = "mean",
                 beta: float = FEATURE_LOSS_BETA) -> torch.Tensor:
    """ℓ_f(a, b) = ||a − b||_1 + β(1 − cos(a, b)) of each token's D-vector: ``(..., D) -> (...)``.

    ``l1="sum"`` is the paper's ||.||_1 (summed over the D features); ``"mean"`` divides it by D
    (:func:`umibridge.losses.feature_residual_loss`, the two terms then of comparable scale for any D).
    The cosine is per token in both (docs/lam.md, "Loss forms").
    """
    if l1 == "mean":
        return feature_residual_loss(pred, target, beta=beta, reduction="none")
    if l1 == "sum":
        cos = torch.nn.functional.cosine_similarity(pred, target, dim=-1, eps=1e-8)
        return (pred - target).abs().sum(-1) + beta * (1.0 - cos)
    raise ValueError(f"unknown feature_l1 {l1!r}; expected 'mean' or 'sum'")


def residual_loss(model, f_t: torch.Tensor, f_next: torch.Tensor, z: torch.Tensor, view: str,
                  slots: torch.Tensor | None = None, l1: str = "mean") -> torch.Tensor:
    """Per-sample ℓ_f(F_ω(f_t, z, e_v), Δf), averaged over the tokens: ``(B,)`` (``l1``: see :func:`feature_loss`)."""
    pred = model.predict_residual(f_t, z, view, slots)
    return feature_loss(pred, model.residual_target(f_t, f_next), l1).mean(-1)


def action_loss(model, z: torch.Tensor, target: torch.Tensor, arm: int, w: LossWeights) -> torch.Tensor:
    """Per-sample L_U of one arm: λ_p Huber(dp) + λ_r d_SO(3)(R̂, R) + λ_g Huber(g), mean over H: ``(B,)``.

    Args:
        model: the LAM (its D_U and action normalisation).
        z: ``(B, d)`` latent of the arm.
        target: ``(B, H, 10)`` the arm's chunk in metres / raw r6d.
        arm: index into :data:`ARM_ORDER` (picks the normalisation stats).
        w: the λ's and the Huber δ.
    """
    pred = model.decode_actions(z)
    goal = model.action_norm.normalize(target, arm)
    dp = huber(pred[..., :3], goal[..., :3], delta=w.huber_delta, reduction="none").mean(-1)
    rot = geodesic_distance(rot6d_to_matrix(pred[..., 3:9]), rot6d_to_matrix(goal[..., 3:9]))
    if w.rotation_loss not in ("scaled", "geodesic"):
        raise ValueError(f"unknown rotation_loss {w.rotation_loss!r}; expected 'scaled' or 'geodesic'")
    if w.rotation_loss == "scaled":
        # Why not radians: wrist turns within Δ are ~0.03-0.2 rad (demo world), so the raw angle is an L1
        # loss far below its Huber neighbours, whose minimiser is the conditional MEDIAN rotation, the
        # identity wherever turns are sparse: held-out rotation error stayed at the mean-action level
        # (docs/lam.md, "Rotation scale"). In units of its RMS the angle is regressed like dp and g.
        scaled = rot / model.action_norm.angle[arm]
        rot = huber(scaled, torch.zeros_like(scaled), delta=w.huber_delta, reduction="none")
    grip = huber(pred[..., 9], goal[..., 9], delta=w.huber_delta, reduction="none")
    return (w.position * dp + w.rotation * rot + w.gripper * grip).mean(-1)


def swap_arm_latent(z: torch.Tensor, arm: int, value: torch.Tensor) -> torch.Tensor:
    """``z`` with arm slot ``arm`` replaced by ``value`` (the other arm keeps its own latent)."""
    parts = [value if a == arm else z[:, a] for a in range(len(ARM_ORDER))]
    return torch.stack(parts, 1)


def arm_slot(arm: int) -> torch.Tensor:
    """``(2,)`` bool: only arm slot ``arm`` present (a wrist view's FDM sees its own arm's latent alone)."""
    return torch.tensor([a == arm for a in range(len(ARM_ORDER))])


def carries_terms(variant: str, source: str) -> bool:
    """Whether a ``source`` batch has any term of L_S1 under ``variant`` (a ``paired`` batch has none without L_EH).

    Every variant draws the same batches (equal budgets: the same UMI batches in the same order); the trainer skips
    the update of a batch that carries no term of its variant instead of drawing another source in its place.
    """
    use_dyn, use_u, use_hw, use_eh = VARIANTS[variant]
    if source == "umi":
        return use_dyn or use_u or use_hw
    if source == "ego":
        return use_dyn
    if source == "paired":
        return use_eh
    raise ValueError(f"unknown source {source!r}")


def stage1_losses(model, source: str, features: dict[str, tuple[torch.Tensor, torch.Tensor]],
                  actions: torch.Tensor | None, arm_mask: torch.Tensor, variant: str = "full",
                  weights: LossWeights | None = None) -> dict[str, torch.Tensor]:
    """The terms of L_S1 a batch of ``source`` carries, and their weighted sum under ``total``.

    Args:
        model: a :class:`~umibridge.lam.model.LatentActionModel` (or its DDP wrapper's module).
        source: ``umi``, ``ego`` or ``paired``.
        features: view -> ``(f_t, f_{t+Δ})`` ``(B, n, n, D)`` (see :class:`~umibridge.lam.sampling.Batch`).
        actions: ``(B, 2, H, 10)`` for ``umi``.
        arm_mask: ``(B, 2)`` activity of (left, right).
        variant: one of :data:`VARIANTS`.
        weights: the λ's.

    Returns:
        ``{term: scalar}`` with ``total``; terms a variant switches off are absent.
    """
    use_dyn, use_u, use_hw, use_eh = VARIANTS[variant]
    w = weights or LossWeights()
    l1 = w.feature_l1
    terms: dict[str, torch.Tensor] = {}
    if source == "ego":
        f_t, f_n = features["ego"]
        terms["dyn_ego"] = residual_loss(model, f_t, f_n, model.encode(f_t, f_n), "ego", l1=l1).mean()
    elif source == "paired":
        if use_eh:
            (e_t, e_n), (h_t, h_n) = features["ego"], features["head"]
            z_e, z_h = model.encode(e_t, e_n), model.encode(h_t, h_n)
            terms["eh_ego_to_head"] = w.eh * residual_loss(model, h_t, h_n, z_e, "head", l1=l1).mean()
            terms["eh_head_to_ego"] = w.eh * residual_loss(model, e_t, e_n, z_h, "ego", l1=l1).mean()
    elif source == "umi":
        terms.update(_umi_terms(model, features, actions, arm_mask, use_u, use_hw, w))
    else:
        raise ValueError(f"unknown source {source!r}")
    if not use_dyn:
        terms = {k: v for k, v in terms.items() if not k.startswith("dyn")}
    ref = next(iter(features.values()))[0]
    terms["total"] = sum(terms.values()) if terms else ref.new_zeros(()).float()
    return terms


def _umi_terms(model, features, actions, arm_mask, use_u: bool, use_hw: bool, w: LossWeights):
    h_t, h_n = features["head"]
    batch = h_t.shape[0]
    l1 = w.feature_l1
    z_head = model.encode(h_t, h_n)
    terms = {"dyn_head": residual_loss(model, h_t, h_n, z_head, "head", l1=l1).mean()}
    dyn_wrist, act_head, act_wrist, hw_to_wrist, hw_to_head = ([] for _ in range(5))
    for arm, view in enumerate(WRIST_VIEWS):
        m = arm_mask[:, arm]
        w_t, w_n = features[view]
        z_wrist = model.encode(w_t, w_n)[:, arm]  # a wrist view is read at its own arm's query
        own = swap_arm_latent(z_head, arm, z_wrist)
        dyn_wrist.append(m * residual_loss(model, w_t, w_n, own, "wrist", arm_slot(arm), l1))
        if use_u:
            act_head.append(m * action_loss(model, z_head[:, arm], actions[:, arm], arm, w))
            act_wrist.append(m * action_loss(model, z_wrist, actions[:, arm], arm, w))
        if use_hw:  # latent exchange: the head's latent of this arm drives the wrist FDM, and back
            hw_to_wrist.append(m * residual_loss(model, w_t, w_n, z_head, "wrist", arm_slot(arm), l1))
            hw_to_head.append(m * residual_loss(model, h_t, h_n, own, "head", l1=l1))
    terms["dyn_wrist"] = torch.stack(dyn_wrist).sum(0).sum() / batch
    if use_u:
        terms["act_head"] = torch.stack(act_head).sum(0).sum() / batch
        terms["act_wrist"] = torch.stack(act_wrist).sum(0).sum() / batch
    if use_hw:
        terms["hw_head_to_wrist"] = w.hw * torch.stack(hw_to_wrist).sum(0).sum() / batch
        terms["hw_wrist_to_head"] = w.hw * torch.stack(hw_to_head).sum(0).sum() / batch
    return terms
