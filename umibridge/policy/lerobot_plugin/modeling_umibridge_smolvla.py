"""The plugin policy: ``forward`` = SmolVLA's flow-matching loss + λ_A L_align + λ_D L_policy-dyn.

The update counter that drives the λ schedule is a persistent buffer, so it is saved in
``lerobot-train`` checkpoints and restored on ``--resume``; it counts training forwards, which is one
per update at LeRobot 0.7's default ``--accelerator.gradient_accumulation.steps=1``. With N > 1 the λ
schedule advances N forwards per update: scale ``reg_warmup_steps`` / ``reg_ramp_steps`` by N. Inference
(``select_action``) is SmolVLA's own.

The regularizer is a training-time term only. :meth:`UmibridgeSmolVLAPolicy.from_pretrained` resolves the
checkpoint's relative input paths against its folder; when the teacher is not there (a moved run, a copy on
the robot's computer) the policy loads for inference without the query head (its saved weights are skipped),
and only a training use (``get_optim_params``, a training ``forward``) raises. The wrist-feature lookup (feature
cache + dataset metadata) is opened at the first training forward, never for inference.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import torch
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
from safetensors.torch import load_file

from umibridge.policy.adapters import smolvla_adapter, train_smolvla_vlm_tail
from umibridge.policy.export import TRAINING_ONLY_PREFIXES, export_stock_smolvla
from umibridge.policy.lerobot_plugin.configuration_umibridge_smolvla import UmibridgeSmolVLAConfig, resolve_paths
from umibridge.policy.lerobot_plugin.metrics import METRICS
from umibridge.policy.regularizer import LatentRegularizer, RegularizerConfig, stage2_loss
from umibridge.policy.teacher import TeacherLoadError, load_teacher

__all__ = ["TRAINING_ONLY_PREFIXES", "UmibridgeSmolVLAPolicy", "export_stock_smolvla"]


class UmibridgeSmolVLAPolicy(SmolVLAPolicy):
    """SmolVLA trained with the Stage 2 regularizer under stock ``lerobot-train``.

    Args:
        config: the plugin config.
        teacher_optional: a teacher that cannot be loaded leaves an inference-only policy (no query head)
            instead of raising; :meth:`from_pretrained` sets it.
    """

    config_class = UmibridgeSmolVLAConfig
    name = "umibridge_smolvla"

    def __init__(self, config: UmibridgeSmolVLAConfig, *, teacher_optional: bool = False, **kwargs) -> None:
        super().__init__(config, **kwargs)
        self.register_buffer("reg_step", torch.zeros((), dtype=torch.long))
        self.regularizer = None
        self.__dict__["_adapter"] = smolvla_adapter(self, functools.partial(SmolVLAPolicy.forward, self))
        self.__dict__["_lookup"] = None
        self.__dict__["_no_regularizer"] = None  # why a policy with a teacher_path has no regularizer
        if config.teacher_path is None:
            return
        try:
            teacher = load_teacher(config.teacher_path)
        except TeacherLoadError as e:
            if not teacher_optional:
                raise
            self.__dict__["_no_regularizer"] = str(e)
            logging.info("umibridge_smolvla: loaded for inference only, without the regularizer (%s)", e)
            return
        reg = RegularizerConfig(head_width=config.reg_head_width, head_layers=config.reg_head_layers,
                                head_heads=config.reg_head_heads, gamma=config.reg_gamma, beta=config.reg_beta,
                                lambda_align=config.reg_lambda_align, lambda_dyn=config.reg_lambda_dyn,
                                warmup_steps=config.reg_warmup_steps, ramp_steps=config.reg_ramp_steps)
        self.regularizer = LatentRegularizer(self._adapter.hidden_size, teacher, reg)
        train_smolvla_vlm_tail(self)  # the regularizer reaches the VLM's last layer and norm

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, *, config: UmibridgeSmolVLAConfig | None = None,
                        **kwargs) -> UmibridgeSmolVLAPolicy:
        """SmolVLA's ``from_pretrained``, with the config's relative paths resolved against the folder.

        Without the teacher there, the policy is inference-only: the checkpoint's ``regularizer.*`` weights are
        skipped (a ``strict`` load does not fail on them) and training it raises :class:`TeacherLoadError`.
        """
        if config is None:
            from lerobot.configs.policies import PreTrainedConfig

            hub = ("force_download", "resume_download", "proxies", "token", "cache_dir", "local_files_only",
                   "revision", "trust_remote_code", "cli_overrides")
            config = PreTrainedConfig.from_pretrained(pretrained_name_or_path,
                                                      **{k: v for k, v in kwargs.items() if k in hub})
        if Path(str(pretrained_name_or_path)).is_dir():
            config = resolve_paths(config, pretrained_name_or_path)
        kwargs.setdefault("teacher_optional", True)
        return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)

    @classmethod
    def _load_checkpoint(cls, model, checkpoint, map_location, strict):
        """The base loader; an inference-only policy first drops the checkpoint's query head."""
        if model.regularizer is not None or not any(k.startswith("regularizer.") for k in checkpoint.keys()):
            return super()._load_checkpoint(model, checkpoint, map_location, strict)
        state = {}
        for file in checkpoint.files:
            state.update({k: v for k, v in load_file(str(file)).items() if not k.startswith("regularizer.")})
        result = model.load_state_dict(state, strict=strict)
        if result.missing_keys or result.unexpected_keys:
            logging.warning("umibridge_smolvla load: missing %s, unexpected %s", result.missing_keys,
                            result.unexpected_keys)
        return model

    def _require_regularizer(self) -> None:
        if self.config.teacher_path is not None and self.regularizer is None:
            raise TeacherLoadError(f"umibridge_smolvla was loaded for inference only and cannot train: "
                                   f"{self._no_regularizer}")

    def get_optim_params(self) -> dict:
        """SmolVLA's parameters (the query head's included); refuses an inference-only policy."""
        self._require_regularizer()
        return super().get_optim_params()

    def _wrist_lookup(self):
        if self._lookup is None:
            from umibridge.policy.data import WristFeatureLookup

            c = self.config
            self.__dict__["_lookup"] = WristFeatureLookup(c.features_path, c.dataset_root, c.feature_dataset,
                                                          c.filter_path, c.delta_s, c.feature_kind)
        return self._lookup

    def forward(self, batch, noise=None, time=None, reduction: str = "mean"):
        """Training loss; with a teacher, L_S2 (needs the batch's ``episode_index`` and ``index``).

        The returned dict holds floats (``loss_R``, ``loss_align``, ``loss_policy_dyn``, ``lambda_align``,
        ``lambda_dyn``, ``active_arms``): LeRobot 0.7's ``lerobot-train`` averages them into its console log
        line; each training forward also appends them to ``umibridge_metrics.jsonl`` (see :mod:`.metrics`).
        """
        if not self.training:
            return super().forward(batch, noise=noise, time=time, reduction=reduction)
        self._require_regularizer()
        if self.regularizer is None:
            return super().forward(batch, noise=noise, time=time, reduction=reduction)
        self.regularizer.teacher.to(self.reg_step.device)
        out = self._adapter.forward(batch)
        found = self._wrist_lookup()(batch["episode_index"], batch["index"])
        wrist = {k: v.to(out.prefix.device) for k, v in found.items()}
        terms = self.regularizer(out.prefix, out.prefix_mask, wrist["wrist.f_t"], wrist["wrist.f_next"],
                                 wrist["wrist.mask"])
        step = int(self.reg_step)
        result = stage2_loss(out.loss, terms, self.regularizer.weights(step))
        self.reg_step += 1
        # "loss" is the total; lerobot-train's own "loss" meter ignores the dict's (it reads the returned tensor)
        loss_dict = {**out.loss_dict, **result.metrics}
        METRICS.record(step + 1, result.metrics)
        if reduction == "none":  # RA-BC: per-sample L_R plus the batch regularizer, same mean
            per_sample = super().forward(batch, noise=noise, time=time, reduction="none")[0]
            return per_sample + (result.total - out.loss), loss_dict
        return result.total, loss_dict
