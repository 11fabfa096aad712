"""Processors of the ``umibridge_smolvla`` plugin: SmolVLA's own, plus the checkpoint's stock export.

LeRobot 0.7 finds a policy type's processors by naming convention: ``make_<type>_pre_post_processors`` in the
``processor_<type>`` module beside its ``configuration_<type>`` module (and, for a pretrained folder,
``make_<type>_pre_post_processors_from_pretrained`` when it exists). The plugin adds losses, not inputs, so its
pipelines are SmolVLA's (the same steps, the same saved files).

One addition: ``lerobot-train`` saves a checkpoint's policy, ``train_config.json``, pre-processor and then
post-processor into ``<step>/pretrained_model``. The post-processor here is the last writer, so once it has saved
itself it (1) writes ``<step>/pretrained_model_smolvla``, the stock SmolVLA export
(:func:`umibridge.policy.export.export_stock_smolvla`), (2) rewrites the policy section of ``train_config.json``
with the same relative input paths as ``config.json``, and (3) tells the metrics log the run's folder.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors
from lerobot.processor import DataProcessorPipeline
from lerobot.processor.factory import load_pretrained_policy_processors

from umibridge.policy.export import STOCK_EXPORT_SUFFIX, export_stock_smolvla
from umibridge.policy.lerobot_plugin.configuration_umibridge_smolvla import UmibridgeSmolVLAConfig, relative_paths
from umibridge.policy.lerobot_plugin.metrics import METRICS

TRAIN_CONFIG = "train_config.json"


class ExportingPostprocessor(DataProcessorPipeline):
    """SmolVLA's post-processor; saved into a ``umibridge_smolvla`` folder, it also writes the stock export.

    Its saved files are a stock pipeline's (the class is not recorded), so every loader reads them as usual.
    """

    def _save_pretrained(self, save_directory: Path, **kwargs) -> None:
        super()._save_pretrained(save_directory, **kwargs)
        save_directory = Path(save_directory)
        try:
            config = json.loads((save_directory / "config.json").read_text())
        except (OSError, ValueError):
            return
        if config.get("type") != "umibridge_smolvla" or not (save_directory / "model.safetensors").is_file():
            return
        train_config = save_directory / TRAIN_CONFIG
        if train_config.is_file():
            cfg = json.loads(train_config.read_text())
            if isinstance(cfg.get("policy"), dict):
                cfg["policy"] = relative_paths(cfg["policy"], save_directory)
                train_config.write_text(json.dumps(cfg, indent=4))
        dst = save_directory.with_name(save_directory.name + STOCK_EXPORT_SUFFIX)
        export_stock_smolvla(save_directory, dst)
        logging.info("umibridge_smolvla: stock SmolVLA export in %s", dst)
        if save_directory.parent.parent.name == "checkpoints":  # <run>/checkpoints/<step>/pretrained_model
            METRICS.set_run(save_directory.parent.parent.parent)


def _exporting(postprocessor: DataProcessorPipeline) -> DataProcessorPipeline:
    if type(postprocessor) is DataProcessorPipeline:
        postprocessor.__class__ = ExportingPostprocessor
    return postprocessor


def make_umibridge_smolvla_pre_post_processors(config: UmibridgeSmolVLAConfig,
                                              dataset_stats: dict[str, dict[str, Any]] | None = None):
    """SmolVLA's pre- and post-processor pipelines for ``config`` (LeRobot's factory calls this by name)."""
    pre, post = make_smolvla_pre_post_processors(config, dataset_stats=dataset_stats)
    return pre, _exporting(post)


def make_umibridge_smolvla_pre_post_processors_from_pretrained(
        config: UmibridgeSmolVLAConfig, pretrained_path: str | Path, *, revision: str | None = None,
        dataset_stats: Any = None, dataset_meta: Any = None, preprocessor_overrides: dict | None = None,
        postprocessor_overrides: dict | None = None, preprocessor_config_filename: str = "policy_preprocessor.json",
        postprocessor_config_filename: str = "policy_postprocessor.json"):
    """The saved pipelines of ``pretrained_path`` (as LeRobot loads them), the post-processor exporting on save.

    Called by ``make_pre_post_processors(cfg, pretrained_path=...)``: ``lerobot-train --resume`` and inference.
    """
    pre, post = load_pretrained_policy_processors(
        pretrained_path, revision=revision, preprocessor_overrides=preprocessor_overrides,
        postprocessor_overrides=postprocessor_overrides, preprocessor_config_filename=preprocessor_config_filename,
        postprocessor_config_filename=postprocessor_config_filename,
        trust_remote_code=bool(getattr(config, "trust_remote_code", False)))
    return pre, _exporting(post)
