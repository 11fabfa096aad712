"""Frozen DINOv2 features of the converted datasets, computed once into a content-addressed shard cache.

:mod:`~umibridge.features.config_features` holds the stage's config, :mod:`~umibridge.features.extract`
the stage (``run(cfg) -> figures``), :class:`~umibridge.features.store.FeatureStore` the reader.
``FeatureStore`` and ``DinoEncoder`` are exported lazily: reading a cache (``umibridge.features.store``:
numpy and safetensors only) must not pay for torch and transformers.
"""

from __future__ import annotations

from typing import Any

__all__ = ["DinoEncoder", "FeatureStore"]


def __getattr__(name: str) -> Any:
    if name == "FeatureStore":
        from umibridge.features.store import FeatureStore

        return FeatureStore
    if name == "DinoEncoder":
        from umibridge.features.encoder import DinoEncoder

        return DinoEncoder
    raise AttributeError(name)
