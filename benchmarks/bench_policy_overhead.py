"""Cost of the Stage 2 regularizer -> outputs/bench/policy_overhead.json.

``ratio`` = updates/s of Ours (L_R + λ_A L_align + λ_D L_policy-dyn, λ = 1) ÷ updates/s of Naive
Co-training (L_R alone), for the SAME preprocessed batch and the same SmolVLA, with the VLM (text
layers, embeddings, connector) and its vision tower trained in both arms, as the paper trains every VLA
parameter θ with the head ψ (``tiny_smolvla_config``'s defaults ``train_vlm=True``,
``train_vision_encoder=True``; only the VLM's unused ``lm_head`` stays frozen: the last text layer and
norm that LeRobot 0.7 freezes train again, ``adapters.train_smolvla_vlm_tail``, as in the trainer). Each
update is forward + backward + AdamW step (fused, as the trainer's ``build_optimizer``). The teacher is
the real Stage 1 ``LatentActionModel`` (random weights) on cached-feature-shaped pooled grids, so the
figure isolates the head, the frozen teacher and the backward through its FDM; data loading is excluded
because both arms read the same frames. Target: ratio >= 0.8.

Three policy/teacher pairs, each its own comparison:

* **headline** (``ratio``): the configuration the paper post-trains. SmolVLA with the stock
  ``smolvla_base`` sizes (its SmolVLM2-500M VLM cut to 16 text layers, the 0.75-wide expert, chunk
  50, 10 denoising steps, three 512x512 cameras; ``umibridge.policy.tiny_smolvla.SMOLVLM2_500M``,
  random weights, built locally) with the paper-size teacher (the ``paper`` LAM preset over a
  16 x 16 x 768 ViT-B/14 cache) and the paper-size query head (width 256). Batch 1, one update per arm
  and round (each arm warmed up once): an update takes tens of seconds on one CPU thread; both arms'
  work grows about linearly with the batch (the FDM runs one row per sample and arm), so the ratio is
  expected, not measured, to hold at batch 32. ``vision_tower`` is what training the vision tower
  costs there: Naive with it trained against Naive with it frozen (``freeze_vision_encoder=True``).
* **tiny_policy**: the demo's tiny SmolVLA (0.44 M parameters, smaller than the regularizer itself)
  with the demo's ``cpu-small`` teacher and a head scaled to its 64-wide VLM, batch 8: the worst
  case, where the regularizer costs about as much as the policy. ``uncached`` is the same with the
  frozen teacher's targets recomputed at every update (a sample's first visit); elsewhere every
  sample carries the key of the cached rows it read, so its targets (z*, Δf^W) come from the
  teacher's target cache, as in the trainer. The headline pair reports ``uncached_ratio`` too: the
  ``lerobot-train`` plugin path passes no keys, so it recomputes the targets at every update.
* **larger_policy**: the tiny comparison on a SmolVLA whose text model is 4x wider and 2x deeper
  (256 wide, 8 layers; 8.6 M parameters; vision tower, teacher and head unchanged): how the ratio
  moves between the two.

Memory: every arm of a pair shares ONE policy, ONE query head and ONE AdamW (Naive is the same
update without the regularizer: the head's parameters get no gradient and AdamW skips them; the
frozen-tower arm switches the tower's ``requires_grad`` off for its update). An update's cost does
not depend on the weights' values, so the arms differ by their work alone. Each pair's objects are
freed before the next is built. At the real size, the fp32 policy, its gradients and AdamW's two
moments are ~4 x 450 M x 4 bytes (~7 GB); the JSON records the peak RSS (``peak_rss_gib``).

Every comparison follows the bench contract (benchmarks/timing.py: >= 2 s per arm, 5 interleaved
rounds, median round ratio) on one thread, by the CPU clock. Ours does strictly more work than
Naive on the same batch (and Naive with the tower trained more than with it frozen), so a ratio
above ``MAX_PLAUSIBLE_RATIO`` is impossible and fails the run. The JSON records, for every pair, the
trained parameters by group (``trained_vlm_params``, ``trained_expert_params``,
``trained_head_params``), their sum and the policy's and head's parameter counts. Writes
outputs/bench/policy_overhead.png (each ratio against the policy size). Measurements: docs/policy.md.
"""

