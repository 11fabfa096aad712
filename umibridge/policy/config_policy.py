"""Typed config of ``umibridge train-policy`` (draccus; presets in ``pipelines/policy_*.yaml``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from umibridge.config import ConfigError
from umibridge.policy.data import MixtureConfig
from umibridge.policy.regularizer import RegularizerConfig

RESUMABLE = frozenset({"out", "steps", "stop_at", "resume", "overwrite", "save_every", "device", "num_workers",
                       "video_backend", "frame_store", "progress", "wandb"})
"""Fields a ``--resume`` may change (see ``PolicyTrainConfig.resume``); any other change is refused."""


POLICY_TYPES = ("smolvla", "pi05")


@dataclass
class PolicySpec:
    """The VLA to post-train (``--policy.*``) and which of its parameters θ train.

    The paper optimises "all VLA parameters θ and auxiliary query-head parameters ψ ... jointly":
    the defaults train the VLM (text layers, embeddings, connector) and its vision tower beside the
    action expert. SmolVLA's own defaults freeze the VLM (``train_expert_only=True``) and the vision
    tower, which left the regularizer only the query head and the state projection to move: λ = 1
    against λ = 0 changed the predicted actions by 0.1 % of their spread (docs/policy.md). Naive
    Co-training and every other arm train exactly the same parameters, so arms differ by their
    losses alone.
    """

    type: str = "smolvla"
    """``smolvla`` or ``pi05``."""
    pretrained_path: str | None = None
    """the pretrained policy to post-train: a LeRobot policy folder or a hub id (``lerobot/smolvla_base``,
    ``lerobot/pi05_base``; downloaded through the Hugging Face cache, never with ``HF_HUB_OFFLINE=1``, when it is not
    cached). None = a fresh tiny offline policy of ``type`` with random weights, for tests and the demo only: a
    SmolVLA whose VLM folder is written under ``out/tiny_vlm``, or a stock pi0.5 at the sizes of the PaliGemma +
    action-expert folder and tokenizer written under ``out/tiny_pi05`` (:mod:`umibridge.policy.tiny_pi05`)."""
    train_vlm: bool = True
    """train the VLM (LeRobot's ``train_expert_only = not train_vlm``)."""
    train_vision_encoder: bool | None = None
    """train the vision tower too (LeRobot's ``freeze_vision_encoder = not train_vision_encoder``); None = as
    ``train_vlm``. It cannot train without the VLM: LeRobot's ``train_expert_only`` freezes the whole VLM, vision
    tower included."""

    def __post_init__(self) -> None:
        if self.type not in POLICY_TYPES:
            raise ConfigError(f"policy.type must be one of {list(POLICY_TYPES)}, got {self.type!r}")
        if self.pretrained_path is not None:
            self.pretrained_path = str(self.pretrained_path)
        if self.train_vision_encoder is None:
            self.train_vision_encoder = self.train_vlm
        if self.train_vision_encoder and not self.train_vlm:
            raise ConfigError("policy.train_vision_encoder=true needs policy.train_vlm=true: LeRobot freezes the "
                              "whole VLM, vision tower included, when train_expert_only is set")


@dataclass
class PolicyTrainConfig:
    """``umibridge train-policy``."""

    out: Path = Path("outputs/policy")
    """run folder (checkpoints, metrics, plots, the exported ``policy``)."""
    policy: PolicySpec = field(default_factory=PolicySpec)
    """the VLA to post-train (pretrained folder or hub id) and its trained parts (:class:`PolicySpec`)."""
    teacher: Path | None = None
    """Stage 1 checkpoint folder (required unless ``regularizer.enabled=false``)."""
    data: MixtureConfig = field(default_factory=MixtureConfig)
    """the UMI + robot mixture."""
    regularizer: RegularizerConfig = field(default_factory=RegularizerConfig)
    """query head, loss weights and λ schedule."""
    steps: int = 300
    """optimizer updates."""
    batch_size: int = 8
    """samples per update per rank."""
    lr: float | None = None
    """learning rate (None = the policy preset's)."""
    seed: int = 0
    """torch seed (flow-matching noise, head init) and sampler seed."""
    num_workers: int | None = None
    """DataLoader worker processes per rank. None = 0 on CPU, where the workers would share the cores with the update
    (on 2 cores, 2 workers took the demo's post-training from 8.8 to 7.7 updates/s), and on CUDA ``min(4, CPU cores
    per local rank - 1)``: LeRobot's item (three camera frames, the action chunk) costs 8-15 ms of CPU per sample on
    one core, which the main process would otherwise spend while the GPU waits (``lerobot-train`` defaults to 4)."""
    save_every: int = 100
    """checkpoint period in updates (the last update is always saved)."""
    device: str = "auto"
    """``auto`` (CUDA if available), ``cpu`` or ``cuda``."""
    video_backend: str | None = None
    """LeRobot video decoder, "pyav" or "torchcodec"; None = torchcodec where it loads FFmpeg's libraries, else pyav
    (:func:`umibridge.lerobot_compat.default_video_backend`). Both decode the demo's AV1 frames bit for bit alike;
    torchcodec keeps each file's decoder open, where LeRobot's pyav path reopens the file per frame (3 ms per open,
    measured), and took the demo's post-training from 4.5 to 8.8-9.1 updates/s on 2 CPU cores."""
    frame_store: Path | None = None
    """read the cameras from this frame store (:mod:`umibridge.policy.frame_store`) instead of decoding the videos:
    each training episode is decoded once, at the policy's own image size (built there on first use; 48 KiB per
    frame and camera at 64 px). The batches are the same to the last bit; for small policies on CPU, where decoding
    is most of an update. Not with ``data.image_transforms``. None: decode every sample's frames."""
    resume: bool = False
    """continue from the newest checkpoint under ``out/checkpoints`` that loads (a damaged one, e.g. truncated by a
    kill, or a missing ``last.json`` is skipped with a warning; none that loads is an error, never a fresh start).
    The run must keep the checkpoint's settings: a changed field is refused, except :data:`RESUMABLE` ones, which say
    how long and where to run (``steps`` extends the run, the LR schedule then spans the new ``steps``; ``stop_at``,
    ``save_every``, the device, loader workers, video decoder (both decode bit for bit alike), frame store (the same
    batches), progress bar and ``wandb``).
    Those changes are recorded in ``summary.json`` (``resumed.changed``; ``config`` holds the settings now in force)."""
    overwrite: bool = False
    """start a new run in an ``out`` that holds one (metrics, checkpoints, summary or an exported policy), deleting that
    run's files first; without it (or ``resume``) such an ``out`` is refused."""
    stop_at: int | None = None
    """end this invocation after this many updates (checkpointed; continue with ``resume``), for time-sliced jobs. None
    = run to ``steps``."""
    progress: bool = True
    """show a tqdm progress bar."""
    wandb: bool = False
    """also log every update's record (each loss term, the λs, lr, grad norm) to Weights & Biases, project
    ``umibridge-policy``; needs the ``wandb`` extra (``pip install 'umibridge[wandb]'``). The API key comes from the
    environment (``WANDB_API_KEY`` or ``wandb login``), never from the config."""

    def __post_init__(self) -> None:
        for name in ("out", "teacher", "frame_store"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                setattr(self, name, Path(value))
        if self.regularizer.enabled and self.teacher is None:
            raise ConfigError("the regularizer needs a Stage 1 teacher checkpoint (--teacher=DIR), "
                              "or --regularizer.enabled=false for Naive Co-training")
        if self.regularizer.enabled and self.data.features is None:
            raise ConfigError("the regularizer needs cached wrist features (--data.features=DIR, or a hub repo id "
                              "ORG/NAME)")
        if (self.steps <= 0 or self.batch_size <= 0 or self.save_every <= 0
                or (self.num_workers is not None and self.num_workers < 0)):
            raise ConfigError("steps, batch_size and save_every must be > 0, num_workers >= 0")
        if self.lr is not None and self.lr <= 0:
            raise ConfigError(f"lr must be > 0, got {self.lr}")
        if self.resume and self.overwrite:
            raise ConfigError("resume and overwrite are exclusive: --resume continues the run in --out, "
                              "--overwrite replaces it")
        if self.stop_at is not None and not 0 < self.stop_at <= self.steps:
            raise ConfigError(f"stop_at must be in (0, steps={self.steps}], got {self.stop_at}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if self.video_backend not in (None, "pyav", "torchcodec"):
            raise ConfigError(f"video_backend must be pyav or torchcodec (or unset), got {self.video_backend!r}")
        if self.frame_store is not None and self.data.image_transforms.enable:
            raise ConfigError("frame_store and data.image_transforms are exclusive: the augmentation acts on the "
                              "dataset's frames before the policy's resize, which the stored frames have had")

    def check_loggers(self) -> None:
        """Refuse ``--wandb true`` where the ``wandb`` package is not installed, naming the extra that installs it.

        Not part of ``__post_init__`` (as ``LamTrainConfig.check_loggers``): a run's recorded settings must still
        rebuild where wandb is not installed. The trainer calls it before it reads or writes anything.

        Raises:
            ConfigError: ``--wandb`` is on and ``wandb`` is not importable.
        """
        import importlib.util

        if self.wandb and importlib.util.find_spec("wandb") is None:
            raise ConfigError("--wandb true needs the wandb package, which is not installed: "
                              "pip install 'umibridge[wandb]' (or leave --wandb off)")
