"""``umibridge train-policy``: Stage 2 post-training (see :mod:`umibridge.policy.train`).

Examples::

    umibridge train-policy --config_path pipelines/policy_ours.yaml --teacher outputs/demo/lam/checkpoint
    torchrun --nproc_per_node 2 -m umibridge.cli train-policy --config_path pipelines/policy_ours.yaml
"""

from __future__ import annotations

import json
import logging
import sys

from umibridge.config import parse_config
from umibridge.policy.config_policy import PolicyTrainConfig


def main(argv: list[str] | None = None) -> int:
    """Parse a :class:`PolicyTrainConfig` (draccus; ``--config_path`` loads a preset) and train."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = parse_config(PolicyTrainConfig, list(sys.argv[1:] if argv is None else argv), prog="umibridge train-policy")
    # The trainer imports LeRobot's policy factory and dataset modules: 8.3 s of CPU (torch alone 2.4 s,
    # measured), which `--help` and a config error should not pay.
    from umibridge.policy import train

    figures = train.run(cfg)
    if figures:
        print(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
