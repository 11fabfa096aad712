"""``umibridge encoder``: DINO self-supervised pretraining of a small ViT on the synthetic world's frames.

Offline there are no DINOv2 weights, and the random-weight ``tiny`` encoder gives features with little
structure. This trains a small stock ``transformers.Dinov2Model`` with the DINO objective (Caron et al.
2021, "Emerging Properties in Self-Supervised Vision Transformers") on the **frames only** of the
converted LeRobot datasets (decoded from their mp4 files; no action, state, task or ground-truth column
is read), and saves the teacher backbone with ``save_pretrained`` (``config.json`` + ``model.safetensors``),
so ``umibridge features --model <out>`` loads it as a local DINOv2 through the same frozen-encoder code
path; its weights checksum (part of every shard key) gives its features their own cache key.

The method, as in DINO: a student and a teacher of the same architecture (backbone + projection head
ending in L2-normalised prototypes); the teacher is the exponential moving average of the student.
Each frame gives 2 global crops and ``n_local_crops`` small local crops (random resized crop, flip,
colour jitter, grayscale, blur, solarisation); the teacher sees the global crops only, its softmax is
centred (a running mean of its outputs, subtracted) and sharpened (low temperature); the loss is the
cross-entropy between the teacher's distribution of one view and the student's of every other view.

One file, in order: config, data (frames and augmentation), model, loop, checkpoint (exact resume:
weights, optimiser, centre, RNG and step in one safetensors file), then the export and ``main``.
A linear probe that measures a feature cache closes the file (``umibridge encoder probe``).

Example::

    umibridge encoder --datasets outputs/demo/datasets --out outputs/demo/encoder --steps 300
    umibridge features --datasets outputs/demo/datasets --model outputs/demo/encoder --out outputs/demo/features_dino
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from umibridge.config import ConfigError, InputError, parse_config
from umibridge.features.encoder import IMAGENET_MEAN, IMAGENET_STD
from umibridge.schema import CAMERA_ROLES

PROVENANCE = "DINO-pretrained on the synthetic world's frames (self-supervised, no labels)"
"""The label written into the exported ``config.json`` (``umibridge_provenance``), hence into every feature
cache built from it (``feature_store.json``: ``encoder.provenance``)."""
CHECKPOINT_FORMAT = "umibridge-dino-pretrain/1"
"""Format tag in each checkpoint's safetensors metadata."""
CENTERINGS = ("ema", "sinkhorn")  # DinoPretrainConfig.centering
RESUMABLE = frozenset({"out", "datasets", "steps", "stop_at", "resume", "overwrite", "progress", "log_every",
                       "checkpoint_every", "threads"})
"""Fields a ``--resume`` may change; any other change from the checkpoint's settings is refused."""


