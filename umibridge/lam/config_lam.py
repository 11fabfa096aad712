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
FEATURE_L1S = ("mean", "sum")  # ℓ_f's L1 over a token's D features (umibridge.lam.losses.LossWeights.feature_l1)
PRESETS: dict[str, dict] = {
    # Trains in about 15 minutes on one CPU thread on the demo world (7-8 updates/s); the held-out wrist pose
    # error falls with the updates: 300 -> 0.764, 1,500 -> 0.667, 3,000 -> 0.609, 6,000 -> 0.580 against 0.815
    # for the mean action (seed 0; seeds 1 and 2 score 18 % and 24 % below it on their own splits); 3,000
    # updates of batch 64, the same wall time, gave 0.605; the rotation is learned only after ~600; lr 3e-3
    # measured better than 1e-3 (docs/lam.md, "Updates"; those runs had latent_dim 64).
    # `umibridge study stage1-ablation` trains this preset too: latent_dim must exceed D_U's output per latent,
    # H x 10 = 100 (horizon 10), or the linear D_U can be injective and L_U pins every latent dimension
    # (docs/lam.md, "Latent size"). The loss forms are the measured ones, not the paper's literal
    # ones (docs/lam.md, "Loss forms").
    "cpu-small": {"token_grid": 4, "width": 64, "latent_dim": 128, "idm_layers": 2, "fdm_layers": 2, "heads": 4,
                  "steps": 6_000, "batch_size": 32, "lr": 3e-3, "warmup_steps": 20, "align_start": 40,
                  "feature_l1": "mean", "rotation_loss": "scaled"},
    # The paper's scale: 512-d latents over the full 16x16 ViT-B/14 patch grid, 450k updates, and its losses as
    # written: ℓ_f's ||.||_1 summed over each token's features, L_U's rotation the geodesic angle in radians.
    "paper": {"token_grid": 16, "width": 512, "latent_dim": 512, "idm_layers": 6, "fdm_layers": 6, "heads": 8,
              "steps": 450_000, "batch_size": 256, "lr": 1e-4, "warmup_steps": 2_000, "align_start": 45_000,
              "feature_l1": "sum", "rotation_loss": "geodesic"},
}
PRESET_FIELDS = sorted({k for p in PRESETS.values() for k in p})
RESUMABLE = frozenset({"out", "features", "steps", "stop_at", "resume", "overwrite", "log_every", "checkpoint_every",
                       "device", "threads", "wandb", "tensorboard", "progress"})
"""Fields a ``--resume`` may change (see ``LamTrainConfig.resume``); any other change is refused."""
OPTIONAL_LOGGERS = {"wandb": "wandb", "tensorboard": "tensorboard"}
"""Logger flag -> the module it imports, which the ``umibridge[<flag>]`` extra installs (neither is a dependency)."""


