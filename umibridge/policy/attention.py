"""Attention diagnostic: where a policy's action queries look in the head camera.

For a LeRobot SmolVLA folder and one dataset frame, the action expert's queries (the action
chunk's tokens) attend, in every layer, over the VLM prefix (images, instruction, state). This
module records that attention at inference, in one chosen layer and head, keeps the columns of
the head camera's image tokens, and averages over the denoising steps and the action queries:
a ``g x g`` map over the head image's token grid. :func:`attention_figure` overlays the maps of
two checkpoints on the head image side by side (PNG), e.g. Naive Co-training vs Ours.

Nothing in LeRobot is patched at class level: the instance's ``eager_attention_forward`` (the
only attention SmolVLA runs) and ``embed_image`` are wrapped for the duration of one call, and
the probabilities are recomputed from the same query, key and mask the original receives
(grouped keys repeated per head, scaled dot product, the same large negative fill, softmax).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from umibridge.config import ConfigError

HEAD_CAMERA = "observation.images.head"


class AttentionError(RuntimeError):
    """The diagnostic cannot run (not a SmolVLA, no head camera, layer or head out of range)."""


@dataclass
class _Recorder:
    """Per-call attention probabilities ``(B, heads, queries, keys)`` and image token counts."""

    probs: list[torch.Tensor] = field(default_factory=list)
    image_tokens: list[int] = field(default_factory=list)


def _probabilities(attention_mask, head_dim: int, query, key, num_heads: int, num_kv_heads: int) -> torch.Tensor:
    """Softmax attention of SmolVLM-with-expert's eager attention, ``(B, heads, Lq, Lk)``."""
    key = key.repeat_interleave(num_heads // num_kv_heads, dim=2)  # == its expand + reshape of the kv groups
    scores = torch.einsum("bqhd,bkhd->bhqk", query.float(), key.float()) * head_dim**-0.5
    scores = torch.where(attention_mask[:, None], scores, torch.finfo(scores.dtype).min)
    return scores.softmax(-1)


def head_camera_attention(policy: Any, batch: dict[str, Any], layer: int, head: int,
                          camera: str = HEAD_CAMERA) -> np.ndarray:
    """Mean action-query attention over ``camera``'s image tokens, ``(B, g, g)``.

    Args:
        policy: a LeRobot ``SmolVLAPolicy`` (eval mode).
        batch: a preprocessed inference batch (images, state, language tokens).
        layer: the layer of the joint VLM + action expert (0-based).
        head: the attention head.
        camera: the image feature whose tokens are kept.

    Returns:
        Per sample, the attention mass of the chosen layer/head on each of the camera's tokens,
        averaged over the denoising steps and the action queries, on the token grid.

    Raises:
        AttentionError: see the class.
    """
    if getattr(policy, "name", None) != "smolvla":
        raise AttentionError(f"the attention diagnostic reads SmolVLA's attention, not {policy.name!r}")
    keys = list(policy.config.image_features)
    if camera not in keys:
        raise AttentionError(f"the policy has no {camera!r} camera (it has {keys})")
    model = policy.model.vlm_with_expert
    n_layers = len(model.get_vlm_model().text_model.layers)
    if not 0 <= layer < n_layers or not 0 <= head < model.num_attention_heads:
        raise AttentionError(f"layer {layer} / head {head} outside {n_layers} layers x "
                             f"{model.num_attention_heads} heads")
    rec = _Recorder()
    attend, embed = model.eager_attention_forward, model.embed_image

    def recording_attention(attention_mask, batch_size, head_dim, query, key, value):
        rec.probs.append(_probabilities(attention_mask, head_dim, query, key, model.num_attention_heads,
                                        model.num_key_value_heads))
        return attend(attention_mask, batch_size, head_dim, query, key, value)

    def recording_embed(image):
        out = embed(image)
        rec.image_tokens.append(int(out.shape[1]))
        return out

    model.eager_attention_forward, model.embed_image = recording_attention, recording_embed
    try:
        with torch.inference_mode():
            policy.predict_action_chunk(batch)
    finally:
        model.__dict__.pop("eager_attention_forward", None)
        model.__dict__.pop("embed_image", None)
    # Call order of sample_actions: the prefix pass (one call per layer), then per denoising step
    # one call per layer whose queries are the action chunk's tokens.
    steps = rec.probs[n_layers:]
    if not steps or len(steps) % n_layers:
        raise AttentionError(f"unexpected attention call pattern: {len(rec.probs)} calls for {n_layers} layers")
    special = 1 if policy.model.add_image_special_tokens else 0
    start = 0
    for key, count in zip(keys, rec.image_tokens, strict=True):
        start += special
        if key == camera:
            break
        start += count + special
    count = rec.image_tokens[keys.index(camera)]
    side = math.isqrt(count)
    if side * side != count:
        raise AttentionError(f"{camera} has {count} tokens, not a square grid")
    chosen = torch.stack([steps[s * n_layers + layer][:, head] for s in range(len(steps) // n_layers)])
    mass = chosen[..., start:start + count].mean(dim=(0, 2))  # over denoising steps and action queries
    return mass.reshape(-1, side, side).cpu().numpy()


def load_policy(path: str | Path, device: str = "cpu"):
    """A LeRobot policy folder -> ``(policy, preprocessor)`` via LeRobot's own factory."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors


    cfg = PreTrainedConfig.from_pretrained(path)
    cfg.device = device
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg).eval()
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(path))
    return policy, pre


def attention_figure(policies: list[str | Path], frame: dict[str, Any], out: str | Path, layer: int, head: int,
                     labels: list[str] | None = None, seed: int = 0) -> Path:
    """PNG: each checkpoint's head-camera attention map overlaid on the frame's head image, side by side.

    Args:
        policies: policy folders (two in the paper's figure).
        frame: a LeRobot dataset item (``observation.*`` tensors and ``task``).
        out: the PNG path (written atomically).
        layer: attention layer.
        head: attention head.
        labels: panel titles (default: the folders' names).
        seed: torch seed of the flow-matching noise, the same for every checkpoint.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from umibridge.io import atomic_path

    if HEAD_CAMERA not in frame:
        raise AttentionError(f"the frame has no {HEAD_CAMERA!r}")
    image = frame[HEAD_CAMERA].permute(1, 2, 0).float().clamp(0, 1).numpy()
    labels = labels or [f"{Path(p).parent.name}/{Path(p).name}" for p in policies]
    grids = []
    for path in policies:
        policy, pre = load_policy(path)
        obs = {k: v for k, v in frame.items() if k.startswith("observation.")}
        obs["task"] = frame["task"]
        torch.manual_seed(seed)
        grids.append(head_camera_attention(policy, pre(obs), layer, head)[0])
    top = max(float(g.max()) for g in grids)  # one colour scale, so the panels compare
    fig, axes = plt.subplots(1, len(policies), figsize=(4 * len(policies), 4.3), squeeze=False)
    for ax, grid, label in zip(axes[0], grids, labels, strict=True):
        ax.imshow(image)
        ax.imshow(grid, cmap="inferno", alpha=0.55, extent=(0, image.shape[1], image.shape[0], 0),
                  interpolation="bilinear", vmin=0.0, vmax=top)
        ax.set(title=f"{label}\nhead-camera mass {grid.sum():.2f} (layer {layer}, head {head})")
        ax.axis("off")
    fig.suptitle(f"action-query attention on the head camera: {frame['task']}")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return out


@dataclass
class AttentionConfig:
    """``python -m umibridge.policy.attention``: two checkpoints' head-camera attention on one frame.

    Attributes:
        policies: policy folders (e.g. Naive Co-training's and Ours' ``<run>/policy``).
        dataset: a LeRobot dataset with a head camera.
        episode: episode of the frame.
        frame: frame index within the episode.
        layer: attention layer.
        head: attention head.
        out: PNG path.
    """

    policies: list[Path] = field(default_factory=list)
    dataset: Path | None = None
    episode: int = 0
    frame: int = 0
    layer: int = 0
    head: int = 0
    out: Path = Path("outputs/attention.png")

    def __post_init__(self) -> None:
        if not self.policies or self.dataset is None:
            raise ConfigError("give --policies '[DIR_A, DIR_B]' and --dataset ROOT")


def main(argv: list[str] | None = None) -> int:
    """Draw the figure for an :class:`AttentionConfig`."""
    import sys

    from umibridge.config import parse_config
    from umibridge.converters.reader import open_dataset

    cfg = parse_config(AttentionConfig, list(sys.argv[1:] if argv is None else argv), prog="umibridge.policy.attention")
    ds = open_dataset(cfg.dataset)
    start = int(ds.meta.episodes[cfg.episode]["dataset_from_index"])
    print(attention_figure(list(cfg.policies), ds[start + cfg.frame], cfg.out, cfg.layer, cfg.head))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
