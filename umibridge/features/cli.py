"""``umibridge features``: extract and cache frozen DINOv2 features of LeRobot datasets.

Example::

    umibridge features --datasets outputs/demo/datasets --out outputs/demo/features --model tiny --pool 8x8
"""

from __future__ import annotations

import json

from umibridge.config import parse_config
from umibridge.features.config_features import FeatureConfig


def main(argv: list[str] | None = None) -> int:
    """Parse a :class:`FeatureConfig` from ``argv``, run the stage, print its figures as JSON."""
    from umibridge.features.extract import run_features

    cfg = parse_config(FeatureConfig, list(argv or []), prog="umibridge features")
    figures = run_features(cfg)
    print(json.dumps(figures, indent=2, sort_keys=True, default=str))
    return 0
