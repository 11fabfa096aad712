"""Cost of the Stage 2 regularizer -> outputs/bench/policy_overhead.json.

``ratio`` = updates/s of Ours (L_R + λ_A L_align + λ_D L_policy-dyn, λ = 1) ÷ updates/s of Naive
Co-training (L_R alone), for the SAME preprocessed batch and the same tiny SmolVLA. Each update is
forward + backward + AdamW step. The teacher is the real Stage 1 ``LatentActionModel`` (random
weights, the demo's cpu-small sizes) on cached-feature-shaped pooled grids, so the figure isolates
the head, the frozen teacher and the backward through its FDM; data loading is excluded because
both arms read the same frames. Target: ratio >= 0.8.

Ours runs as the trainer does: every sample carries the key of the cached rows it read, so the
frozen teacher's targets (z*, Δf^W) come from its target cache once a sample has been seen (the
headline; every sample of the fixed batch is seen in the warm-up). ``uncached`` is the same update
with the targets recomputed at every update (a sample's first visit).

``larger_policy`` repeats the cached comparison on a SmolVLA whose text model is 4x wider and 2x
deeper (256 wide, 8 layers; the vision tower and the regularizer unchanged): how the ratio moves as
the policy grows towards a real VLA, which is the regime the target is about.

Both comparisons follow the bench contract (benchmarks/timing.py: >= 2 s per arm, 5 interleaved
rounds, median round ratio). Ours does strictly more work than Naive on the same batch, so a ratio
above ``MAX_PLAUSIBLE_RATIO`` is impossible and fails the run. Measurements: docs/policy.md.
"""

from __future__ import annotations

import json
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from timing import check, compare  # noqa: E402  (benchmarks/timing.py: the bench contract)

from umibridge.lam.model import LamModelConfig, LatentActionModel  # noqa: E402
from umibridge.policy.adapters import adapt, make_policy  # noqa: E402
from umibridge.policy.regularizer import LatentRegularizer, RegularizerConfig, stage2_loss  # noqa: E402
from umibridge.policy.teacher import LamTeacher  # noqa: E402
from umibridge.policy.tiny_smolvla import (  # noqa: E402
    TINY_TEXT_HIDDEN,
    TINY_TEXT_LAYERS,
    build_tiny_vlm,
    tiny_smolvla_config,
)

OUT = ROOT / "outputs/bench/policy_overhead.json"
BATCH = 8
MAX_PLAUSIBLE_RATIO = 1.05  # Ours = Naive's update + the regularizer: it cannot be faster beyond noise
GRID, FEATURE_DIM = 16, 32  # the demo cache's pooled wrist grids (tiny encoder)
HEAD_WIDTH = 64  # pipelines/policy_demo.yaml: the head scaled to the 64-wide tiny VLM (256 for real VLMs)
CAMERAS = ("observation.images.head", "observation.images.left_wrist", "observation.images.right_wrist")
TINY_TEXT = (TINY_TEXT_HIDDEN, TINY_TEXT_LAYERS)  # (width, layers) of the demo's tiny SmolVLA text model
LARGER_TEXT = (256, 8)  # the larger policy's


def policy_and_batch(folder: Path, text: tuple[int, int] = TINY_TEXT):
    """A SmolVLA config on a locally built VLM whose text model is ``text`` = (width, layers), and its batch."""
    from lerobot.policies.factory import make_pre_post_processors

    vlm = build_tiny_vlm(folder, text_hidden=text[0], text_layers=text[1])
    cfg = tiny_smolvla_config(vlm, CAMERAS, text_layers=text[1])
    pre, _ = make_pre_post_processors(cfg, dataset_stats=None)
    raw = {k: torch.rand(BATCH, 3, 96, 96) for k in CAMERAS}
    raw.update({"observation.state": torch.randn(BATCH, 20), "action": torch.randn(BATCH, 10, 20),
                "task": ["place the cup on the coaster"] * BATCH})
    return cfg, pre(raw)


