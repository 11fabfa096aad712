"""The frozen DINOv2 encoder: stock ``transformers.Dinov2Model``, batched torch preprocessing, pooling.

Two ways to get weights, both through the same :class:`DinoEncoder`:

* ``Dinov2Model.from_pretrained(name_or_path)`` for real DINOv2 (``facebook/dinov2-base`` by default,
  any variant or a local folder; ``trust_remote_code`` is never passed, so only the stock class runs);
* a **random-weight** model built locally from ``Dinov2Config`` with a fixed seed (presets in
  :data:`RANDOM_PRESETS`) for tests, the demo and the benchmarks. Its id is
  ``umibridge/<preset>-random-dinov2@seed<k>`` so a cache built from it can never pass for real
  DINOv2 features; the weight checksum (sha256 of the state-dict bytes) is recorded either way.

This module imports only torch, numpy and transformers (no lerobot, datatrove or draccus), so the GPU
benchmark script can run it on a bare machine.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

DEFAULT_MODEL = "facebook/dinov2-base"

# facebook/dinov2-* preprocessor_config.json (BitImageProcessor): bicubic resize of the shortest edge
# to 256, centre crop 224, rescale 1/255, ImageNet mean/std.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
PROCESSOR_SHORTEST_EDGE_RATIO = 256 / 224

# Random-weight presets: "tiny" for tests and the demo; the ViT-S/14 and ViT-B/14 sizes for benchmarks
# (same FLOPs as dinov2-small / dinov2-base, docs/engineering.md, "Performance anchors") without any download.
RANDOM_PRESETS: dict[str, dict[str, int]] = {
    "tiny": {"hidden_size": 32, "num_hidden_layers": 2, "num_attention_heads": 2, "mlp_ratio": 4, "patch_size": 14},
    "vit-s14": {
        "hidden_size": 384,
        "num_hidden_layers": 12,
        "num_attention_heads": 6,
        "mlp_ratio": 4,
        "patch_size": 14,
    },
    "vit-b14": {
        "hidden_size": 768,
        "num_hidden_layers": 12,
        "num_attention_heads": 12,
        "mlp_ratio": 4,
        "patch_size": 14,
    },
}
RANDOM_PREFIX = "random-"  # model spec "random-vit-b14" -> preset "vit-b14"; "tiny" is accepted bare

_POOL_RE = re.compile(r"^(\d+)x\1$")
PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


class EncoderError(ValueError):
    """The encoder cannot be built as asked (unknown preset, bad pooling grid, offline and not cached...)."""


@dataclass(frozen=True)
class Preprocessing:
    """How frames become model input; recorded in every shard key.

    Attributes:
        image_size: side of the square model input, pixels (224 = 16x16 patches at patch 14).
        resize: ``"squash"`` resizes the whole frame to ``image_size`` x ``image_size`` (no-op for the
            toolkit's 224x224 videos, keeps wrist-view borders); ``"processor"`` is the HF processor's
            shortest-edge-256 resize plus centre crop (drops 12.5 % of each border at 224).
        mean: per-channel normalisation mean (ImageNet, as the DINOv2 processor).
        std: per-channel normalisation std.
        interpolation: torch interpolation mode (bicubic, as the processor's ``resample=3``).
    """

    image_size: int = 224
    resize: str = "squash"
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    interpolation: str = "bicubic"

    def __post_init__(self) -> None:
        if self.resize not in ("squash", "processor"):
            raise EncoderError(f"resize must be 'squash' or 'processor', got {self.resize!r}")
        if self.image_size < 14:
            raise EncoderError(f"image_size {self.image_size} is smaller than one patch")


@dataclass(frozen=True)
class EncoderIdentity:
    """Everything about the encoder that changes its outputs (part of every shard key)."""

    encoder_id: str
    weights_sha256: str
    hidden_size: int
    patch_size: int
    grid: int
    precision: str
    preprocessing: Preprocessing = field(default_factory=Preprocessing)
    provenance: str | None = None
    """where the weights come from, when the model's ``config.json`` says (``umibridge_provenance``, written
    by :mod:`umibridge.features.dino_pretrain`); None for DINOv2 and the random presets."""

    def to_dict(self) -> dict:
        """JSON-ready form (``provenance`` only when known, so other encoders' records are unchanged)."""
        d = asdict(self)
        if d["provenance"] is None:
            del d["provenance"]
        return d


def parse_pool(pool: str, grid: int) -> int | None:
    """Output grid side of a pooling spec: ``"full"`` -> grid, ``"NxN"`` -> N, ``"cls"`` -> None.

    Raises:
        EncoderError: unknown spec, or N does not divide the patch grid (avg-pool needs whole windows).
    """
    if pool == "cls":
        return None
    if pool == "full":
        return grid
    m = _POOL_RE.match(pool)
    if not m:
        raise EncoderError(f"pool must be 'full', 'cls' or 'NxN' (e.g. '8x8'), got {pool!r}")
    n = int(m.group(1))
    if n < 1 or grid % n:
        raise EncoderError(f"pool {pool!r} does not divide the {grid}x{grid} patch grid")
    return n


def weights_sha256(model: torch.nn.Module) -> str:
    """sha256 over the state dict (names, dtypes, shapes and raw bytes, in name order)."""
    h = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        t = tensor.detach().to("cpu").contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def random_preset_name(model: str) -> str | None:
    """The preset name if ``model`` names a random-weight preset (``tiny``, ``random-vit-b14``...), else None."""
    if model == "tiny":
        return model
    name = model.removeprefix(RANDOM_PREFIX)
    return name if model.startswith(RANDOM_PREFIX) and name in RANDOM_PRESETS else None


def build_random_dinov2(preset: str, image_size: int, seed: int):
    """A stock ``Dinov2Model`` with seeded random weights (real model code, no download)."""
    # transformers on first use: at the top it added 7 s (on top of torch's 4 s) to every
    # `umibridge features --help` on the busy 2-core box
    from transformers import Dinov2Config, Dinov2Model

    if preset not in RANDOM_PRESETS:
        raise EncoderError(f"unknown random preset {preset!r}; choose one of {sorted(RANDOM_PRESETS)}")
    config = Dinov2Config(**RANDOM_PRESETS[preset], image_size=image_size, attn_implementation="sdpa")
    # fork_rng: seeding must not disturb the caller's global RNG state.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Dinov2Model(config)
    return model


def load_dinov2(name_or_path: str, offline: bool = False, cache_dir: str | None = None):
    """``Dinov2Model.from_pretrained`` with SDPA attention; ``offline`` never touches the network."""
    from transformers import Dinov2Model  # on first use, as in build_random_dinov2

    offline = offline or os.environ.get("HF_HUB_OFFLINE", "0") not in ("", "0", "false", "False")
    try:
        return Dinov2Model.from_pretrained(
            name_or_path, attn_implementation="sdpa", local_files_only=offline, cache_dir=cache_dir
        )
    except OSError as e:
        hint = " (offline: the model must already be in the local HF cache or be a folder)" if offline else ""
        raise EncoderError(f"cannot load DINOv2 {name_or_path!r}{hint}: {e}") from e


class DinoEncoder:
    """Frozen DINOv2 in inference mode: uint8 frames in, (CLS, pooled patch grid) out.

    Args:
        model: a ``transformers.Dinov2Model``.
        encoder_id: stable name recorded in the cache (``facebook/dinov2-base``, ``umibridge/...@seed0``).
        preprocessing: input geometry and normalisation.
        device: torch device string.
        precision: ``fp32``, ``bf16`` or ``fp16`` compute (weights are cast; fp16/bf16 are for GPUs).
    """

    def __init__(
        self,
        model,
        encoder_id: str,
        preprocessing: Preprocessing | None = None,
        device: str = "cpu",
        precision: str = "fp32",
    ) -> None:
        if precision not in PRECISIONS:
            raise EncoderError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
        self.preprocessing = preprocessing or Preprocessing()
        self.device = torch.device(device)
        self.compute_dtype = PRECISIONS[precision]
        checksum = weights_sha256(model)  # of the stored weights, before any cast
        # Inference mode (train(False), the same as calling .eval), frozen weights.
        self.model = model.to(device=self.device, dtype=self.compute_dtype).train(False).requires_grad_(False)
        cfg = model.config
        self.identity = EncoderIdentity(
            encoder_id=encoder_id,
            weights_sha256=checksum,
            hidden_size=int(cfg.hidden_size),
            patch_size=int(cfg.patch_size),
            grid=self.preprocessing.image_size // int(cfg.patch_size),
            precision=precision,
            preprocessing=self.preprocessing,
            provenance=getattr(cfg, "umibridge_provenance", None),
        )
        size = self.preprocessing.image_size
        if size % cfg.patch_size:
            raise EncoderError(f"image_size {size} is not a multiple of the patch size {cfg.patch_size}")
        self._mean = torch.tensor(self.preprocessing.mean, device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(self.preprocessing.std, device=self.device).view(1, 3, 1, 1)

    @classmethod
    def load(
        cls,
        model: str = DEFAULT_MODEL,
        *,
        preprocessing: Preprocessing | None = None,
        device: str = "cpu",
        precision: str = "fp32",
        seed: int = 0,
        offline: bool = False,
        cache_dir: str | None = None,
    ) -> DinoEncoder:
        """Build from a model spec: a random preset (``tiny``, ``random-vit-s14``...), a hub id or a folder."""
        preprocessing = preprocessing or Preprocessing()
        preset = random_preset_name(model)
        if preset is not None:
            net = build_random_dinov2(preset, preprocessing.image_size, seed)
            return cls(net, f"umibridge/{preset}-random-dinov2@seed{seed}", preprocessing, device, precision)
        net = load_dinov2(model, offline=offline, cache_dir=cache_dir)
        return cls(net, model, preprocessing, device, precision)

    @property
    def grid(self) -> int:
        """Patch grid side at the configured input size (16 for 224 / patch 14)."""
        return self.identity.grid

    @property
    def hidden_size(self) -> int:
        """Token width D (768 for ViT-B)."""
        return self.identity.hidden_size

    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 ``(B, H, W, 3)`` RGB frames -> normalised ``(B, 3, S, S)`` model input, on the device.

        Runs on whole batches in torch (on the GPU when there is one): the uint8 frames are 4x smaller
        to move than float pixels.
        """
        p = self.preprocessing
        x = frames.to(self.device, non_blocking=True).permute(0, 3, 1, 2).float().div_(255.0)
        h, w = x.shape[-2:]
        if p.resize == "processor":
            short = round(p.image_size * PROCESSOR_SHORTEST_EDGE_RATIO)
            scale = short / min(h, w)
            size = (max(short, round(h * scale)), max(short, round(w * scale)))
            x = F.interpolate(x, size=size, mode=p.interpolation, antialias=True, align_corners=False)
            top, left = (size[0] - p.image_size) // 2, (size[1] - p.image_size) // 2
            x = x[..., top : top + p.image_size, left : left + p.image_size]
        elif (h, w) != (p.image_size, p.image_size):
            x = F.interpolate(
                x, size=(p.image_size, p.image_size), mode=p.interpolation, antialias=True, align_corners=False
            )
        x = (x - self._mean) / self._std
        return x.to(self.compute_dtype)

    @torch.inference_mode()
    def encode(self, pixels: torch.Tensor, pool: str = "full") -> tuple[torch.Tensor, torch.Tensor | None]:
        """Model input -> ``(cls (B, D), grid (B, n, n, D) or None)`` on the device, compute dtype.

        ``cls`` and the patch tokens are ``last_hidden_state`` (after DINOv2's final layernorm, so CLS
        equals ``pooler_output``); ``pool`` is ``full``, ``NxN`` (average over whole windows) or ``cls``.
        """
        out_side = parse_pool(pool, self.grid)
        tokens = self.model(pixel_values=pixels).last_hidden_state
        cls_token = tokens[:, 0]
        if out_side is None:
            return cls_token, None
        b, n, d = tokens.shape
        g = self.grid
        patches = tokens[:, 1 : 1 + g * g].reshape(b, g, g, d)
        if out_side != g:
            k = g // out_side
            patches = F.avg_pool2d(patches.permute(0, 3, 1, 2), kernel_size=k).permute(0, 2, 3, 1)
        return cls_token, patches

    def __call__(self, frames: np.ndarray | torch.Tensor, pool: str = "full") -> tuple[np.ndarray, np.ndarray | None]:
        """Convenience: uint8 frames -> float32 numpy ``(cls, grid)`` (used by tests and checks)."""
        frames = torch.as_tensor(frames)
        cls_token, grid = self.encode(self.preprocess(frames), pool)
        to_np = lambda t: None if t is None else t.float().cpu().numpy()  # noqa: E731
        return to_np(cls_token), to_np(grid)
