"""Cost of the Stage 2 regularizer -> outputs/bench/policy_overhead.json.

``ratio`` = updates/s of Ours (L_R + λ_A L_align + λ_D L_policy-dyn, λ = 1) ÷ updates/s of Naive
Co-training (L_R alone), for the SAME preprocessed batch and the same tiny SmolVLA. Each update is
forward + backward + AdamW step. The teacher is the real Stage 1 ``LatentActionModel`` (random
weights, the demo's sizes) on cached-feature-shaped pooled grids, so the figure isolates the head,
the frozen teacher's forward and the backward through its FDM; data loading is excluded because
both arms read the same frames. Target: ratio >= 0.8.

Measured (2 shared cores, 1 thread, batch 8): ratio 0.51 with the 256-wide head and 0.51 with
the 64-wide one. So the frozen LAM's forward and its FDM backward dominate, not the head. On the
0.44 M-parameter tiny SmolVLA, that fixed cost is as large as the policy's own update; it does
not grow with the policy, so the ratio rises toward 1 for a real VLA.

The two arms alternate :data:`REPEATS` times and each keeps its fastest run (slower runs measure
other load on this shared machine, not the code).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "outputs/bench/policy_overhead.json"
BATCH = 8
UPDATES = 10
REPEATS = 3
GRID, FEATURE_DIM = 16, 32  # the demo cache's pooled wrist grids (tiny encoder)
HEAD_WIDTH = 64  # pipelines/policy_demo.yaml: the head scaled to the 64-wide tiny VLM (256 for real VLMs)
CAMERAS = ("observation.images.head", "observation.images.left_wrist", "observation.images.right_wrist")


def main() -> int:
    from lerobot.policies.factory import make_pre_post_processors

    from umibridge.lam.model import LamModelConfig, LatentActionModel  # isort: skip (first-party once merged)
    from umibridge.policy.adapters import adapt, make_policy
    from umibridge.policy.regularizer import LatentRegularizer, RegularizerConfig, stage2_loss
    from umibridge.policy.teacher import LamTeacher
    from umibridge.policy.tiny_smolvla import build_tiny_vlm, tiny_smolvla_config

    torch.manual_seed(0)
    torch.set_num_threads(1)
    vlm = build_tiny_vlm(Path(tempfile.mkdtemp()) / "vlm")
    cfg = tiny_smolvla_config(vlm, CAMERAS)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=None)
    raw = {k: torch.rand(BATCH, 3, 96, 96) for k in CAMERAS}
    raw.update({"observation.state": torch.randn(BATCH, 20), "action": torch.randn(BATCH, 10, 20),
                "task": ["place the cup on the coaster"] * BATCH})
    batch = pre(raw)
    f_t, f_next = torch.randn(BATCH, 2, GRID, GRID, FEATURE_DIM), torch.randn(BATCH, 2, GRID, GRID, FEATURE_DIM)
    mask = torch.ones(BATCH, 2)
    teacher = LamTeacher(LatentActionModel(LamModelConfig(feature_dim=FEATURE_DIM, grid=GRID)))

    def build(regularized: bool):
        torch.manual_seed(0)
        policy = make_policy("smolvla", cfg)
        adapter = adapt(policy)
        reg = None
        if regularized:
            reg = LatentRegularizer(adapter.hidden_size, teacher, RegularizerConfig(head_width=HEAD_WIDTH))
        params = [p for p in policy.parameters() if p.requires_grad] + ([] if reg is None else list(reg.parameters()))
        return adapter, reg, torch.optim.AdamW(params, lr=1e-4)

    def updates_per_s(regularized: bool) -> float:
        adapter, reg, opt = build(regularized)

        def update() -> None:
            out = adapter.forward(dict(batch))
            terms = None if reg is None else reg(out.prefix, out.prefix_mask, f_t, f_next, mask)
            stage2_loss(out.loss, terms, (1.0, 1.0)).total.backward()
            opt.step()
            opt.zero_grad(set_to_none=True)

        update()  # warm-up
        t0 = time.perf_counter()
        for _ in range(UPDATES):
            update()
        adapter.close()
        return UPDATES / (time.perf_counter() - t0)

    naive, ours = [], []
    for _ in range(REPEATS):
        naive.append(updates_per_s(False))
        ours.append(updates_per_s(True))
    result = {
        "ratio": max(ours) / max(naive),
        "target": 0.8,
        "ours_updates_per_s": max(ours),
        "naive_updates_per_s": max(naive),
        "runs": {"ours": ours, "naive": naive},
        "batch_size": BATCH,
        "head_width": HEAD_WIDTH,
        "updates_per_run": UPDATES,
        "teacher": "LatentActionModel(feature_dim=32, grid=16), random weights",
        "policy": "tiny SmolVLA (umibridge.policy.tiny_smolvla), 3 cameras, CPU, 1 thread",
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
