"""``umibridge deploy``: parse a :class:`DeployConfig`, run the closed loop, print its figures as JSON."""

from __future__ import annotations

import json
import logging
import sys

from umibridge.config import parse_config
from umibridge.deploy.closed_loop import run
from umibridge.deploy.config_deploy import DeployConfig


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``umibridge deploy``; exits 1 when a soft stop cut the run short."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = parse_config(DeployConfig, list(sys.argv[1:] if argv is None else argv), prog="umibridge deploy")
    figures = run(cfg)
    print(json.dumps(figures, indent=2, sort_keys=True))
    return 1 if figures["soft_stopped"] and figures["steps"] < (cfg.steps or 1) else 0


if __name__ == "__main__":
    sys.exit(main())
