"""``umibridge train-lam``: Stage 1 from the feature cache (single process, or under ``torchrun``)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from umibridge.config import parse_config
from umibridge.features.store import FeatureStoreError
from umibridge.filtering.activity_masks import ActivityMaskError
from umibridge.lam.config_lam import LamTrainConfig
from umibridge.lam.sampling import SamplerError
from umibridge.lam.train import CheckpointError, FeatureStoreMismatchError, train
from umibridge.pairing.paired_dataset import PairedDatasetError

STAGE = "lam"
INPUT_ERRORS = (FeatureStoreError, SamplerError, ActivityMaskError, PairedDatasetError, CheckpointError,
                FeatureStoreMismatchError)


def train_lam(features: str | Path, datasets: str | Path, pairs: str | Path | None, filter: str | Path,
              out: str | Path, report: str | Path | None = None, **cfg: Any) -> dict[str, Any]:
    """Python API of ``umibridge train-lam`` (the demo's ``train`` stage); returns the summary.

    Args:
        features: feature cache folder or hub repo id.
        datasets: converted LeRobot datasets folder.
        pairs: ``umibridge pair`` output, or None.
        filter: ``umibridge filter`` output.
        out: run folder.
        report: demo ``report.json`` to update under ``lam``.
        **cfg: any other :class:`LamTrainConfig` field (``preset``, ``variant``, ``steps``...).
    """
    from umibridge.report import update_report

    config = LamTrainConfig(features=str(features), datasets=Path(datasets),
                            pairs=None if pairs is None else Path(pairs), filter=Path(filter), out=Path(out),
                            report=None if report is None else Path(report), **cfg)
    summary = train(config)
    if summary:
        update_report(config.report, STAGE, _report_figures(summary))
    return summary


def _report_figures(summary: dict[str, Any]) -> dict[str, Any]:
    figures = {k: v for k, v in summary.items() if k not in ("final_loss", "held_out")}
    figures.update({f"final_{k}": v for k, v in summary["final_loss"].items()})
    for k, v in summary.get("held_out", {}).items():
        if not isinstance(v, list):
            figures[f"held_out_{k}"] = v
    return figures


def main(argv: list[str] | None = None) -> int:
    """CLI entry: ``umibridge train-lam --features DIR|org/repo --pairs DIR --filter DIR --out DIR``."""
    from umibridge.report import update_report

    cfg = parse_config(LamTrainConfig, list(argv or []), prog="umibridge train-lam")
    try:
        summary = train(cfg)
    except INPUT_ERRORS as e:
        print(f"umibridge train-lam: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    if summary:
        update_report(cfg.report, STAGE, _report_figures(summary))
        held = summary.get("held_out", {})
        extra = (f"; held-out wrist RMSE {held['rmse_wrist']:.3f} vs mean-action {held['rmse_baseline']:.3f}"
                 if "rmse_wrist" in held else "")
        print(f"train-lam: {summary['steps']} steps, {summary['steps_per_s']:.2f} steps/s, "
              f"total {summary['final_loss'].get('total', float('nan')):.4f}{extra} -> {cfg.out}")
    return 0
