"""``umibridge train-lam``: Stage 1 from the feature cache (single process, or under ``torchrun``)."""

from __future__ import annotations

import sys
from typing import Any

from umibridge.config import InputError, debug_enabled, one_line, parse_config
from umibridge.features.store import FeatureStoreError
from umibridge.filtering.activity_masks import ActivityMaskError
from umibridge.lam.config_lam import LamTrainConfig
from umibridge.lam.sampling import SamplerError
from umibridge.pairing.paired_dataset import PairedDatasetError

INPUT_ERRORS = (InputError, FeatureStoreError, SamplerError, ActivityMaskError, PairedDatasetError)
"""What ``train-lam`` / ``eval-lam`` print as one line and exit 2 on (``umibridge --debug``: the traceback)."""


def report_input_error(command: str, e: Exception) -> int:
    """Print ``e`` as one line naming its type (or re-raise it under ``--debug``); returns the exit status 2."""
    if debug_enabled():
        raise e
    print(f"umibridge {command}: {type(e).__name__}: {one_line(e)}", file=sys.stderr)
    return 2


def summary_line(figures: dict[str, Any], out: object) -> str:
    """One line of a run's figures: steps, speed, final loss and the held-out wrist error beside its baseline."""
    extra = (f"; held-out wrist RMSE {figures['held_out_wrist_rmse']:.3f} vs mean-action "
             f"{figures['held_out_mean_action_wrist_rmse']:.3f}" if "held_out_wrist_rmse" in figures else "")
    return (f"train-lam: {figures['steps']} steps, {figures['steps_per_s']:.2f} steps/s, "
            f"total {figures.get('final_total', float('nan')):.4f}{extra} -> {out}")


def main(argv: list[str] | None = None) -> int:
    """CLI entry: ``umibridge train-lam --features DIR|org/repo --pairs DIR --filter DIR --out DIR``."""
    cfg = parse_config(LamTrainConfig, list(argv or []), prog="umibridge train-lam")
    # The trainer needs torch, which loads only once the config has parsed: `train-lam --help` took 2.9 s of
    # CPU with it imported at the top, 1.1 s without (measured).
    from umibridge.lam import train

    try:
        figures = train.run(cfg)
    except INPUT_ERRORS as e:
        return report_input_error("train-lam", e)
    if figures:
        print(summary_line(figures, cfg.out))
    return 0
