"""``umibridge pair``: ego-UMI pairing by DTW in feature space (config: :class:`PairConfig`)."""

from __future__ import annotations

import sys

from umibridge.config import parse_config
from umibridge.pairing.config_pairing import PairConfig
from umibridge.pairing.descriptors import PairingInputError
from umibridge.pairing.pairing import PairingStage


def main(argv: list[str] | None = None) -> int:
    """Parse the config, pair, and print the paper-style counts."""
    cfg = parse_config(PairConfig, list(argv or []), prog="umibridge pair")
    try:
        summary = PairingStage(cfg).run()
    except PairingInputError as e:
        print(f"umibridge pair: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    print(
        f"pair: {summary['n_pairs']} pairs -> {summary['n_samples']} samples "
        f"({summary['n_groups']} groups, threshold {cfg.threshold:g}) -> {cfg.out}"
    )
    return 0
