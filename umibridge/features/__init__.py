"""Frozen DINOv2 features of the converted datasets, computed once into a content-addressed shard cache.

``extract_features`` (the stage), ``FeatureStore`` (the reader) and ``DinoEncoder`` are imported
lazily so that reading a cache never pays for datatrove or draccus.
"""

from __future__ import annotations

from typing import Any

__all__ = ["DinoEncoder", "FeatureStore", "extract_features"]


def __getattr__(name: str) -> Any:
    if name == "extract_features":
        from umibridge.features.extract import extract_features

        return extract_features
    if name == "FeatureStore":
        from umibridge.features.store import FeatureStore

        return FeatureStore
    if name == "DinoEncoder":
        from umibridge.features.encoder import DinoEncoder

        return DinoEncoder
    raise AttributeError(name)
