"""``umibridge features``: extract and cache frozen DINOv2 features of LeRobot datasets.

Example::

    umibridge features --datasets outputs/demo/datasets --out outputs/demo/features --model tiny --pool 8x8
"""

from __future__ import annotations

import json

from umibridge.config import InputError, parse_config
from umibridge.features import extract
from umibridge.features.config_features import FeatureConfig
from umibridge.features.encoder import EncoderError
from umibridge.features.source import FeatureSourceError


def main(argv: list[str] | None = None) -> int:
    """Parse a :class:`FeatureConfig` from ``argv``, run the stage, print its figures as JSON."""
    cfg = parse_config(FeatureConfig, list(argv or []), prog="umibridge features")
    try:
        figures = extract.run(cfg)
    except (FeatureSourceError, EncoderError) as e:  # a dataset or setting the stage cannot use
        raise InputError(str(e)) from e
    print(json.dumps(figures, indent=2, sort_keys=True, default=str))
    return 0