from __future__ import annotations

import gc
import json
import os
import platform
import resource
import sys
import tempfile
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from timing import check, compare  # noqa: E402  (benchmarks/timing.py: the bench contract)

from umibridge.lam.config_lam import PRESETS  # noqa: E402
from umibridge.lam.model import LamModelConfig, LatentActionModel  # noqa: E402
from umibridge.plotting import pyplot, save_png  # noqa: E402
from umibridge.policy.adapters import adapt, make_policy, trained_parameter_counts  # noqa: E402
from umibridge.policy.regularizer import LatentRegularizer, RegularizerConfig, stage2_loss  # noqa: E402
from umibridge.policy.teacher import LamTeacher  # noqa: E402
from umibridge.policy.tiny_smolvla import (  # noqa: E402
    SMOLVLA_VLM_LAYERS,
    SMOLVLM2_500M,
    TINY_VLM,
    VlmSizes,
    build_tiny_vlm,
    tiny_smolvla_config,
)

OUT = ROOT / "outputs/bench/policy_overhead.json"
PLOT = ROOT / "outputs/bench/policy_overhead.png"
MAX_PLAUSIBLE_RATIO = 1.05  # Ours = Naive's update + the regularizer: it cannot be faster beyond noise
CAMERAS = ("observation.images.head", "observation.images.left_wrist", "observation.images.right_wrist")


@dataclass(frozen=True)
class Setting:
    """One policy + teacher + head configuration of a comparison."""

    vlm: VlmSizes
    vlm_layers: int  # SmolVLAConfig.num_vlm_layers
    chunk_size: int
    denoising_steps: int
    camera_hw: tuple[int, int]  # raw frames before SmolVLA's resize-with-padding
    batch: int
    lam_preset: str
    grid: int  # the cache's pooled grid side
    feature_dim: int  # the cache's feature width
    head_width: int
    calls_per_round: int | None = None  # None: calibrated (timing.compare); 1: one update of many seconds per round


# The demo: pipelines/policy_demo.yaml's head (scaled to the 64-wide tiny VLM) and cpu-small teacher.
TINY = Setting(TINY_VLM, TINY_VLM.text_layers, 10, 4, (96, 96), 8, "cpu-small", 16, 32, 64)
LARGER = Setting(TINY_VLM.with_text(256, 8), 8, 10, 4, (96, 96), 8, "cpu-small", 16, 32, 64)
# The paper: stock SmolVLA sizes (SmolVLAConfig's defaults: 16 VLM layers, chunk 50, 10 steps, 512 px),
# the paper LAM over DINOv2 ViT-B/14's 16 x 16 x 768 grid, the default head width 256.
PAPER = Setting(SMOLVLM2_500M, SMOLVLA_VLM_LAYERS, 50, 10, (480, 640), 1, "paper", 16, 768, 256, calls_per_round=1)


def policy_and_batch(setting: Setting, folder: Path):
    """The SmolVLA config of ``setting`` on a locally built VLM, and one preprocessed batch for it."""
    from lerobot.policies.factory import make_pre_post_processors

    vlm = build_tiny_vlm(folder, sizes=setting.vlm)
    cfg = tiny_smolvla_config(vlm, CAMERAS, chunk_size=setting.chunk_size, num_steps=setting.denoising_steps,
                              text_layers=setting.vlm_layers, image_size=setting.vlm.image_size)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=None)
    b = setting.batch
    raw = {k: torch.rand(b, 3, *setting.camera_hw) for k in CAMERAS}
    raw.update({"observation.state": torch.randn(b, 20), "action": torch.randn(b, setting.chunk_size, 20),
                "task": ["place the cup on the coaster"] * b})
    return cfg, pre(raw)


def teacher_for(setting: Setting) -> LamTeacher:
    """A random-weight Stage 1 model of ``setting``'s preset, frozen as Stage 2 uses it."""
    p = PRESETS[setting.lam_preset]
    return LamTeacher(LatentActionModel(LamModelConfig(
        feature_dim=setting.feature_dim, grid=setting.grid, token_grid=p["token_grid"], width=p["width"],
        latent_dim=p["latent_dim"], idm_layers=p["idm_layers"], fdm_layers=p["fdm_layers"], heads=p["heads"])))