@dataclass
class LamTrainConfig:
    """Stage 1 training (``umibridge train-lam --help``)."""

    features: str = "outputs/demo/features"
    """feature cache folder or hub repo id (``org/name``)."""
    datasets: Path = Path("outputs/demo/datasets")
    """folder of the converted LeRobot datasets (UMI poses for the action chunks)."""
    pairs: Path | None = Path("outputs/demo/pairs")
    """``umibridge pair`` output (D_EH^P); None trains without paired batches."""
    filter: Path = Path("outputs/demo/filter")
    """``umibridge filter`` output (per-arm activity masks)."""
    out: Path = Path("outputs/demo/lam")
    """run folder (checkpoints, metrics.jsonl, plots)."""
    preset: str = "cpu-small"
    """size preset, ``cpu-small`` or ``paper``; any field below left unset takes its value."""
    variant: str = "full"
    """``full``, ``dynamics_only``, ``no_action``, ``no_hw`` or ``no_eh``."""
    umi_dataset: str = "hifi_umi"
    """the UMI dataset's name in the feature store (action chunks, L_U)."""
    ego_dataset: str = "egodex"
    """the EgoDex dataset's name in the feature store."""
    delta_s: float = 1.0
    """the LAM interval Δ, seconds."""
    horizon: int = 10
    """H, action chunk steps spanning Δ."""
    weights: list[int] = field(default_factory=lambda: [6, 3, 1])
    """UMI : ego : paired batch weights once alignment starts (integers)."""
    align_start: int | None = None
    """first update that draws paired batches (before it: UMI : ego renormalised)."""
    steps: int | None = None
    """optimizer updates (None: the preset's)."""
    batch_size: int | None = None
    """samples per update, per rank (None: the preset's)."""
    lr: float | None = None
    """peak AdamW learning rate of the cosine schedule (None: the preset's)."""
    warmup_steps: int | None = None
    """linear learning-rate warmup, updates (None: the preset's)."""
    weight_decay: float = 0.05
    """AdamW weight decay."""
    grad_clip: float = 1.0
    """global gradient-norm clip."""
    token_grid: int | None = None
    """side g of the token grid the model reads, average-pooled from the cached grid (None: the preset's)."""
    width: int | None = None
    """transformer width (None: the preset's)."""
    latent_dim: int | None = None
    """d of each per-arm latent z (None: the preset's)."""
    idm_layers: int | None = None
    """transformer depth of the inverse dynamics model Q_φ (None: the preset's)."""
    fdm_layers: int | None = None
    """transformer depth of the forward dynamics model F_ω (None: the preset's)."""
    heads: int | None = None
    """attention heads (None: the preset's)."""
    lambda_p: float = 1.0
    """λ_p, weight of L_U's position term."""
    lambda_r: float = 1.0
    """λ_r, weight of L_U's rotation term."""
    lambda_g: float = 1.0
    """λ_g, weight of L_U's gripper term."""
    lambda_hw: float = 1.0
    """λ_HW, weight of L_HW (the head-wrist bridge on synchronized UMI views)."""
    lambda_eh: float = 1.0
    """λ_EH, weight of L_EH (the ego-UMI-head bridge on the pairs of D_EH^P)."""
    rotation_loss: str | None = None
    """L_U's rotation term, ``scaled`` (Huber of the geodesic angle in units of the training chunks' RMS angle) or
    ``geodesic`` (the angle d_SO(3) in radians, the paper's); see ``LossWeights`` (None: the preset's)."""
    feature_l1: str | None = None
    """ℓ_f's L1 term per token: ``mean`` (the mean absolute error over the D features) or ``sum`` (||.||_1, summed
    over them, the paper's); the cosine term and the average over tokens are the same in both (None: the
    preset's)."""
    seed: int = 0
    """data order and initialisation."""
    val_fraction: float = 0.2
    """UMI episodes held out of training (the held-out action errors at the end of the run, and ``eval-lam``'s
    split)."""
    log_every: int = 10
    """metrics JSONL period, updates."""
    checkpoint_every: int = 200
    """checkpoint period, updates."""
    resume: bool = False
    """continue from the newest checkpoint under ``out/checkpoints`` that loads (a damaged one, e.g. truncated by a
    kill, is skipped with a warning; none that loads is an error, never a fresh start). The run must keep the
    checkpoint's settings: a changed field is refused, except :data:`RESUMABLE` ones, which only say where the inputs
    are (``features``: the checkpoint's feature-store fingerprint is still checked) or how long and how visibly to
    run (``steps`` extends the run, its cosine schedule then spans the new ``steps``; ``stop_at``, the logging and
    checkpoint periods, device, threads, loggers). Those changes are recorded in ``summary.json``
    (``resumed.changed``) and ``config.json`` holds the settings now in force."""
    overwrite: bool = False
    """start a new run in an ``out`` that holds one (metrics, checkpoints or summary), deleting that run's files first;
    without it (or ``resume``) such an ``out`` is refused."""
    stop_at: int | None = None
    """end this run (with a checkpoint) after this update, e.g. to fit a job's time limit; the schedule still spans
    ``steps`` and ``--resume`` continues."""
    device: str = "auto"
    """``auto`` (CUDA when present), ``cpu`` or ``cuda``."""
    threads: int = 0
    """CPU threads (0 = torch default)."""
    wandb: bool = False
    """also log the metrics to Weights & Biases; needs the ``wandb`` extra (``pip install 'umibridge[wandb]'``)."""
    tensorboard: bool = False
    """also log the metrics to TensorBoard under ``out/tensorboard``; needs the ``tensorboard`` extra
    (``pip install 'umibridge[tensorboard]'``)."""
    progress: bool = True
    """show the tqdm bar."""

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
        for k, v in PRESETS[self.preset].items():
            if getattr(self, k) is None:
                setattr(self, k, v)
        if self.rotation_loss not in ROTATION_LOSSES:
            raise unknown_choice("rotation_loss", self.rotation_loss, ROTATION_LOSSES)
        if self.feature_l1 not in FEATURE_L1S:
            raise unknown_choice("feature_l1", self.feature_l1, FEATURE_L1S)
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

    def check_loggers(self) -> None:
        """Refuse an optional logger whose package is not installed, naming the extra that installs it.

        Not part of ``__post_init__``: ``eval-lam`` rebuilds this config from a run's ``config.json``, and a
        run logged to TensorBoard elsewhere must still evaluate where TensorBoard is not installed. The trainer
        calls it before it reads or writes anything.

        Raises:
            ConfigError: ``--wandb`` / ``--tensorboard`` is on and its module is not importable.
        """
        import importlib.util

        for flag, module in OPTIONAL_LOGGERS.items():
            if getattr(self, flag) and importlib.util.find_spec(module) is None:
                raise ConfigError(f"--{flag} true needs the {module} package, which is not installed: "
                                  f"pip install 'umibridge[{flag}]' (or leave --{flag} off)")
