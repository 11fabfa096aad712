"""``umibridge filter``: per-arm activity masks for every converted dataset (config: :class:`FilterConfig`)."""

from __future__ import annotations

import sys

from umibridge.config import parse_config
from umibridge.filtering import activity
from umibridge.filtering.activity import ActivityInputError
from umibridge.filtering.config_filter import FilterConfig


def main(argv: list[str] | None = None) -> int:
    """Parse the config, filter, and print how many arm trajectories were excluded."""
    cfg = parse_config(FilterConfig, list(argv or []), prog="umibridge filter")
    try:
        summary = activity.run(cfg)
    except ActivityInputError as e:
        print(f"umibridge filter: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    print(
        f"filter: {summary['n_excluded']}/{summary['n_arm_trajectories']} arm trajectories excluded "
        f"(threshold {cfg.threshold_m:g} m over {cfg.delta_s:g} s) -> {cfg.out}"
    )
    return 0
