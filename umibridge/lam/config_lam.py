"""Typed config of ``umibridge train-lam`` (draccus), with the ``cpu-small`` and ``paper`` size presets."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from umibridge.config import ConfigError, unknown_choice

VARIANTS = {
    # variant: (L_dyn, L_U, L_HW, L_EH) switched on
    "full": (True, True, True, True),
    "dynamics_only": (True, False, False, False),
    "no_action": (True, False, True, True),
    "no_hw": (True, True, False, True),
    "no_eh": (True, True, True, False),
}
ROTATION_LOSSES = ("scaled", "geodesic")  # L_U's rotation term (umibridge.lam.losses.LossWeights.rotation_loss)
PRESETS: dict[str, dict] = {
    # Trains in about 15 minutes on one CPU thread on the demo world (7-8 updates/s); the held-out wrist pose
    # error falls with the updates: 300 -> 0.764, 1,500 -> 0.667, 3,000 -> 0.609, 6,000 -> 0.580 against 0.815
    # for the mean action (seed 0; seeds 1 and 2 score 18 % and 24 % below it on their own splits); 3,000
    # updates of batch 64, the same wall time, gave 0.605; the rotation is learned only after ~600; lr 3e-3
    # measured better than 1e-3 (docs/lam.md, "Updates").
    "cpu-small": {"token_grid": 4, "width": 64, "latent_dim": 64, "idm_layers": 2, "fdm_layers": 2, "heads": 4,
                  "steps": 6_000, "batch_size": 32, "lr": 3e-3, "warmup_steps": 20, "align_start": 40},
    # The paper's scale: 512-d latents over the full 16x16 ViT-B/14 patch grid, 450k updates.
    "paper": {"token_grid": 16, "width": 512, "latent_dim": 512, "idm_layers": 6, "fdm_layers": 6, "heads": 8,
              "steps": 450_000, "batch_size": 256, "lr": 1e-4, "warmup_steps": 2_000, "align_start": 45_000},
}
PRESET_FIELDS = sorted({k for p in PRESETS.values() for k in p})
RESUMABLE = frozenset({"out", "features", "steps", "stop_at", "resume", "overwrite", "log_every", "checkpoint_every",
                       "device", "threads", "wandb", "tensorboard", "progress"})
"""Fields a ``--resume`` may change (see ``LamTrainConfig.resume``); any other change is refused."""


@dataclass
class LamTrainConfig:
    """Stage 1 training (``umibridge train-lam --help``).

    Attributes:
        features: feature cache folder or hub repo id (``org/name``).
        datasets: folder of the converted LeRobot datasets (UMI poses for the action chunks).
        pairs: ``umibridge pair`` output (D_EH^P); None trains without paired batches.
        filter: ``umibridge filter`` output (per-arm activity masks).
        out: run folder (checkpoints, metrics.jsonl, plots).
        preset: size preset, ``cpu-small`` or ``paper``; any field below left unset takes its value.
        variant: ``full``, ``dynamics_only``, ``no_action``, ``no_hw`` or ``no_eh``.
        umi_dataset / ego_dataset: dataset names in the store.
        delta_s: the LAM interval Δ, seconds.
        horizon: H, action chunk steps spanning Δ.
        weights: UMI : ego : paired batch weights once alignment starts (integers).
        align_start: first update that draws paired batches (before it: UMI : ego renormalised).
        steps / batch_size / lr / warmup_steps: optimisation (batch per rank).
        weight_decay / grad_clip: AdamW decay, global gradient-norm clip.
        token_grid / width / latent_dim / idm_layers / fdm_layers / heads: model sizes.
        lambda_p / lambda_r / lambda_g / lambda_hw / lambda_eh: loss weights.
        rotation_loss: L_U's rotation term, ``scaled`` (Huber of the geodesic angle in units of the
            training chunks' RMS angle) or ``geodesic`` (the angle in radians); see ``LossWeights``.
        seed: data order and initialisation.
        val_fraction: UMI episodes held out of training (the held-out action errors at the end of the run,
            and ``eval-lam``'s split).
        log_every / checkpoint_every: metrics JSONL and checkpoint period, updates.
        resume: continue from the newest checkpoint under ``out/checkpoints`` that loads (a damaged one,
            e.g. truncated by a kill, is skipped with a warning; none that loads is an error, never a fresh
            start). The run must keep the checkpoint's settings: a changed field is refused, except
            :data:`RESUMABLE` ones, which only say where the inputs are (``features``: the checkpoint's
            feature-store fingerprint is still checked) or how long and how visibly to run (``steps``
            extends the run, its cosine schedule then spans the new ``steps``; ``stop_at``, the logging
            and checkpoint periods, device, threads, loggers). Those changes are recorded in
            ``summary.json`` (``resumed.changed``) and ``config.json`` holds the settings now in force.
        overwrite: start a new run in an ``out`` that holds one (metrics, checkpoints or summary), deleting
            that run's files first; without it (or ``resume``) such an ``out`` is refused.
        stop_at: end this run (with a checkpoint) after this update, e.g. to fit a job's time limit;
            the schedule still spans ``steps`` and ``--resume`` continues.
        device: ``auto`` (CUDA when present), ``cpu`` or ``cuda``.
        threads: CPU threads (0 = torch default).
        wandb / tensorboard: optional loggers, off by default.
        progress: show the tqdm bar.
    """

    features: str = "outputs/demo/features"
    datasets: Path = Path("outputs/demo/datasets")
    pairs: Path | None = Path("outputs/demo/pairs")
    filter: Path = Path("outputs/demo/filter")
    out: Path = Path("outputs/demo/lam")
    preset: str = "cpu-small"
    variant: str = "full"
    umi_dataset: str = "hifi_umi"
    ego_dataset: str = "egodex"
    delta_s: float = 1.0
    horizon: int = 10
    weights: list[int] = field(default_factory=lambda: [6, 3, 1])
    align_start: int | None = None
    steps: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    warmup_steps: int | None = None
    weight_decay: float = 0.05
    grad_clip: float = 1.0
    token_grid: int | None = None
    width: int | None = None
    latent_dim: int | None = None
    idm_layers: int | None = None
    fdm_layers: int | None = None
    heads: int | None = None
    lambda_p: float = 1.0
    lambda_r: float = 1.0
    lambda_g: float = 1.0
    lambda_hw: float = 1.0
    lambda_eh: float = 1.0
    rotation_loss: str = "scaled"
    seed: int = 0
    val_fraction: float = 0.2
    log_every: int = 10
    checkpoint_every: int = 200
    resume: bool = False
    overwrite: bool = False
    stop_at: int | None = None
    device: str = "auto"
    threads: int = 0
    wandb: bool = False
    tensorboard: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("datasets", "pairs", "filter", "out"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                setattr(self, name, Path(value))
        self.features = str(self.features)
        if self.preset not in PRESETS:
            raise unknown_choice("preset", self.preset, PRESETS)
        if self.variant not in VARIANTS:
            raise unknown_choice("variant", self.variant, VARIANTS)
        if self.rotation_loss not in ROTATION_LOSSES:
            raise unknown_choice("rotation_loss", self.rotation_loss, ROTATION_LOSSES)
        for k, v in PRESETS[self.preset].items():
            if getattr(self, k) is None:
                setattr(self, k, v)
        if len(self.weights) != 3 or any(int(w) != w or w < 0 for w in self.weights) or sum(self.weights[:2]) == 0:
            raise ConfigError(f"weights must be 3 non-negative integers (UMI, ego, paired), got {self.weights}")
        self.weights = [int(w) for w in self.weights]
        if self.delta_s <= 0 or self.horizon < 1:
            raise ConfigError(f"delta_s must be > 0 and horizon >= 1, got {self.delta_s}, {self.horizon}")
        if self.steps < 1 or self.batch_size < 1 or self.lr <= 0 or self.warmup_steps < 0:
            raise ConfigError("steps, batch_size and lr must be positive and warmup_steps >= 0")
        if not 0 <= self.val_fraction < 1:
            raise ConfigError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.resume and self.overwrite:
            raise ConfigError("resume and overwrite are exclusive: --resume continues the run in --out, "
                              "--overwrite replaces it")
        if self.log_every < 1 or self.checkpoint_every < 1:
            raise ConfigError("log_every and checkpoint_every must be >= 1")
        if self.device not in ("auto", "cpu", "cuda"):
            raise unknown_choice("device", self.device, ("auto", "cpu", "cuda"))
