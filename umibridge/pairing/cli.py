"""``umibridge pair``: ego-UMI pairing by DTW in feature space (config: :class:`PairConfig`)."""

from __future__ import annotations

import re
import sys

from umibridge.config import parse_config, require_dir
from umibridge.pairing import pairing
from umibridge.pairing.config_pairing import PairConfig
from umibridge.pairing.descriptors import PairingInputError
from umibridge.pairing.pairing import FeatureStoreUnavailableError

_HUB_REPO_ID = re.compile(r"[A-Za-z0-9][\w.-]*/[\w.-]+")


def check_input_folders(cfg: PairConfig) -> None:
    """Name a missing ``--datasets`` or ``--features`` folder before the feature store would try the hub.

    Raises:
        ConfigError: ``--datasets`` is not a folder.
        FeatureStoreUnavailableError: ``--features`` is neither a folder nor shaped like a hub repo id
            (``org/name``); the store would otherwise fail with the hub client's repo-id message.
    """
    require_dir("--datasets", cfg.datasets,
                f"the folder of converted datasets (holding {cfg.ego_dataset}/ and {cfg.umi_dataset}/)")
    if not cfg.features.is_dir() and not _HUB_REPO_ID.fullmatch(str(cfg.features)):
        raise FeatureStoreUnavailableError(f"--features {cfg.features} does not exist: expected the cache folder "
                                           f"written by `umibridge features` (or a hub repo id org/name)")


def main(argv: list[str] | None = None) -> int:
    """Parse the config, pair, and print the paper-style counts."""
    cfg = parse_config(PairConfig, list(argv or []), prog="umibridge pair")
    try:
        check_input_folders(cfg)
        summary = pairing.run(cfg)
    except PairingInputError as e:
        print(f"umibridge pair: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    print(
        f"pair: {summary['n_pairs']} pairs -> {summary['n_samples']} samples "
        f"({summary['n_groups']} groups, threshold {cfg.threshold:g}) -> {cfg.out}"
    )
    return 0
