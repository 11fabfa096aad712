"""Processors of the ``umibridge_smolvla`` plugin: SmolVLA's own.

LeRobot 0.7 finds a policy type's processors by naming convention: ``make_<type>_pre_post_processors`` in the
``processor_<type>`` module beside its ``configuration_<type>`` module (0.4.4 dispatched a SmolVLAConfig
subclass to SmolVLA's by class). The plugin adds losses, not inputs, so its pipelines are SmolVLA's.
"""

from __future__ import annotations

from typing import Any

from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

from umibridge.policy.lerobot_plugin.configuration_umibridge_smolvla import UmibridgeSmolVLAConfig


def make_umibridge_smolvla_pre_post_processors(config: UmibridgeSmolVLAConfig,
                                              dataset_stats: dict[str, dict[str, Any]] | None = None):
    """SmolVLA's pre- and post-processor pipelines for ``config`` (LeRobot's factory calls this by name)."""
    return make_smolvla_pre_post_processors(config, dataset_stats=dataset_stats)