def main() -> int:
    torch.manual_seed(0)
    torch.set_num_threads(1)
    cfg, batch = policy_and_batch(Path(tempfile.mkdtemp()) / "vlm")
    f_t, f_next = torch.randn(BATCH, 2, GRID, GRID, FEATURE_DIM), torch.randn(BATCH, 2, GRID, GRID, FEATURE_DIM)
    mask = torch.ones(BATCH, 2)
    sample_keys = torch.arange(BATCH)[:, None]  # distinct samples, as the data's (dataset, episode, rows) keys
    teacher = LamTeacher(LatentActionModel(LamModelConfig(feature_dim=FEATURE_DIM, grid=GRID)))

    def update_fn(regularized: bool, keys: torch.Tensor | None = None, cfg=cfg, batch=batch) -> Callable[[], float]:
        """One update (forward, backward, AdamW step) of a fresh policy; returns the work done (1 update)."""
        torch.manual_seed(0)
        policy = make_policy("smolvla", cfg)
        adapter = adapt(policy)
        reg = LatentRegularizer(adapter.hidden_size, teacher, RegularizerConfig(head_width=HEAD_WIDTH)) \
            if regularized else None
        params = [p for p in policy.parameters() if p.requires_grad] + ([] if reg is None else list(reg.parameters()))
        opt = torch.optim.AdamW(params, lr=1e-4, fused=True)  # as umibridge.policy.train.build_optimizer

        def update() -> float:
            out = adapter.forward(dict(batch))
            terms = None if reg is None else reg(out.prefix, out.prefix_mask, f_t, f_next, mask, keys)
            stage2_loss(out.loss, terms, (1.0, 1.0)).total.backward()
            opt.step()
            opt.zero_grad(set_to_none=True)
            return 1.0

        return update

    naive = update_fn(False)
    # One thread per arm: the CPU clock measures what an update costs, where the wall clock on the shared
    # box measured its load as well (wall-clock rounds of the same code spread 0.30 to 1.18; timing.py).
    cached = compare(ours=update_fn(True, sample_keys), baseline=naive, clock="cpu")
    uncached = compare(ours=update_fn(True), baseline=naive, clock="cpu")
    big_cfg, big_batch = policy_and_batch(Path(tempfile.mkdtemp()) / "vlm", LARGER_TEXT)
    larger = compare(ours=update_fn(True, sample_keys, big_cfg, big_batch),
                     baseline=update_fn(False, None, big_cfg, big_batch), clock="cpu")
    why = "Ours does Naive's update plus the regularizer"
    ratio = check(cached["ratio"], high=MAX_PLAUSIBLE_RATIO, why=why)
    check(uncached["ratio"], high=MAX_PLAUSIBLE_RATIO, why=why)
    check(larger["ratio"], high=MAX_PLAUSIBLE_RATIO, why=why)
    cache = teacher.latent_cache
    result = {
        **cached,
        "ratio": ratio,
        "ratio_means": "median over 5 interleaved rounds of Ours updates per CPU second over Naive Co-training's "
                       "(one thread; teacher targets from the target cache); wall_ratio: the same per wall second",
        "target": 0.8,
        "ours_updates_per_cpu_s": cached["ours_calls_per_round"] / cached["ours_cpu_seconds"]["median"],
        "naive_updates_per_cpu_s": cached["baseline_calls_per_round"] / cached["baseline_cpu_seconds"]["median"],
        "uncached": uncached,
        "uncached_ratio": uncached["ratio"],
        "larger_policy": {**larger, "text_width_layers": list(LARGER_TEXT),
                          "policy_parameters": sum(p.numel() for p in make_policy("smolvla", big_cfg).parameters())},
        "larger_policy_ratio": larger["ratio"],
        "target_cache": {"entries": len(cache), "hits": cache.hits, "misses": cache.misses, "bytes": cache.bytes
                         + teacher.residual_cache.bytes},
        "batch_size": BATCH,
        "head_width": HEAD_WIDTH,
        "teacher": f"LatentActionModel(feature_dim={FEATURE_DIM}, grid={GRID}), random weights",
        "policy": "tiny SmolVLA (umibridge.policy.tiny_smolvla), 3 cameras, CPU, 1 thread",
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2) + "\n")
    print(f"  Ours {result['ours_updates_per_cpu_s']:.2f} vs Naive {result['naive_updates_per_cpu_s']:.2f} updates "
          f"per CPU second (rounds {min(cached['ratios']):.2f}-{max(cached['ratios']):.2f}; wall clock "
          f"{cached['wall_ratio']:.2f}); targets recomputed every update: {uncached['ratio']:.2f}; batch {BATCH}")
    print(f"  larger policy (text {LARGER_TEXT[0]} wide, {LARGER_TEXT[1]} layers, "
          f"{result['larger_policy']['policy_parameters'] / 1e6:.2f} M parameters): ratio {larger['ratio']:.2f}")
    print(f"policy_overhead: ratio={ratio:.2f} (Stage 2 updates per CPU second of Ours over Naive Co-training, one "
          f"thread, same batch and tiny SmolVLA, target 0.8)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
