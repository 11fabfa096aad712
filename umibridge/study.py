"""``umibridge study <name>``: the named studies, each a resumable end-to-end experiment with a results page.

``stage1-ablation`` (:mod:`umibridge.lam.study`) trains and evaluates the five Stage 1 variants;
``stage2`` (:mod:`umibridge.policy.study`) post-trains the Stage 2 arms and tabulates their held-out action
error. Each is imported only when named: both pull in torch, and Stage 2 LeRobot (seconds).
"""

from __future__ import annotations

import importlib
import sys

STUDIES = {"stage1-ablation": "umibridge.lam.study", "stage2": "umibridge.policy.study"}


def main(argv: list[str] | None = None) -> int:
    """CLI entry: ``umibridge study {stage1-ablation,stage2} [options]``."""
    argv = list(argv or [])
    if not argv or argv[0] not in STUDIES:
        asked_help = bool(argv) and argv[0] in ("-h", "--help")
        print(f"usage: umibridge study {{{','.join(STUDIES)}}} [options]   (`umibridge study <name> --help` lists "
              "them)", file=sys.stdout if asked_help else sys.stderr)
        return 0 if asked_help else 2
    return importlib.import_module(STUDIES[argv[0]]).main(argv[1:])
