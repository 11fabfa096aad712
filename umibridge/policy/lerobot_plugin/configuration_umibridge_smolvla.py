"""``--policy.type=umibridge_smolvla``: SmolVLA's config plus where the teacher and the wrist features are.

Every field is a ``lerobot-train`` flag (``--policy.teacher_path=...``) and is saved in the
checkpoint's ``config.json``; :func:`export_stock_smolvla` drops them again.
"""

from __future__ import annotations

from dataclasses import dataclass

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
