"""Typed config of ``umibridge features`` (draccus; ``umibridge features --help`` lists every field)."""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from umibridge.config import ConfigError, require_dir
from umibridge.executors import ExecutorConfig
from umibridge.features.cache import STORAGE_DTYPES
from umibridge.features.encoder import DEFAULT_MODEL, PRECISIONS, EncoderError, Preprocessing
from umibridge.io import dataset_folders
from umibridge.schema import CAMERA_ROLES

_POOL_SYNTAX = re.compile(r"(\d+)x\1")


@dataclass
class FeatureExecutorConfig(ExecutorConfig):
    """:class:`~umibridge.executors.ExecutorConfig` with this stage's defaults for a Slurm or Ray task.

    8 CPUs (the decode threads need them), 1 GPU, 4 hours. A subclass rather than a
    ``default_factory``: draccus builds a nested config from its class defaults as soon as one of
    its fields is given on the command line, so ``--executor.workers 4`` would have reset the rest.
    """

    time: str = "04:00:00"
    """Slurm time limit per task."""
    cpus_per_task: int = 8
    """CPUs per Slurm or Ray task (8: the decode threads need them)."""
    gpus_per_task: int | None = 1
    """GPUs per Slurm or Ray task (None: none asked for)."""


@dataclass
class FeatureConfig:
    """Feature extraction settings."""

    out: Path = Path("outputs/features")
    """cache folder (gets ``feature_store.json``, README.md and one folder per dataset/camera)."""
    datasets: Path | None = None
    """folder of LeRobot datasets (every sub-folder with ``meta/info.json``)."""
    dataset: Path | None = None
    """one LeRobot dataset folder (instead of, or besides, ``datasets``)."""
    cameras: list[str] | None = None
    """camera roles to encode (default: every ``observation.images.*`` of each dataset)."""
    model: str = DEFAULT_MODEL
    """``facebook/dinov2-*`` hub id, a local folder, or a random-weight preset (``tiny``, ``random-vit-s14``,
    ``random-vit-b14``; recorded as ``umibridge/<preset>-random-dinov2@seed<k>``)."""
    seed: int = 0
    """seed of a random-weight preset."""
    offline: bool = False
    """never touch the network (also implied by ``HF_HUB_OFFLINE=1``)."""
    image_size: int = 224
    """model input side (224 -> 16x16 patches at patch 14)."""
    resize: str = "squash"
    """``squash`` (resize the whole frame) or ``processor`` (shortest edge 256 + centre crop)."""
    pool: str = "full"
    """``full`` (every patch), ``NxN`` average-pooled grid (``8x8``, ``4x4``) or ``cls`` only."""
    dtype: str = "fp16"
    """cache dtype: ``fp16``, ``bf16`` or ``fp32``."""
    keep_fps: float | None = None
    """frames per second kept (must divide the dataset fps); None keeps every frame."""
    precision: str = "auto"
    """compute precision ``fp32``/``bf16``/``fp16``; ``auto`` = bf16 on CUDA, fp32 on CPU."""
    device: str = "auto"
    """``auto`` (CUDA when available), ``cpu`` or ``cuda[:k]``."""
    episodes_per_shard: int = 64
    """episodes per shard (one shard = one datatrove task)."""
    batch_size: int = 64
    """frames per model call."""
    decode_workers: int = 2
    """PyAV decoding threads per task."""
    queue_batches: int = 4
    """bound of the decode and write queues, in batches."""
    executor: FeatureExecutorConfig = field(default_factory=FeatureExecutorConfig)
    """where the shards run (``--executor.kind local|slurm|ray``, ``--executor.workers`` parallel tasks,
    ``--executor.partition`` ...); see :class:`FeatureExecutorConfig`."""
    progress: bool = True
    """tqdm progress bars."""
    hf_cache_dir: str | None = None
    """Hugging Face cache folder for the model weights (default: the HF default)."""

    def __post_init__(self) -> None:
        if self.datasets is None and self.dataset is None:
            raise ConfigError("give --datasets DIR (a folder of LeRobot datasets) or --dataset PATH")
        if self.datasets is not None:
            self.datasets = Path(self.datasets)
            require_dir("--datasets", self.datasets, "a folder of LeRobot datasets")
            if not dataset_folders(self.datasets):
                raise ConfigError(f"--datasets {self.datasets} holds no LeRobot dataset: expected sub-folders "
                                  f"with meta/info.json (the output folder of `umibridge convert`)")
        if self.dataset is not None:
            self.dataset = Path(self.dataset)
            if not (self.dataset / "meta" / "info.json").is_file():
                state = "has no meta/info.json" if self.dataset.is_dir() else "does not exist"
                raise ConfigError(f"--dataset {self.dataset} {state}: expected a LeRobot dataset folder "
                                  f"(with meta/info.json)")
        for cam in self.cameras or ():
            if cam not in CAMERA_ROLES:
                raise ConfigError(f"unknown camera {cam!r}; choose from {CAMERA_ROLES}")
        if self.dtype not in STORAGE_DTYPES:
            raise ConfigError(f"dtype must be one of {sorted(STORAGE_DTYPES)}, got {self.dtype!r}")
        if self.precision != "auto" and self.precision not in PRECISIONS:
            raise ConfigError(f"precision must be 'auto' or one of {sorted(PRECISIONS)}, got {self.precision!r}")
        if self.executor.kind == "slurm" and not self.executor.partition:
            raise ConfigError("--executor.kind slurm needs --executor.partition")
        if self.keep_fps is not None and not (math.isfinite(self.keep_fps) and self.keep_fps > 0):
            raise ConfigError(f"keep_fps must be a positive number of frames per second, got {self.keep_fps}")
        for name in ("episodes_per_shard", "batch_size", "decode_workers", "queue_batches"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.pool not in ("full", "cls") and not _POOL_SYNTAX.fullmatch(self.pool):
            raise ConfigError(f"pool must be 'full', 'cls' or 'NxN' (e.g. '8x8'), got {self.pool!r}")
        try:
            self.preprocessing()
        except EncoderError as e:
            raise ConfigError(str(e)) from None

    def preprocessing(self) -> Preprocessing:
        """The declared preprocessing (part of every shard key)."""
        return Preprocessing(image_size=self.image_size, resize=self.resize)

    def resolved_device(self) -> str:
        """``auto`` -> ``cuda`` if available (or if Slurm/Ray tasks get GPUs) else ``cpu``."""
        if self.device != "auto":
            return self.device
        if self.executor.kind != "local" and (self.executor.gpus_per_task or 0) > 0:
            return "cuda"
        return "cuda" if torch.cuda.is_available() else "cpu"

    def resolved_precision(self) -> str:
        """``auto`` -> bf16 on CUDA, fp32 on CPU (bf16 matmuls are slow on most CPUs)."""
        if self.precision != "auto":
            return self.precision
        return "bf16" if self.resolved_device().startswith("cuda") else "fp32"

    def output_hash_fields(self) -> dict:
        """The settings that change the features' values or layout (the config part of a shard key).

        Batch size, workers, queues and executors only change speed, never bytes, so they are left out.
        """
        return {
            "preprocessing": asdict(self.preprocessing()),
            "pool": self.pool,
            "precision": self.resolved_precision(),
        }
