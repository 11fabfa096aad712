"""Stage 1 checks that need a trained model: held-out wrist action error, loss-curve PNG.

The full Table II evaluation (FDM score, HW / EH retrieval) is a separate tool; this module
holds the action-decoding check every training run reports: on UMI episodes held out of
training, the RMSE of the wrist latents' decoded chunks against the recorded ones, beside the
mean-action baseline (always predicting the training mean chunk). Errors are in normalised
units (dp and g divided by their training std per arm and step), idle arms excluded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from umibridge.geometry import ARM_ORDER
from umibridge.lam.losses import WRIST_VIEWS
from umibridge.losses import geodesic_distance, rot6d_to_matrix


@torch.no_grad()
def held_out_action_error(model, sampler, n_batches: int = 8, device: torch.device | str = "cpu") -> dict[str, Any]:
    """Wrist and head action RMSE (normalised dp, g) and rotation error (rad) vs the mean-action baseline.

    Args:
        model: a trained :class:`~umibridge.lam.model.LatentActionModel`.
        sampler: a UMI-only :class:`~umibridge.lam.sampling.MixtureSampler` over held-out episodes.
        n_batches: batches drawn (capped at one pass over the held-out samples).
        device: where the model lives.
    """
    sq = {f"{v}_{a}": [] for v in ("wrist", "head", "baseline") for a in ARM_ORDER}
    rot = {k: [] for k in sq}
    n_batches = max(1, min(n_batches, -(-sampler.sizes["umi"] // sampler.cfg.batch_size)))
    norm = model.action_norm
    for _ in range(n_batches):
        batch = next(sampler)
        feats = {v: (torch.from_numpy(a).to(device), torch.from_numpy(b).to(device))
                 for v, (a, b) in batch.features.items()}
        actions = torch.from_numpy(batch.actions).to(device)
        z_head = model.encode(*feats["head"])
        for arm, view in enumerate(WRIST_VIEWS):
            keep = torch.from_numpy(batch.arm_mask[:, arm] > 0).to(device)
            if not keep.any():
                continue
            goal = norm.normalize(actions[keep, arm], arm)
            preds = {"wrist": model.decode_actions(model.encode(*feats[view])[keep, arm]),
                     "head": model.decode_actions(z_head[keep, arm]),
                     "baseline": _mean_chunk(goal)}
            for name, pred in preds.items():
                key = f"{name}_{ARM_ORDER[arm]}"
                lin = torch.cat([pred[..., :3] - goal[..., :3], pred[..., 9:] - goal[..., 9:]], -1)
                sq[key].append(lin.pow(2).mean((-1, -2)).cpu().numpy())
                angle = geodesic_distance(rot6d_to_matrix(pred[..., 3:9]), rot6d_to_matrix(goal[..., 3:9]))
                rot[key].append(angle.mean(-1).cpu().numpy())
    out: dict[str, Any] = {"samples": int(sum(len(x) for x in sq["wrist_left"] + sq["wrist_right"]))}
    for key, parts in sq.items():
        if parts:
            out[f"rmse_{key}"] = float(np.sqrt(np.concatenate(parts).mean()))
            out[f"rot_rad_{key}"] = float(np.concatenate(rot[key]).mean())
    for name in ("wrist", "baseline"):
        vals = [out[f"rmse_{name}_{a}"] for a in ARM_ORDER if f"rmse_{name}_{a}" in out]
        if vals:
            out[f"rmse_{name}"] = float(np.mean(vals))
    return out


def _mean_chunk(goal: torch.Tensor) -> torch.Tensor:
    """The training-mean chunk: zero in normalised dp and g, the identity rotation (the mean relative rotation)."""
    base = torch.zeros_like(goal)
    base[..., 3] = 1.0
    base[..., 7] = 1.0
    return base


def plot_loss_curves(records: list[dict[str, Any]], path: str | Path) -> str | None:
    """One panel per loss term over the updates (log scale); returns the PNG path (None if no records)."""
    from umibridge.pairing.plots import _figure, _save

    if not records:
        return None
    skip = {"step", "lr", "grad_norm", "seconds"}
    terms = sorted({k for r in records for k in r if k not in skip and not k.startswith("total_")})
    plt = _figure()
    cols = min(4, len(terms))
    rows = -(-len(terms) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
    for ax, term in zip(axes.ravel(), terms, strict=False):
        pts = [(r["step"], r[term]) for r in records if term in r and r[term] > 0]
        if pts:
            ax.plot(*zip(*pts, strict=True), color="#4472c4")
            ax.set_yscale("log")
        ax.set_title(term, fontsize=9)
        ax.set_xlabel("update", fontsize=8)
    for ax in axes.ravel()[len(terms):]:
        ax.axis("off")
    fig.tight_layout()
    return _save(fig, Path(path))
