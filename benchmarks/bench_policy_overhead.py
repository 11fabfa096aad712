"""Cost of the Stage 2 regularizer -> outputs/bench/policy_overhead.json.

``ratio`` = updates/s of Ours (L_R + λ_A L_align + λ_D L_policy-dyn, λ = 1) ÷ updates/s of Naive
Co-training (L_R alone), for the SAME preprocessed batch and the same tiny SmolVLA. Each update is
forward + backward + AdamW step. The teacher is the real Stage 1 ``LatentActionModel`` (random
weights, the demo's cpu-small sizes) on cached-feature-shaped pooled grids, so the figure isolates
the head, the frozen teacher's forward and the backward through its FDM; data loading is excluded
because both arms read the same frames. Target: ratio >= 0.8.

Each arm runs at least ``MIN_SECONDS`` of updates per repeat; ``REPEATS`` interleaved repeats
(so drift in the shared machine's load hits both arms alike) give min / median / max updates/s
and the ratio of the medians. Ours does strictly more work than Naive on the same batch, so a
ratio above ``MAX_PLAUSIBLE_RATIO`` is physically impossible and fails the run, as does a
non-finite one.

Measured on 2 shared cores, 1 thread, batch 8, back to back (docs/policy.md has the table and a
per-part breakdown): ratio 0.62 with one FDM call per arm, 0.63 with both arms in one FDM call
(per-row slots) and the targets under ``inference_mode``. What remains is computed work: the IDM
target, the FDM forward and backward into ẑ, the head, and the backward through the VLM layers
that only H_t reaches. It is about 30 ms against a 50 ms update of the 0.44 M-parameter policy.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "outputs/bench/policy_overhead.json"
BATCH = 8
MIN_SECONDS, REPEATS = 2.0, 5
MAX_PLAUSIBLE_RATIO = 1.05  # Ours = Naive's update + the regularizer: it cannot be faster beyond noise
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
        done, t0 = 0, time.perf_counter()
        while done < 2 or time.perf_counter() - t0 < MIN_SECONDS:
            update()
            done += 1
        elapsed = time.perf_counter() - t0
        adapter.close()
        return done / elapsed

    naive, ours = [], []
    for _ in range(REPEATS):  # interleaved
        naive.append(updates_per_s(False))
        ours.append(updates_per_s(True))
    ratio = float(np.median(ours) / np.median(naive))
    summary = lambda xs: {"min": min(xs), "median": float(np.median(xs)), "max": max(xs)}  # noqa: E731
    result = {
        "ratio": ratio,
        "ratio_means": "median Ours updates/s over median Naive Co-training updates/s",
        "target": 0.8,
        "ours_updates_per_s": summary(ours),
        "naive_updates_per_s": summary(naive),
        "ratio_per_repeat": [o / n for o, n in zip(ours, naive, strict=True)],
        "repeats": REPEATS,
        "min_seconds_per_repeat": MIN_SECONDS,
        "batch_size": BATCH,
        "head_width": HEAD_WIDTH,
        "teacher": "LatentActionModel(feature_dim=32, grid=16), random weights",
        "policy": "tiny SmolVLA (umibridge.policy.tiny_smolvla), 3 cameras, CPU, 1 thread",
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2) + "\n")
    if not np.isfinite(ratio) or not 0 < ratio <= MAX_PLAUSIBLE_RATIO:
        raise SystemExit(f"policy_overhead: impossible ratio {ratio:.3f} (Ours cannot outrun Naive Co-training)")
    print(f"  Ours {np.median(ours):.2f} vs Naive {np.median(naive):.2f} updates/s (median of {REPEATS}), "
          f"batch {BATCH}")
    print(f"policy_overhead: ratio={ratio:.2f} (Stage 2 updates/s of Ours over Naive Co-training, same batch "
          f"and tiny SmolVLA, target 0.8)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
