"""``--policy.type=umibridge_smolvla``: SmolVLA's config plus where the teacher and the wrist features are.

Every field is a ``lerobot-train`` flag (``--policy.teacher_path=...``) and is saved in the
checkpoint's ``config.json``; :func:`umibridge.policy.export.export_stock_smolvla` drops them again.
The local paths (:data:`PATH_FIELDS`) are saved relative to the folder that holds ``config.json``
(a value that is not an existing local path, e.g. a hub id, is saved as given), and
:func:`resolve_paths` turns them back into paths when that folder is loaded.
"""

from __future__ import annotations

import copy
import json
import os
from dataclasses import dataclass
from pathlib import Path

import draccus
from huggingface_hub.constants import CONFIG_NAME
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

from umibridge.losses import FEATURE_LOSS_BETA


@PreTrainedConfig.register_subclass("umibridge_smolvla")
@dataclass
class UmibridgeSmolVLAConfig(SmolVLAConfig):
    """SmolVLA + the Stage 2 regularizer (fields as :class:`umibridge.policy.regularizer.RegularizerConfig`)."""

    train_expert_only: bool = False
    """SmolVLA's field; False here (SmolVLA's own default is True), because the paper trains every VLA parameter and a
    frozen VLM leaves the regularizer nothing to change but the query head and the state projection (docs/policy.md)."""
    freeze_vision_encoder: bool = False
    """SmolVLA's field; False here for the same reason (the vision tower is part of θ)."""
    teacher_path: str | None = None
    """Stage 1 checkpoint (None = plain SmolVLA training)."""
    features_path: str | None = None
    """feature cache with the dataset's wrist cameras."""
    dataset_root: str | None = None
    """the LeRobot dataset trained on (maps ``index`` to ``frame_index``)."""
    feature_dataset: str = "marvin"
    """that dataset's name in the feature cache."""
    filter_path: str | None = None
    """``umibridge filter`` output (None = every arm active)."""
    feature_kind: str = "pooled"
    """``pooled`` or ``cls``."""
    delta_s: float = 1.0
    """Δ of the teacher, seconds."""
    reg_head_width: int = 256
    reg_head_layers: int = 2
    reg_head_heads: int = 4
    reg_gamma: float = 0.0
    reg_beta: float = FEATURE_LOSS_BETA
    reg_lambda_align: float = 1.0
    reg_lambda_dyn: float = 1.0
    reg_warmup_steps: int = 3000
    reg_ramp_steps: int = 2000

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.teacher_path is not None and (self.features_path is None or self.dataset_root is None):
            raise ValueError("umibridge_smolvla with a teacher needs features_path and dataset_root")

    def _save_pretrained(self, save_directory: Path) -> None:
        """``config.json`` as LeRobot writes it, with :data:`PATH_FIELDS` relative to ``save_directory``."""
        config = draccus.encode(self, PreTrainedConfig)
        config.pop("trust_remote_code", None)  # as PreTrainedConfig._save_pretrained
        with open(Path(save_directory) / CONFIG_NAME, "w") as f:
            json.dump(relative_paths(config, save_directory), f, indent=4)


PATH_FIELDS = ("teacher_path", "features_path", "dataset_root", "filter_path")
"""The config's local inputs; training-only (inference needs none of them)."""


def relative_paths(config: dict, base: str | Path) -> dict:
    """``config`` (a JSON dict) with each existing local path of :data:`PATH_FIELDS` made relative to ``base``."""
    out = dict(config)
    for key in PATH_FIELDS:
        value = out.get(key)
        if isinstance(value, str) and Path(value).exists():
            out[key] = Path(os.path.relpath(Path(value).resolve(), Path(base).resolve())).as_posix()
    return out


def resolve_paths(config: UmibridgeSmolVLAConfig, base: str | Path) -> UmibridgeSmolVLAConfig:
    """A copy of ``config`` whose relative :data:`PATH_FIELDS` that exist under ``base`` are absolute.

    A value that resolves under neither ``base`` nor the working directory (a moved teacher, a hub id)
    is left as it is: the policy then loads for inference only (see ``UmibridgeSmolVLAPolicy``).
    """
    config = copy.copy(config)  # not dataclasses.replace: that would re-run __post_init__ and drop non-init fields
    for key in PATH_FIELDS:
        value = getattr(config, key)
        if value is not None and not Path(value).is_absolute() and (Path(base) / value).exists():
            setattr(config, key, str((Path(base) / value).resolve()))
    return config
