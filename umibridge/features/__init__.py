"""Frozen DINOv2 features of the converted datasets, computed once into a content-addressed shard cache.

:mod:`~umibridge.features.config_features` holds the stage's config, :mod:`~umibridge.features.extract`
the stage (``run(cfg) -> figures``), :class:`~umibridge.features.store.FeatureStore` the reader
(numpy and safetensors-format memory maps: reading a cache never imports torch).
"""

from umibridge.features.store import FeatureStore

__all__ = ["FeatureStore"]
