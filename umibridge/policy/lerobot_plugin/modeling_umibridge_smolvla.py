"""The plugin policy: ``forward`` = SmolVLA's flow-matching loss + λ_A L_align + λ_D L_policy-dyn.

The update counter that drives the λ schedule is a persistent buffer, so it is saved in
``lerobot-train`` checkpoints and restored on ``--resume``; it counts training forwards, which is one
per update at LeRobot 0.7's default ``--accelerator.gradient_accumulation.steps=1``. With N > 1 the λ
schedule advances N forwards per update: scale ``reg_warmup_steps`` / ``reg_ramp_steps`` by N. Inference
(``select_action``) is SmolVLA's own.
"""

from __future__ import annotations

import dataclasses
import functools
import shutil
from pathlib import Path

import torch
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
from safetensors.torch import load_file, save_file

from umibridge.io import PartialPath, atomic_write_json, read_json
from umibridge.policy.adapters import smolvla_adapter, train_smolvla_vlm_tail
from umibridge.policy.data import WristFeatureLookup
from umibridge.policy.lerobot_plugin.configuration_umibridge_smolvla import UmibridgeSmolVLAConfig
from umibridge.policy.regularizer import LatentRegularizer, RegularizerConfig, stage2_loss
from umibridge.policy.teacher import load_teacher

TRAINING_ONLY_PREFIXES = ("regularizer.", "reg_step")


class UmibridgeSmolVLAPolicy(SmolVLAPolicy):
    """SmolVLA trained with the Stage 2 regularizer under stock ``lerobot-train``."""

    config_class = UmibridgeSmolVLAConfig
    name = "umibridge_smolvla"

    def __init__(self, config: UmibridgeSmolVLAConfig, **kwargs) -> None:
        super().__init__(config, **kwargs)
        self.register_buffer("reg_step", torch.zeros((), dtype=torch.long))
        self.regularizer = None
        self.__dict__["_adapter"] = smolvla_adapter(self, functools.partial(SmolVLAPolicy.forward, self))
        self.__dict__["_lookup"] = None
        if config.teacher_path is not None:
            teacher = load_teacher(config.teacher_path)
            reg = RegularizerConfig(head_width=config.reg_head_width, head_layers=config.reg_head_layers,
                                    head_heads=config.reg_head_heads, gamma=config.reg_gamma, beta=config.reg_beta,
                                    lambda_align=config.reg_lambda_align, lambda_dyn=config.reg_lambda_dyn,
                                    warmup_steps=config.reg_warmup_steps, ramp_steps=config.reg_ramp_steps)
            self.regularizer = LatentRegularizer(self._adapter.hidden_size, teacher, reg)
            train_smolvla_vlm_tail(self)  # the regularizer reaches the VLM's last layer and norm
            self.__dict__["_lookup"] = WristFeatureLookup(config.features_path, config.dataset_root,
                                                          config.feature_dataset, config.filter_path,
                                                          config.delta_s, config.feature_kind)

    def forward(self, batch, noise=None, time=None, reduction: str = "mean"):
        """Training loss; with a teacher, L_S2 (needs the batch's ``episode_index`` and ``index``)."""
        if self.regularizer is None or not self.training:
            return super().forward(batch, noise=noise, time=time, reduction=reduction)
        self.regularizer.teacher.to(self.reg_step.device)
        out = self._adapter.forward(batch)
        wrist = {k: v.to(out.prefix.device) for k, v in self._lookup(batch["episode_index"], batch["index"]).items()}
        terms = self.regularizer(out.prefix, out.prefix_mask, wrist["wrist.f_t"], wrist["wrist.f_next"],
                                 wrist["wrist.mask"])
        result = stage2_loss(out.loss, terms, self.regularizer.weights(int(self.reg_step)))
        self.reg_step += 1
        # lerobot-train logs output_dict to wandb only; "loss" is the total (it overrides the meter).
        loss_dict = {**out.loss_dict, **result.metrics}
        if reduction == "none":  # RA-BC: per-sample L_R plus the batch regularizer, same mean
            per_sample = super().forward(batch, noise=noise, time=time, reduction="none")[0]
            return per_sample + (result.total - out.loss), loss_dict
        return result.total, loss_dict


def export_stock_smolvla(src: str | Path, dst: str | Path) -> Path:
    """A plain SmolVLA folder from a plugin checkpoint's ``pretrained_model`` (head, counter, extra fields dropped).

    Args:
        src: a ``lerobot-train`` ``.../checkpoints/<step>/pretrained_model`` folder.
        dst: destination folder (written atomically).
    """
    src = Path(src)
    keep = {f.name for f in dataclasses.fields(SmolVLAConfig)}
    config = {"type": "smolvla", **{k: v for k, v in read_json(src / "config.json").items() if k in keep}}
    weights = {k: v for k, v in load_file(str(src / "model.safetensors")).items()
               if not k.startswith(TRAINING_ONLY_PREFIXES)}
    partial = PartialPath(dst)
    partial.tmp.mkdir(parents=True)
    try:
        save_file(weights, str(partial.tmp / "model.safetensors"))
        atomic_write_json(partial.tmp / "config.json", config)
        for f in src.glob("policy_*processor*"):
            shutil.copy2(f, partial.tmp / f.name)
        partial.commit()
    except BaseException:
        partial.discard()
        raise
    return Path(dst)
