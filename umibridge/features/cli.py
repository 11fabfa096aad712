"""``umibridge features``: extract and cache frozen DINOv2 features of LeRobot datasets, or pull a published cache.

Example::

    umibridge features --datasets outputs/demo/datasets --out outputs/demo/features --model tiny --pool 8x8
    umibridge features pull --repo-id org/umibridge-features [--revision R] [--out DIR] [--dry-run]

``umibridge features pull --help`` lists the pull's options (:mod:`umibridge.features.pull`).
"""

from __future__ import annotations

import json

from umibridge.config import InputError, parse_config
from umibridge.features import extract
from umibridge.features.config_features import FeatureConfig
from umibridge.features.encoder import EncoderError
from umibridge.features.source import FeatureSourceError

PULL = "pull"
"""The sub-command that downloads a published cache (any other first argument is extraction's flags)."""


def main(argv: list[str] | None = None) -> int:
    """Parse a :class:`FeatureConfig` from ``argv``, run the stage, print its figures as JSON.

    ``pull ...`` parses a :class:`~umibridge.features.pull.PullConfig` instead and downloads (or lists) a cache.
    """
    argv = list(argv or [])
    if argv and argv[0] == PULL:
        from umibridge.features import pull

        cfg = parse_config(pull.PullConfig, argv[1:], prog="umibridge features pull")
        print(json.dumps(pull.run(cfg), indent=2, sort_keys=True, default=str))
        return 0
    if any(a in ("-h", "--help") for a in argv):
        print("umibridge features pull --help: download a published feature cache from a hub\n")
    cfg = parse_config(FeatureConfig, argv, prog="umibridge features")
    try:
        figures = extract.run(cfg)
    except (FeatureSourceError, EncoderError) as e:  # a dataset or setting the stage cannot use
        raise InputError(str(e)) from e
    print(json.dumps(figures, indent=2, sort_keys=True, default=str))
    return 0