def vision_tower(policy: torch.nn.Module) -> torch.nn.Module:
    """SmolVLA's SigLIP tower (what ``freeze_vision_encoder`` freezes; the connector stays trained)."""
    return policy.model.vlm_with_expert.get_vlm_model().vision_model


@contextmanager
def vision_frozen(policy: torch.nn.Module):
    """The policy as ``freeze_vision_encoder=True`` builds it (the tower's weights frozen, the tower in eval)."""
    tower = vision_tower(policy)
    params = [p for p in tower.parameters() if p.requires_grad]
    mode = tower.training
    for p in params:
        p.requires_grad_(False)
    tower.eval()
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)
        tower.train(mode)


def trained_counts(policy: torch.nn.Module, head: torch.nn.Module) -> dict[str, int]:
    """Trained parameters by group (VLM, the rest of the policy, query head) and in all, and every parameter."""
    counts = trained_parameter_counts(policy, head)
    return {**counts, "trained_params": sum(counts.values()),
            "policy_parameters": sum(p.numel() for p in policy.parameters()),
            "head_parameters": sum(p.numel() for p in head.parameters())}


def comparison(setting: Setting, with_uncached: bool = False, with_vision: bool = False) -> dict:
    """Ours against Naive on ``setting``, the VLM and its vision tower trained in both arms.

    One policy, one query head and one AdamW serve every arm: Naive is the same update without the
    regularizer (the head's parameters then get no gradient, and AdamW skips them), so the arms
    differ by the regularizer's work alone, and an update's cost does not depend on the weights'
    values. With ``with_uncached``, Ours without the target cache against Naive too; with
    ``with_vision``, Naive against Naive with the vision tower frozen (what training the tower costs).
    """
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as folder:
        cfg, batch = policy_and_batch(setting, Path(folder) / "vlm")
        policy = make_policy("smolvla", cfg)  # built while the folder (its tokenizer and config) exists
    shape = (setting.batch, 2, setting.grid, setting.grid, setting.feature_dim)
    f_t, f_next = torch.randn(shape), torch.randn(shape)
    mask = torch.ones(setting.batch, 2)
    sample_keys = torch.arange(setting.batch)[:, None]  # distinct samples, as the data's (dataset, episode, rows)
    teacher = teacher_for(setting)
    adapter = adapt(policy)
    reg = LatentRegularizer(adapter.hidden_size, teacher, RegularizerConfig(head_width=setting.head_width),
                            init_seed=0)
    params = [p for p in policy.parameters() if p.requires_grad] + list(reg.parameters())
    opt = torch.optim.AdamW(params, lr=1e-4, fused=True)  # as umibridge.policy.train.build_optimizer
    counts = trained_counts(policy, reg)

    def update_fn(regularized: bool, keys: torch.Tensor | None = None) -> Callable[[], float]:
        """One update (forward, backward, AdamW step) of the shared policy; returns the work done (1 update)."""

        def update() -> float:
            out = adapter.forward(dict(batch))
            terms = reg(out.prefix, out.prefix_mask, f_t, f_next, mask, keys) if regularized else None
            stage2_loss(out.loss, terms, (1.0, 1.0)).total.backward()
            opt.step()
            opt.zero_grad(set_to_none=True)
            return 1.0

        return update

    def naive_vision_frozen() -> float:
        with vision_frozen(policy):
            return naive()

    naive, ours, ours_uncached = update_fn(False), update_fn(True, sample_keys), update_fn(True)
    if setting.calls_per_round is not None:  # updates of many seconds: warm each arm up once, no calibration
        for arm in (naive, ours) + ((ours_uncached,) if with_uncached else ()) + \
                ((naive_vision_frozen,) if with_vision else ()):
            arm()

    def timed(ours_arm: Callable[[], float], baseline: Callable[[], float], why: str) -> dict:
        # One thread per arm: the CPU clock measures what an update costs, where the wall clock on the shared
        # box measured its load as well (wall-clock rounds of the same code spread 0.30 to 1.18; timing.py).
        r = compare(ours=ours_arm, baseline=baseline, clock="cpu", calls=setting.calls_per_round)
        return {**r, "ratio": check(r["ratio"], high=MAX_PLAUSIBLE_RATIO, why=why),
                "ours_updates_per_cpu_s": r["ours_calls_per_round"] / r["ours_cpu_seconds"]["median"],
                "naive_updates_per_cpu_s": r["baseline_calls_per_round"] / r["baseline_cpu_seconds"]["median"]}

    why = "Ours does Naive's update plus the regularizer"
    result = {
        **timed(ours, naive, why),
        **counts,
        "trained": "the whole VLM (text layers, embeddings, connector) and its vision tower, in both arms "
                   "(tiny_smolvla_config's train_vlm=True, train_vision_encoder=True); only the VLM's unused lm_head "
                   "is frozen",
        "vlm": {k: getattr(setting.vlm, k) for k in setting.vlm.__dataclass_fields__},
        "vlm_layers_kept": setting.vlm_layers,
        "chunk_size": setting.chunk_size,
        "image_prefix_tokens": len(CAMERAS) * setting.vlm.image_tokens,
        "batch_size": setting.batch,
        "head_width": setting.head_width,
        "teacher": f"LatentActionModel({setting.lam_preset} preset, feature_dim={setting.feature_dim}, "
                   f"grid={setting.grid}), random weights",
    }
    if with_uncached:
        result["uncached"] = timed(ours_uncached, naive, why)
    if with_vision:
        with vision_frozen(policy):
            frozen_counts = trained_counts(policy, reg)
        # "ours" = the tower trained (the default), "baseline" = the tower frozen; the naive_* keys: the frozen arm
        r = timed(naive, naive_vision_frozen, "training the vision tower adds its backward and its AdamW step")
        trained_rate, frozen_rate = r.pop("ours_updates_per_cpu_s"), r.pop("naive_updates_per_cpu_s")
        result["vision_tower"] = {
            **r,
            "ratio_means": "median round ratio of Naive's updates per CPU second with the vision tower trained "
                           "(arm 'ours') over Naive's with it frozen (arm 'baseline'; freeze_vision_encoder=True), "
                           "the rest of the VLM trained in both",
            "trained_updates_per_cpu_s": trained_rate,
            "frozen_updates_per_cpu_s": frozen_rate,
            "vision_tower_parameters": sum(p.numel() for p in vision_tower(policy).parameters()),
            "trained_params_with_tower_frozen": frozen_counts,
        }
    return result  # the policy, head, optimizer and teacher die with this frame (main collects their cycles)


