"""PNG figures for the stages' results: matplotlib on the Agg backend, written atomically."""

from __future__ import annotations

from pathlib import Path

from umibridge.io import atomic_path


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (no display needed).

    Imported on first use: ``matplotlib.pyplot`` took 1.0 s to import on the 2-core box, which a
    stage's ``--help`` would otherwise pay.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_png(fig, path: str | Path) -> str:
    """Write ``fig`` to ``path`` as PNG (atomically), close it, and return the path as a string."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    pyplot().close(fig)
    return str(path)


# Readable names of the logged loss terms (metrics.jsonl keys): Stage 1 (umibridge.lam.losses, where each
# term is documented) and Stage 2 (umibridge.policy.regularizer). The figures show these, not the keys.
LOSS_NAMES = {
    # Stage 1: L_S1 = L_dyn + L_U + λ_HW L_HW + λ_EH L_EH
    "dyn_head": "L_dyn (UMI head)",
    "dyn_wrist": "L_dyn (wrists)",
    "dyn_ego": "L_dyn (ego)",
    "act_head": "L_U (head latent → actions)",
    "act_wrist": "L_U (wrist latent → actions)",
    "hw_head_to_wrist": "L_HW head→wrist",
    "hw_wrist_to_head": "L_HW wrist→head",
    "eh_ego_to_head": "L_EH ego→head",
    "eh_head_to_ego": "L_EH head→ego",
    "total": "L_S1 total (all batches)",
    # Stage 2: L_S2 = L_R + λ_A L_align + λ_D L_policy-dyn
    "loss": "L_S2 total",
    "loss_R": "L_R (policy action loss)",
    "loss_align": "L_align (latent alignment)",
    "loss_policy_dyn": "L_policy-dyn (teacher FDM)",
    "lambda_align": "λ_A (weight of L_align)",
    "lambda_dyn": "λ_D (weight of L_policy-dyn)",
}


def readable_loss_name(key: str) -> str:
    """The name a figure shows for the logged loss term ``key`` (an unknown key is returned as it is).

    ``total_<source>`` (Stage 1's total over one source's batches) reads ``L_S1 total (<source> batches)``.

    >>> readable_loss_name("eh_ego_to_head")
    'L_EH ego→head'
    """
    if key in LOSS_NAMES:
        return LOSS_NAMES[key]
    if key.startswith("total_"):
        return f"L_S1 total ({key[len('total_'):]} batches)"
    return key


def loss_figure_title(stage: str, variant: str | None = None, steps: int | None = None) -> str:
    """A loss figure's title: ``"Stage 1 (LAM) losses: variant full, 2000 updates"``; parts left None are omitted."""
    parts = [f"variant {variant}" if variant else "", f"{steps} updates" if steps is not None else ""]
    detail = ", ".join(p for p in parts if p)
    return f"{stage} losses" + (f": {detail}" if detail else "")