# ==== config ==========================================================================================
@dataclass
class DinoPretrainConfig:
    """DINO self-supervised pretraining of a small Dinov2 on the frames of LeRobot datasets."""

    datasets: Path = Path("outputs/demo/datasets")
    """folder of LeRobot datasets (every sub-folder with ``meta/info.json``); only their videos are read."""
    out: Path = Path("outputs/demo/encoder")
    """output folder: ``config.json`` + ``model.safetensors`` (the teacher backbone, loadable with
    ``umibridge features --model <out>``), ``checkpoints/``, ``metrics.jsonl``, ``summary.json``, README.md."""
    cameras: list[str] | None = None
    """camera roles whose frames are used (default: every camera of every dataset)."""
    frame_stride: int = 10
    """keep every k-th frame of each episode (consecutive frames at 30 fps are near duplicates)."""
    max_frames: int = 4000
    """at most this many frames (evenly subsampled), held in memory as uint8."""
    frame_size: int = 160
    """side the kept frames are resized to before cropping (square)."""
    hidden_size: int = 64
    """ViT width D."""
    num_hidden_layers: int = 4
    """ViT depth."""
    num_attention_heads: int = 4
    """attention heads (must divide ``hidden_size``)."""
    mlp_ratio: int = 4
    """MLP width / D."""
    patch_size: int = 14
    """patch side, pixels (14 as DINOv2: 224 input -> 16x16 patches)."""
    image_size: int = 224
    """input side the position embeddings are made for (the feature stage's default input; other sizes
    interpolate them)."""
    global_size: int = 112
    """side of the two global crops."""
    local_size: int = 56
    """side of the local crops."""
    n_local_crops: int = 4
    """local crops per frame (0: global crops only)."""
    global_scale: tuple[float, float] = (0.3, 1.0)
    """area fraction range of a global crop."""
    local_scale: tuple[float, float] = (0.05, 0.3)
    """area fraction range of a local crop."""
    out_dim: int = 256
    """prototypes K of the DINO head (the softmax's size)."""
    head_hidden: int = 256
    """hidden width of the DINO head's MLP."""
    head_bottleneck: int = 64
    """bottleneck width of the DINO head (L2-normalised before the prototypes)."""
    steps: int = 300
    """optimiser updates; the cosine schedules span them."""
    batch_size: int = 32
    """frames per update."""
    lr: float = 2e-4
    """peak learning rate (AdamW), after a linear warm-up."""
    min_lr: float = 1e-5
    """learning rate at the end of the cosine decay."""
    warmup_steps: int = 30
    """linear learning-rate warm-up, updates."""
    weight_decay: float = 0.04
    """weight decay at the start (cosine to ``weight_decay_end``); none on biases and norms."""
    weight_decay_end: float = 0.04
    """weight decay at the end."""
    momentum_teacher: float = 0.996
    """EMA momentum of the teacher at the start (cosine to 1)."""
    teacher_temp: float = 0.04
    """teacher softmax temperature (sharpening), after its warm-up."""
    warmup_teacher_temp: float = 0.04
    """teacher temperature at the start (linear to ``teacher_temp`` over ``warmup_teacher_temp_steps``)."""
    warmup_teacher_temp_steps: int = 0
    """teacher temperature warm-up, updates."""
    student_temp: float = 0.1
    """student softmax temperature."""
    center_momentum: float = 0.9
    """momentum of the running centre of the teacher's outputs (``centering`` ``ema``)."""
    centering: str = "ema"
    """how the teacher's outputs are kept from collapsing: ``ema`` (DINO: subtract a running centre, then
    sharpen) or ``sinkhorn`` (DINOv2: ``sinkhorn_iterations`` of Sinkhorn-Knopp spread each batch evenly over
    the prototypes). With ``ema`` the 300-update demo-world run drifted towards the uniform output
    (docs/features.md)."""
    sinkhorn_iterations: int = 3
    """Sinkhorn-Knopp normalisations per batch (DINOv2's 3)."""
    clip_grad: float = 3.0
    """gradient-norm clip (0: none)."""
    freeze_last_layer_steps: int = 10
    """updates during which the prototypes are not trained (DINO's first-epoch freeze)."""
    seed: int = 0
    """seed of the initial weights, the frame sampling and the augmentation."""
    device: str = "cpu"
    """``cpu``, ``cuda`` or ``auto`` (CUDA when present)."""
    threads: int = 1
    """CPU threads (0 = torch default)."""
    log_every: int = 10
    """metrics JSONL period, updates."""
    checkpoint_every: int = 100
    """checkpoint period, updates (the last update always writes one)."""
    stop_at: int | None = None
    """end this run (with a checkpoint) after this update; the schedules still span ``steps`` and ``--resume``
    continues."""
    resume: bool = False
    """continue from the newest checkpoint in ``out/checkpoints`` (settings must match, except the
    :data:`RESUMABLE` fields)."""
    overwrite: bool = False
    """start afresh in an ``out`` that holds a run, deleting that run's files first."""
    progress: bool = True
    """tqdm progress bar."""

    def __post_init__(self) -> None:
        self.datasets, self.out = Path(self.datasets), Path(self.out)
        self.global_scale, self.local_scale = tuple(self.global_scale), tuple(self.local_scale)
        if self.resume and self.overwrite:
            raise ConfigError("resume and overwrite are exclusive")
        for cam in self.cameras or ():
            if cam not in CAMERA_ROLES:
                raise ConfigError(f"unknown camera {cam!r}; choose from {CAMERA_ROLES}")
        for name in ("frame_stride", "max_frames", "hidden_size", "num_hidden_layers", "num_attention_heads",
                     "steps", "batch_size", "out_dim", "log_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.hidden_size % self.num_attention_heads:
            raise ConfigError("num_attention_heads must divide hidden_size")
        for name in ("global_size", "local_size", "image_size"):
            if getattr(self, name) % self.patch_size:
                raise ConfigError(f"{name} {getattr(self, name)} is not a multiple of patch_size {self.patch_size}")
        for name in ("global_scale", "local_scale"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi <= 1:
                raise ConfigError(f"{name} must be 0 < lo <= hi <= 1, got {(lo, hi)}")
        if self.centering not in CENTERINGS:
            raise ConfigError(f"centering must be one of {CENTERINGS}, got {self.centering!r}")
        if self.sinkhorn_iterations < 1:
            raise ConfigError(f"sinkhorn_iterations must be >= 1, got {self.sinkhorn_iterations}")
        if self.stop_at is not None and not 1 <= self.stop_at <= self.steps:
            raise ConfigError(f"stop_at must be in 1..steps ({self.steps}), got {self.stop_at}")

    def resolved_device(self) -> str:
        """``auto`` -> ``cuda`` when available, else ``cpu``."""
        if self.device != "auto":
            return self.device
        return "cuda" if torch.cuda.is_available() else "cpu"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready settings."""
        d = dataclasses.asdict(self)
        d["datasets"], d["out"] = str(self.datasets), str(self.out)
        d["global_scale"], d["local_scale"] = list(self.global_scale), list(self.local_scale)
        return d


# ==== data ============================================================================================
def load_frames(cfg: DinoPretrainConfig) -> tuple[torch.Tensor, dict[str, int]]:
    """Decode the kept frames of every dataset/camera: ``(N, S, S, 3)`` uint8 and the count per source.

    Only the mp4 files are read (through :mod:`umibridge.features.source`): no parquet column, task or
    ground truth, so nothing the probes later measure can leak into the pretraining.
    """
    from umibridge.features.source import DatasetVideos, decode_episode
    from umibridge.io import dataset_folders

    roots = dataset_folders(cfg.datasets) if cfg.datasets.is_dir() else []
    if not roots:
        raise InputError(f"--datasets {cfg.datasets} holds no LeRobot dataset (sub-folders with meta/info.json)")
    chunks, counts = [], {}
    for root in roots:
        videos = DatasetVideos.open(root)
        for cam in videos.cameras:
            if cfg.cameras is not None and cam not in cfg.cameras:
                continue
            n = 0
            for ep in videos.episodes[cam]:
                for _, frames in decode_episode(ep, stride=cfg.frame_stride, chunk=256):
                    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float()
                    if x.shape[-2:] != (cfg.frame_size, cfg.frame_size):
                        x = F.interpolate(x, size=(cfg.frame_size,) * 2, mode="bilinear", antialias=True,
                                          align_corners=False)
                    chunks.append(x.round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous())
                    n += len(frames)
            counts[f"{videos.name}/{cam}"] = n
    if not chunks:
        raise InputError(f"no frames in {cfg.datasets} for cameras {cfg.cameras}")
    frames = torch.cat(chunks)
    if len(frames) > cfg.max_frames:  # evenly spaced, deterministic
        frames = frames[torch.linspace(0, len(frames) - 1, cfg.max_frames).round().long()]
    return frames, counts


def _uniform(n: int, lo: float, hi: float, g: torch.Generator) -> torch.Tensor:
    return torch.rand(n, generator=g) * (hi - lo) + lo


def random_resized_crop(x: torch.Tensor, size: int, scale: tuple[float, float], g: torch.Generator) -> torch.Tensor:
    """Batched RandomResizedCrop + horizontal flip through one affine grid per image (bilinear)."""
    b = x.shape[0]
    area = _uniform(b, *scale, g)
    ratio = torch.exp(_uniform(b, math.log(3 / 4), math.log(4 / 3), g))
    w = torch.sqrt(area * ratio).clamp(max=1.0)  # fractions of the side
    h = torch.sqrt(area / ratio).clamp(max=1.0)
    cx = (torch.rand(b, generator=g) * 2 - 1) * (1 - w)
    cy = (torch.rand(b, generator=g) * 2 - 1) * (1 - h)
    flip = torch.where(torch.rand(b, generator=g) < 0.5, -1.0, 1.0)
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0], theta[:, 0, 2], theta[:, 1, 1], theta[:, 1, 2] = w * flip, cx, h, cy
    grid = F.affine_grid(theta, [b, 3, size, size], align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)


def _gaussian_blur(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Per-image separable Gaussian blur (``sigma`` in pixels, one per image)."""
    b, c, hgt, wid = x.shape
    radius = max(1, int(math.ceil(2 * float(sigma.max()))))
    t = torch.arange(-radius, radius + 1, dtype=x.dtype)
    k = torch.exp(-(t[None] ** 2) / (2 * sigma[:, None] ** 2))
    k = (k / k.sum(1, keepdim=True)).repeat_interleave(c, 0)  # (b*c, 2r+1)
    y = x.reshape(1, b * c, hgt, wid)
    y = F.conv2d(F.pad(y, (radius, radius, 0, 0), mode="reflect"), k[:, None, None, :], groups=b * c)
    y = F.conv2d(F.pad(y, (0, 0, radius, radius), mode="reflect"), k[:, None, :, None], groups=b * c)
    return y.reshape(b, c, hgt, wid)


def photometric(x: torch.Tensor, g: torch.Generator, blur_p: float, solarize_p: float) -> torch.Tensor:
    """DINO's colour augmentation on ``[0, 1]`` images: jitter (p 0.8: brightness/contrast 0.4, saturation
    0.2; no hue), grayscale (p 0.2), Gaussian blur (p ``blur_p``), solarisation (p ``solarize_p``).

    Every random number is drawn whatever the coin flips say, so the RNG advances the same per batch.
    """
    b = x.shape[0]
    col = lambda t: t.view(b, 1, 1, 1)  # noqa: E731
    jitter = col(torch.rand(b, generator=g) < 0.8)
    bright, contrast, sat = (_uniform(b, 0.6, 1.4, g), _uniform(b, 0.6, 1.4, g), _uniform(b, 0.8, 1.2, g))
    gray_p, blur_on, sol_on = (torch.rand(b, generator=g) for _ in range(3))
    sigma = _uniform(b, 0.1, 2.0, g) * (x.shape[-1] / 224)
    lum = lambda t: (0.299 * t[:, :1] + 0.587 * t[:, 1:2] + 0.114 * t[:, 2:3])  # noqa: E731
    y = (x * col(bright)).clamp(0, 1)
    mean = lum(y).mean(dim=(1, 2, 3), keepdim=True)
    y = ((y - mean) * col(contrast) + mean).clamp(0, 1)
    y = (lum(y) + (y - lum(y)) * col(sat)).clamp(0, 1)
    x = torch.where(jitter, y, x)
    x = torch.where(col(gray_p < 0.2), lum(x).expand_as(x), x)
    if blur_p > 0:
        x = torch.where(col(blur_on < blur_p), _gaussian_blur(x, sigma), x)
    if solarize_p > 0:
        x = torch.where(col(sol_on < solarize_p) & (x >= 0.5), 1 - x, x)
    return x


class MultiCrop:
    """uint8 ``(B, S, S, 3)`` frames -> 2 global crops and ``n_local_crops`` local crops, normalised.

    Global crop 1 is always blurred, global 2 blurred with p 0.1 and solarised with p 0.2, locals blurred
    with p 0.5 (DINO's recipe).
    """

    def __init__(self, cfg: DinoPretrainConfig) -> None:
        self.cfg = cfg
        self.mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        self.std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)

    def __call__(self, frames: torch.Tensor, g: torch.Generator) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Returns ``(globals, locals)``, each a list of ``(B, 3, s, s)`` float tensors."""
        c = self.cfg
        x = frames.permute(0, 3, 1, 2).float().div_(255.0)
        norm = lambda t: (t - self.mean) / self.std  # noqa: E731
        globals_ = [
            norm(photometric(random_resized_crop(x, c.global_size, c.global_scale, g), g, blur, sol))
            for blur, sol in ((1.0, 0.0), (0.1, 0.2))
        ]
        locals_ = [
            norm(photometric(random_resized_crop(x, c.local_size, c.local_scale, g), g, 0.5, 0.0))
            for _ in range(c.n_local_crops)
        ]
        return globals_, locals_


# ==== model ===========================================================================================
def build_backbone(cfg: DinoPretrainConfig):
    """A stock ``transformers.Dinov2Model`` of the configured size, seeded (the student's initial weights)."""
    from transformers import Dinov2Config, Dinov2Model

    config = Dinov2Config(
        hidden_size=cfg.hidden_size,
        num_hidden_layers=cfg.num_hidden_layers,
        num_attention_heads=cfg.num_attention_heads,
        mlp_ratio=cfg.mlp_ratio,
        patch_size=cfg.patch_size,
        image_size=cfg.image_size,
        drop_path_rate=0.0,
        attn_implementation="sdpa",
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        return Dinov2Model(config)


class DinoHead(nn.Module):
    """DINO projection head: 3-layer MLP -> L2-normalised bottleneck -> prototypes of unit norm.

    The prototypes are DINO's weight-normalised last layer with its norm fixed to 1 (``norm_last_layer``).
    """

    def __init__(self, in_dim: int, hidden: int, bottleneck: int, out_dim: int, seed: int) -> None:
        super().__init__()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed + 1)
            self.mlp = nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                     nn.Linear(hidden, bottleneck))
            for m in self.mlp:
                if isinstance(m, nn.Linear):
                    nn.init.trunc_normal_(m.weight, std=0.02)
                    nn.init.zeros_(m.bias)
            self.prototypes = nn.Parameter(torch.randn(out_dim, bottleneck) * 0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, in_dim)`` -> logits ``(B, out_dim)`` (cosine similarities to the prototypes)."""
        z = F.normalize(self.mlp(x), dim=-1)
        return F.linear(z, F.normalize(self.prototypes, dim=-1))


class DinoNet(nn.Module):
    """Backbone (CLS token of ``last_hidden_state``, the feature stage's ``cls``) + DINO head."""

    def __init__(self, backbone, head: DinoHead) -> None:
        super().__init__()
        self.backbone, self.head = backbone, head

    def forward(self, crops: list[torch.Tensor]) -> torch.Tensor:
        """Same-size crops are batched together (one backbone call per resolution); logits in crop order."""
        out, i = [], 0
        while i < len(crops):
            j = i
            while j < len(crops) and crops[j].shape == crops[i].shape:
                j += 1
            cls = self.backbone(pixel_values=torch.cat(crops[i:j])).last_hidden_state[:, 0]
            out.append(self.head(cls))
            i = j
        return torch.cat(out)


class DinoLoss(nn.Module):
    """Cross-entropy between the centred, sharpened teacher softmax of each global view and the student's
    softmax of every other view; updates the centre (EMA of the teacher's batch mean).
    """

    def __init__(self, out_dim: int, student_temp: float, center_momentum: float, centering: str = "ema",
                 sinkhorn_iterations: int = 3) -> None:
        super().__init__()
        self.student_temp, self.center_momentum = student_temp, center_momentum
        self.centering, self.sinkhorn_iterations = centering, sinkhorn_iterations
        self.register_buffer("center", torch.zeros(1, out_dim))

    def teacher_probabilities(self, teacher_logits: torch.Tensor, teacher_temp: float) -> torch.Tensor:
        """(B, K) targets: centred and sharpened softmax (``ema``), or Sinkhorn-Knopp's equipartition of the batch
        over the K prototypes, each row then a distribution (``sinkhorn``; Caron et al. 2020, DINOv2).
        """
        if self.centering == "ema":
            return F.softmax((teacher_logits - self.center) / teacher_temp, dim=-1)
        q = torch.exp((teacher_logits - teacher_logits.max()) / teacher_temp).t()  # (K, B); max: no overflow
        k, b = q.shape
        q = q / q.sum()
        for _ in range(self.sinkhorn_iterations):
            q = q / (q.sum(dim=1, keepdim=True) * k)  # every prototype carries 1/K of the batch
            q = q / (q.sum(dim=0, keepdim=True) * b)  # every sample 1/B
        return (q * b).t()

    def forward(self, student_logits: torch.Tensor, teacher_logits: torch.Tensor, n_crops: int,
                teacher_temp: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns ``(loss, teacher probabilities)``.

        The student's logits are ``n_crops`` equal chunks (2 globals first), the teacher's the 2 globals.
        """
        s = (student_logits / self.student_temp).log_softmax(-1).chunk(n_crops)
        t_prob = self.teacher_probabilities(teacher_logits, teacher_temp).detach()
        t = t_prob.chunk(2)
        total, terms = 0.0, 0
        for iq, q in enumerate(t):
            for v in range(n_crops):
                if v == iq:  # never the same view
                    continue
                total = total + torch.sum(-q * s[v], dim=-1).mean()
                terms += 1
        with torch.no_grad():
            batch_center = teacher_logits.mean(0, keepdim=True)
            self.center.mul_(self.center_momentum).add_(batch_center * (1 - self.center_momentum))
        return total / terms, t_prob


def _cosine(step: int, steps: int, start: float, end: float, warmup: int = 0, warmup_start: float = 0.0) -> float:
    if step < warmup:
        return warmup_start + (start - warmup_start) * step / warmup
    span = max(1, steps - warmup)
    return end + 0.5 * (start - end) * (1 + math.cos(math.pi * (step - warmup) / span))


# ==== loop ============================================================================================
class Trainer:
    """Student, teacher, loss, optimiser and RNG of one run; :meth:`step` is one DINO update."""

    def __init__(self, cfg: DinoPretrainConfig, frames: torch.Tensor) -> None:
        self.cfg, self.frames = cfg, frames
        self.device = torch.device(cfg.resolved_device())
        make = lambda: DinoNet(build_backbone(cfg), DinoHead(cfg.hidden_size, cfg.head_hidden,  # noqa: E731
                                                             cfg.head_bottleneck, cfg.out_dim, cfg.seed))
        self.student = make().to(self.device)
        self.teacher = make().to(self.device).requires_grad_(False)
        self.teacher.load_state_dict(self.student.state_dict())
        self.loss = DinoLoss(cfg.out_dim, cfg.student_temp, cfg.center_momentum, cfg.centering,
                             cfg.sinkhorn_iterations).to(self.device)
        decay, no_decay = [], []
        for name, p in self.student.named_parameters():
            (no_decay if p.ndim <= 1 or name.endswith(".bias") else decay).append(p)
        self.optimizer = torch.optim.AdamW([{"params": decay}, {"params": no_decay, "weight_decay": 0.0}],
                                           lr=cfg.lr)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.crops = MultiCrop(cfg)
        self.step_done = 0

    def schedules(self, step: int) -> dict[str, float]:
        """lr, weight decay, teacher momentum and temperature at update ``step`` (0-based)."""
        c = self.cfg
        temp = c.teacher_temp
        if step < c.warmup_teacher_temp_steps:
            temp = c.warmup_teacher_temp + (c.teacher_temp - c.warmup_teacher_temp) * step / c.warmup_teacher_temp_steps
        return {
            "lr": _cosine(step, c.steps, c.lr, c.min_lr, c.warmup_steps),
            "weight_decay": _cosine(step, c.steps, c.weight_decay, c.weight_decay_end),
            "momentum": _cosine(step, c.steps, c.momentum_teacher, 1.0),
            "teacher_temp": temp,
        }

    def step(self) -> dict[str, float]:
        """One update: multi-crop, teacher on the globals, student on all crops, AdamW, EMA of the teacher."""
        c, s = self.cfg, self.schedules(self.step_done)
        for i, group in enumerate(self.optimizer.param_groups):
            group["lr"] = s["lr"]
            group["weight_decay"] = s["weight_decay"] if i == 0 else 0.0
        idx = torch.randint(len(self.frames), (c.batch_size,), generator=self.generator)
        globals_, locals_ = self.crops(self.frames[idx], self.generator)
        globals_ = [t.to(self.device) for t in globals_]
        locals_ = [t.to(self.device) for t in locals_]
        self.student.train()
        with torch.no_grad():
            teacher_logits = self.teacher(globals_)
        student_logits = self.student(globals_ + locals_)
        loss, t_prob = self.loss(student_logits, teacher_logits, 2 + len(locals_), s["teacher_temp"])
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = float(nn.utils.clip_grad_norm_(self.student.parameters(), c.clip_grad or float("inf")))
        if self.step_done < c.freeze_last_layer_steps:
            self.student.head.prototypes.grad = None
        self.optimizer.step()
        with torch.no_grad():
            m = s["momentum"]
            for ps, pt in zip(self.student.parameters(), self.teacher.parameters(), strict=True):
                pt.mul_(m).add_(ps.detach(), alpha=1 - m)
        self.step_done += 1
        mean_prob = t_prob.mean(0)
        return {
            "step": self.step_done,
            "loss": loss.item(),
            "teacher_entropy": float(-(t_prob * t_prob.clamp_min(1e-12).log()).sum(-1).mean()),
            "teacher_batch_entropy": float(-(mean_prob * mean_prob.clamp_min(1e-12).log()).sum()),
            "grad_norm": grad_norm,
            **s,
        }

    # ---- checkpoint ---------------------------------------------------------------------------------
    def _optimizer_params(self) -> list[torch.Tensor]:
        """Parameters in the optimiser's own numbering (group by group), the keys of its state dict."""
        return [p for group in self.optimizer.param_groups for p in group["params"]]

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """Everything the next update depends on, as named CPU tensors (the safetensors payload)."""
        out = {f"student.{k}": v for k, v in self.student.state_dict().items()}
        out |= {f"teacher.{k}": v for k, v in self.teacher.state_dict().items()}
        out["loss.center"] = self.loss.center
        for i, p in enumerate(self._optimizer_params()):
            for k, v in self.optimizer.state.get(p, {}).items():
                out[f"optim.{i}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
        out["rng.generator"] = self.generator.get_state()
        return {k: v.detach().to("cpu").contiguous().clone() for k, v in out.items()}

    def save(self, path: Path) -> None:
        """Write a checkpoint atomically (``<path>.partial`` then rename)."""
        from safetensors.torch import save_file

        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".partial")
        meta = {"format": CHECKPOINT_FORMAT, "step": str(self.step_done),
                "config": json.dumps(self.cfg.to_dict(), sort_keys=True)}
        save_file(self.state_tensors(), str(tmp), metadata=meta)
        tmp.replace(path)

    def load(self, path: Path) -> None:
        """Restore a checkpoint written by :meth:`save` (the config check is :func:`check_resumable`'s)."""
        from safetensors import safe_open
        from safetensors.torch import load_file

        with safe_open(str(path), "pt") as f:
            meta = f.metadata()
        tensors = load_file(str(path))
        for prefix, module in (("student.", self.student), ("teacher.", self.teacher)):
            module.load_state_dict({k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)})
        self.loss.center.copy_(tensors["loss.center"])
        params = self._optimizer_params()
        state: dict[int, dict[str, torch.Tensor]] = {}
        for k, v in tensors.items():
            if k.startswith("optim."):
                _, i, name = k.split(".", 2)
                state.setdefault(int(i), {})[name] = v
        sd = self.optimizer.state_dict()
        sd["state"] = {i: {n: t.to(params[i].device) if n != "step" else t for n, t in st.items()}
                       for i, st in state.items()}
        self.optimizer.load_state_dict(sd)
        self.generator.set_state(tensors["rng.generator"])
        self.step_done = int(meta["step"])


def checkpoint_path(out: Path, step: int) -> Path:
    """``out/checkpoints/step_000300.safetensors``."""
    return out / "checkpoints" / f"step_{step:06d}.safetensors"


def latest_checkpoint(out: Path) -> Path | None:
    """Newest checkpoint in ``out/checkpoints`` (None if there is none)."""
    found = sorted((out / "checkpoints").glob("step_*.safetensors"))
    return found[-1] if found else None


def check_resumable(cfg: DinoPretrainConfig, path: Path) -> None:
    """Refuse a ``--resume`` whose settings differ from the checkpoint's outside :data:`RESUMABLE`."""
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    saved, now = json.loads(meta["config"]), cfg.to_dict()
    changed = sorted(k for k in now if k not in RESUMABLE and saved.get(k) != now[k])
    if changed:
        raise InputError(f"--resume: {', '.join(changed)} differ from the checkpoint {path.name}; "
                         f"only {sorted(RESUMABLE)} may change")


RUN_FILES = ("checkpoints", "metrics.jsonl", "summary.json", "config.json", "model.safetensors", "README.md",
             "pretrain_config.json")
"""What a run writes in ``out`` (deleted by ``--overwrite``)."""


def prepare_out(cfg: DinoPretrainConfig) -> Path | None:
    """Check ``out`` against resume/overwrite; returns the checkpoint to resume from (None: fresh start)."""
    out = cfg.out
    held = [n for n in RUN_FILES if (out / n).exists()]
    if cfg.resume:
        ckpt = latest_checkpoint(out)
        if ckpt is None:
            raise InputError(f"--resume: no checkpoint in {out / 'checkpoints'}")
        check_resumable(cfg, ckpt)
        return ckpt
    if held and not cfg.overwrite:
        raise InputError(f"--out {out} holds a run ({', '.join(held)}): pass --resume true or --overwrite true")
    for n in held:
        p = out / n
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    return None


def export(trainer: Trainer, summary: dict[str, Any]) -> None:
    """Save the teacher backbone as a local Dinov2 (``config.json`` + ``model.safetensors``) and its card."""
    cfg, out = trainer.cfg, trainer.cfg.out
    backbone = trainer.teacher.backbone
    backbone.config.umibridge_provenance = PROVENANCE
    backbone.config.umibridge_pretraining = {"method": "DINO (Caron et al. 2021)", "steps": trainer.step_done,
                                             "frames": summary["frames"], "seed": cfg.seed}
    backbone.to("cpu").save_pretrained(str(out), safe_serialization=True)
    (out / "README.md").write_text(
        f"# umibridge DINO encoder\n\n{PROVENANCE}.\n\n"
        f"A stock `transformers.Dinov2Model` (D={cfg.hidden_size}, {cfg.num_hidden_layers} layers, "
        f"{cfg.num_attention_heads} heads, patch {cfg.patch_size}): the EMA teacher after {trainer.step_done} "
        f"DINO updates of {cfg.batch_size} frames on {summary['frames']} frames of `{cfg.datasets}`. "
        f"Not DINOv2: load it with `umibridge features --model {out}`.\n\n"
        f"```json\n{json.dumps(summary, indent=2, sort_keys=True)}\n```\n")


def run(cfg: DinoPretrainConfig, frames: torch.Tensor | None = None) -> dict[str, Any]:
    """Pretrain (or resume) and export; returns the summary. ``frames`` replaces the decoded ones (tests)."""
    from tqdm.auto import tqdm

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    ckpt = prepare_out(cfg)
    counts: dict[str, int] = {}
    if frames is None:
        frames, counts = load_frames(cfg)
    decode_s = time.perf_counter() - t0
    trainer = Trainer(cfg, frames)
    metrics_path = cfg.out / "metrics.jsonl"
    previous_s = 0.0
    if ckpt is not None:
        trainer.load(ckpt)
        kept = [ln for ln in metrics_path.read_text().splitlines() if json.loads(ln)["step"] <= trainer.step_done] \
            if metrics_path.exists() else []
        metrics_path.write_text("".join(ln + "\n" for ln in kept))
        if (cfg.out / "summary.json").exists():
            previous_s = json.loads((cfg.out / "summary.json").read_text()).get("train_seconds", 0.0)
    (cfg.out / "pretrain_config.json").write_text(json.dumps(cfg.to_dict(), indent=2, sort_keys=True))
    stop = cfg.stop_at or cfg.steps
    last: dict[str, float] = {}
    t_train = time.perf_counter()
    with open(metrics_path, "a") as log, tqdm(total=stop, initial=trainer.step_done, desc="dino", unit="step",
                                              disable=not cfg.progress) as bar:
        while trainer.step_done < stop:
            last = trainer.step()
            bar.update(1)
            bar.set_postfix(loss=f"{last['loss']:.3f}")
            if trainer.step_done % cfg.log_every == 0 or trainer.step_done == stop:
                log.write(json.dumps(last) + "\n")
                log.flush()
            if trainer.step_done % cfg.checkpoint_every == 0 and trainer.step_done != stop:
                trainer.save(checkpoint_path(cfg.out, trainer.step_done))
    trainer.save(checkpoint_path(cfg.out, trainer.step_done))
    summary = {
        "provenance": PROVENANCE,
        "step": trainer.step_done,
        "steps": cfg.steps,
        "finished": trainer.step_done >= cfg.steps,
        "frames": len(frames),
        "frames_per_source": counts,
        "parameters_backbone": sum(p.numel() for p in trainer.teacher.backbone.parameters()),
        "parameters_head": sum(p.numel() for p in trainer.teacher.head.parameters()),
        "decode_seconds": round(decode_s, 1),
        "train_seconds": round(previous_s + time.perf_counter() - t_train, 1),
        "last": last,
        "device": str(trainer.device),
    }
    (cfg.out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    if summary["finished"]:
        export(trainer, summary)
    return summary


# ==== measurement: a linear probe on a feature cache =================================================
PROBE = "probe"
"""The sub-command that measures a feature cache (``umibridge encoder probe --features DIR ...``)."""
HEAD_POSE = {"egodex": "observation.hand_pose", "hifi_umi": "observation.ee_pose", "marvin": "observation.ee_pose"}
"""Per dataset, the column whose ``left.xyz`` / ``right.xyz`` (columns 0-2, 9-11) the head-camera probe predicts."""
GRIPPER_COLUMN = {"left_wrist": 9, "right_wrist": 19}
"""Column of ``observation.state`` (the gripper width) predicted from each wrist camera's frames."""


@dataclass
class ProbeConfig:
    """Ridge probes from a feature cache's frame features to what the world's frames show."""

    features: Path = Path("outputs/demo/features")
    """feature cache folder (``feature_store.json``), any encoder."""
    datasets: Path = Path("outputs/demo/datasets")
    """the LeRobot datasets the cache was extracted from (targets: hand/end-effector poses, gripper widths,
    task index)."""
    ground_truth: Path | None = Path("outputs/demo/raw/ground_truth")
    """the synthetic world's ground truth (object positions); None skips the object probe."""
    pooled_side: int = 4
    """the patch grid is average-pooled to this side and concatenated with CLS (must divide the cache's grid)."""
    test_fraction: float = 0.34
    """episodes held out per dataset/camera (the probe's score is on them)."""
    seed: int = 0
    """seed of the episode split."""
    out: Path | None = None
    """write the scores as JSON here (None: print only)."""


def _ridge_fit(x: np.ndarray, y: np.ndarray, alphas: tuple[float, ...], xv: np.ndarray, yv: np.ndarray):
    """Closed-form ridge for every alpha (one eigendecomposition); returns the weights of the best alpha on (xv, yv)."""
    xm, xs, ym = x.mean(0), x.std(0) + 1e-6, y.mean(0)
    a = (x - xm) / xs
    evals, evecs = np.linalg.eigh(a.T @ a)
    proj = evecs.T @ (a.T @ (y - ym))
    best = None
    for alpha in alphas:
        w = evecs @ (proj / (evals + alpha)[:, None])
        err = float((((xv - xm) / xs @ w + ym - yv) ** 2).mean())
        if best is None or err < best[0]:
            best = (err, alpha, w)
    return best[1], lambda z: ((z - xm) / xs) @ best[2] + ym


def _r2(pred: np.ndarray, y: np.ndarray, ref: np.ndarray) -> float:
    """Mean R^2 over the target columns that vary in the training rows ``ref``."""
    keep = ref.std(0) > 1e-6
    if not keep.any():
        return float("nan")
    ss_res = ((pred - y) ** 2).sum(0)[keep]
    ss_tot = ((y - y.mean(0)) ** 2).sum(0)[keep]
    return float(np.mean(1 - ss_res / np.maximum(ss_tot, 1e-12)))


def _gt_objects(gt_root: Path, identity: dict[str, Any], rows: np.ndarray, fps: float,
                gt_index: dict[str, Any]) -> np.ndarray | None:
    """Ground-truth object positions (``distractors``, (T, K*3)) at the frame times of ``rows``."""
    rec = gt_index.get(identity.get("episode_id"))
    if rec is None:
        return None
    z = np.load(gt_root / rec["arrays"])
    t0 = identity["source_frame_range"][0] / identity["source_fps"] if "source_frame_range" in identity else 0.0
    times = t0 + rows / fps
    obj = z["distractors"].reshape(len(z["t"]), -1)
    return np.stack([np.interp(times, z["t"], obj[:, j]) for j in range(obj.shape[1])], 1)


def _split_scores(feats: dict[int, np.ndarray], targets: dict[int, dict[str, np.ndarray]], eps: list[int],
                  cfg: ProbeConfig) -> dict[str, float]:
    """Split the episodes (test / validation / fit), choose the ridge alpha on validation, refit on
    fit + validation, score on test: R^2 for regression targets, accuracy for ``task``.
    """
    alphas = tuple(10.0 ** k for k in range(-2, 6))
    order = np.random.default_rng(cfg.seed).permutation(eps)
    n_test = max(1, round(len(eps) * cfg.test_fraction))
    test, train = order[:n_test], order[n_test:]
    n_val = max(1, len(train) // 4)
    val, fit = train[:n_val], train[n_val:]
    if len(fit) == 0:
        return {}

    def xs(es) -> np.ndarray:
        return np.concatenate([feats[e] for e in es])

    out = {}
    for name in sorted(set.intersection(*(set(targets[e]) for e in eps))):
        y = {split: np.concatenate([targets[e][name] for e in es])
             for split, es in (("fit", fit), ("val", val), ("test", test), ("train", train))}
        classes = np.unique(np.concatenate(list(y.values()))) if name == "task" else None
        if classes is not None:
            y = {k: (v[:, None] == classes[None]).astype(np.float64) for k, v in y.items()}
        alpha, _ = _ridge_fit(xs(fit), y["fit"], alphas, xs(val), y["val"])
        _, predict = _ridge_fit(xs(train), y["train"], (alpha,), xs(val), y["val"])
        pred = predict(xs(test))
        if classes is not None:
            out[name] = float((pred.argmax(1) == y["test"].argmax(1)).mean())
        else:
            out[name] = _r2(pred, y["test"], y["train"])
    return out


def probe(cfg: ProbeConfig) -> dict[str, Any]:
    """Fit and score the probes; returns ``{"scores": {"<dataset>/<camera>/<target>": score}, "mean": ...}``.

    Targets: ``hands`` (head camera: left/right hand or end-effector xyz, R^2), ``objects`` (head camera:
    ground-truth object xyz, R^2), ``task`` (head camera: task index, accuracy of a one-hot ridge
    classifier), ``gripper`` (wrist cameras: gripper width, R^2). Episodes are split, never frames, so
    a probe cannot memorise neighbouring frames of the test episodes.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    from umibridge.features.store import FeatureStore
    from umibridge.io import read_jsonl

    store = FeatureStore.open(cfg.features)
    gt_index = {}
    if cfg.ground_truth is not None and (cfg.ground_truth / "index.json").is_file():
        gt_index = {r["episode_id"]: r for r in json.loads((cfg.ground_truth / "index.json").read_text())}
    scores: dict[str, float] = {}
    for ds in store.datasets():
        root = cfg.datasets / ds
        table = pa.concat_tables([pq.read_table(p) for p in sorted((root / "data").rglob("*.parquet"))])
        cols = {n: table[n].to_numpy(zero_copy_only=False) for n in table.schema.names}
        ep_col, fr_col = cols["episode_index"].astype(int), cols["frame_index"].astype(int)
        identity = {r["episode_index"]: r for r in read_jsonl(root / "meta" / "umibridge" / "episodes.jsonl")}
        for cam in store.cameras(ds):
            eps = store.episodes(ds, cam)
            feats, targets = {}, {}
            for e in eps:
                rows = store.frame_indices(ds, cam, e)
                cls = np.asarray(store.get(ds, cam, e, "cls"), dtype=np.float32)
                grid = np.asarray(store.get(ds, cam, e, "pooled"), dtype=np.float32)
                k = grid.shape[1] // cfg.pooled_side
                grid = grid.reshape(len(grid), cfg.pooled_side, k, cfg.pooled_side, k, -1).mean((2, 4))
                feats[e] = np.concatenate([cls, grid.reshape(len(grid), -1)], 1)
                sel = np.flatnonzero(ep_col == e)
                sel = sel[np.searchsorted(fr_col[sel], rows)]
                t = {}
                if cam == "head":
                    pose = np.stack(cols[HEAD_POSE[ds]][sel])
                    t["hands"] = pose[:, [0, 1, 2, 9, 10, 11]]
                    t["task"] = cols["task_index"][sel].astype(int)
                    if gt_index:
                        obj = _gt_objects(cfg.ground_truth, identity.get(e, {}), rows, store.fps(ds, cam) *
                                          store.stride(ds, cam), gt_index)
                        if obj is not None:
                            t["objects"] = obj
                elif cam in GRIPPER_COLUMN and "observation.state" in cols:
                    t["gripper"] = np.stack(cols["observation.state"][sel])[:, [GRIPPER_COLUMN[cam]]]
                targets[e] = t
            for name, score in _split_scores(feats, targets, eps, cfg).items():
                scores[f"{ds}/{cam}/{name}"] = score
    mean = {}
    for name in ("hands", "objects", "task", "gripper"):
        vals = [v for k, v in scores.items() if k.endswith("/" + name) and math.isfinite(v)]
        if vals:
            mean[name] = float(np.mean(vals))
    result = {"features": str(cfg.features), "encoder": store.encoder, "scores": scores, "mean": mean}
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        cfg.out.write_text(json.dumps(result, indent=2, sort_keys=True))
    return result


def main(argv: list[str] | None = None) -> int:
    """``umibridge encoder [--flags]``: pretrain, print the summary as JSON; ``probe ...`` measures a cache."""
    argv = list(argv or [])
    if argv and argv[0] == PROBE:
        pcfg = parse_config(ProbeConfig, argv[1:], prog="umibridge encoder probe")
        print(json.dumps(probe(pcfg), indent=2, sort_keys=True, default=str))
        return 0
    if any(a in ("-h", "--help") for a in argv):
        print("umibridge encoder probe --help: ridge probes of a feature cache (hands, objects, task, gripper)\n")
    cfg = parse_config(DinoPretrainConfig, argv, prog="umibridge encoder")
    summary = run(cfg)
    print(json.dumps(summary, indent=2, sort_keys=True, default=str))
    return 0


if __name__ == "__main__":
    import sys

    raise SystemExit(main(sys.argv[1:]))