def plot_ratios(result: dict, path: Path) -> str:
    """PNG: each pair's ratio (median, with its rounds' min-max) against the policy's parameter count."""
    plt = pyplot()
    pairs = [("tiny policy", result["tiny_policy"]), ("larger policy", result["larger_policy"]),
             ("smolvla_base size", result)]
    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    for label, r in pairs:
        n, ratio = r["policy_parameters"], r["ratio"]
        ax.errorbar([n], [ratio], yerr=[[ratio - min(r["ratios"])], [max(r["ratios"]) - ratio]], fmt="o", capsize=3)
        ax.annotate(f"{label}\n{ratio:.2f}", (n, ratio), textcoords="offset points", xytext=(6, -14), fontsize=8)
    ax.axhline(result["target"], color="grey", linestyle="--", label=f"target {result['target']}")
    ax.set_xscale("log")
    top = max(1.1, max(max(r["ratios"]) for _, r in pairs) + 0.02)
    ax.set(xlabel="policy parameters", ylabel="Ours / Naive updates per CPU second", ylim=(0.5, top),
           title="Stage 2 regularizer cost, VLM trained (one CPU thread)")
    ax.legend(loc="lower right")
    return save_png(fig, path)


def peak_rss_gib() -> float:
    """This process's peak resident memory so far (Linux reports ``ru_maxrss`` in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def main() -> int:
    torch.set_num_threads(1)
    t0, load0 = time.perf_counter(), os.getloadavg()
    settings: dict[str, dict] = {}
    peaks: dict[str, float] = {}
    for name, setting, kw in (("tiny_policy", TINY, {"with_uncached": True}), ("larger_policy", LARGER, {}),
                              ("headline", PAPER, {"with_uncached": True, "with_vision": True})):
        settings[name] = comparison(setting, **kw)  # each frees its policy, head and optimizer before the next
        gc.collect()
        peaks[name] = peak_rss_gib()
        print(f"  [{name}] done at {time.perf_counter() - t0:.0f} s, peak RSS so far {peaks[name]:.2f} GiB", flush=True)
    tiny, larger, paper = settings["tiny_policy"], settings["larger_policy"], settings["headline"]
    result = {
        **paper,
        "ratio_means": "median over 5 interleaved rounds of Ours updates per CPU second over Naive Co-training's "
                       "(one thread; teacher targets from the target cache), on SmolVLA at the stock smolvla_base "
                       "sizes with the paper-size teacher and head, the VLM and its vision tower trained in both "
                       "arms; wall_ratio: the same per wall second",
        "target": 0.8,
        "uncached_ratio": paper["uncached"]["ratio"],
        "vision_tower_ratio": paper["vision_tower"]["ratio"],
        "policy": "SmolVLA at smolvla_base's sizes (SmolVLM2-500M, 16 text layers), random weights, 3 cameras, "
                  "CPU, 1 thread, VLM and vision tower trained",
        "tiny_policy": tiny,
        "tiny_policy_ratio": tiny["ratio"],
        "tiny_policy_uncached_ratio": tiny["uncached"]["ratio"],
        "larger_policy": larger,
        "larger_policy_ratio": larger["ratio"],
        "machine": {"cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(), "threads": 1,
                    "load_average_start": load0, "load_average_end": os.getloadavg()},
        "peak_rss_gib": peaks["headline"],
        "peak_rss_gib_after": peaks,
        "wall_seconds": time.perf_counter() - t0,
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    result["plot"] = plot_ratios(result, PLOT)
    OUT.write_text(json.dumps(result, indent=2) + "\n")
    for name, r in (("tiny policy", tiny), ("larger policy", larger), ("smolvla_base size", paper)):
        print(f"  {name} ({r['policy_parameters'] / 1e6:.2f} M parameters, trained: VLM "
              f"{r['trained_vlm_params'] / 1e6:.2f} M, expert {r['trained_expert_params'] / 1e6:.2f} M, head "
              f"{r['trained_head_params'] / 1e6:.2f} M; batch {r['batch_size']}): Ours "
              f"{r['ours_updates_per_cpu_s']:.3g} vs Naive {r['naive_updates_per_cpu_s']:.3g} updates per CPU "
              f"second, ratio {r['ratio']:.2f} (rounds {min(r['ratios']):.2f}-{max(r['ratios']):.2f}; wall "
              f"{r['wall_ratio']:.2f})")
    print(f"  the teacher's targets recomputed every update (as under lerobot-train): smolvla_base size "
          f"{paper['uncached']['ratio']:.2f}, tiny policy {tiny['uncached']['ratio']:.2f}")
    v = paper["vision_tower"]
    print(f"  training the vision tower (smolvla_base size, Naive): {v['trained_updates_per_cpu_s']:.3g} vs "
          f"{v['frozen_updates_per_cpu_s']:.3g} updates per CPU second frozen, ratio {v['ratio']:.2f} (rounds "
          f"{min(v['ratios']):.2f}-{max(v['ratios']):.2f})")
    print(f"  peak RSS {result['peak_rss_gib']:.2f} GiB, {result['wall_seconds']:.0f} s, load {load0[0]:.1f} -> "
          f"{result['machine']['load_average_end'][0]:.1f}")
    print(f"policy_overhead: ratio={paper['ratio']:.2f} (Stage 2 updates per CPU second of Ours over Naive "
          f"Co-training, one thread, same batch, SmolVLA at smolvla_base size with the paper teacher, VLM and vision "
          f"tower trained in both, target 0.8; the demo's tiny policy: {tiny['ratio']:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
