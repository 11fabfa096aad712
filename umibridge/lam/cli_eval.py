"""``umibridge eval-lam``: Table II of a trained Stage 1 run (held-out episodes; see :mod:`umibridge.lam.table2`)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from umibridge.config import parse_config
from umibridge.features.store import FeatureStoreError
from umibridge.filtering.activity_masks import ActivityMaskError
from umibridge.lam.sampling import SamplerError
from umibridge.lam.table2 import LamEvalConfig, SplitMismatchError, evaluate, table_markdown
from umibridge.lam.train import FeatureStoreMismatchError
from umibridge.pairing.paired_dataset import PairedDatasetError

STAGE = "evaluate"
INPUT_ERRORS = (FeatureStoreError, SamplerError, ActivityMaskError, PairedDatasetError, FeatureStoreMismatchError,
                SplitMismatchError, FileNotFoundError)


def report_figures(result: dict[str, Any]) -> dict[str, Any]:
    """The report's flat view of a result: every Table II column, the baselines and the pool sizes."""
    a, hw, eh = result["actions"], result["hw"], result["eh"]
    figures: dict[str, Any] = {"variant": result["variant"], "step": result["step"], "samples": result["samples"],
                               "action_source": a["left"]["source"]}
    for arm in ("right", "left"):
        for col, key, field in (("wrist_rmse", "wrist", "pose_rmse"), ("gripper", "wrist", "gripper_rmse"),
                                ("head_rmse", "head", "pose_rmse"), ("mean_action_wrist_rmse", "mean_action",
                                                                     "pose_rmse"),
                                ("task_phase_wrist_rmse", "task_phase", "pose_rmse")):
            figures[f"{col}_{arm}"] = round(a[arm][key][field], 4)
    figures.update({"fdm_score": round(result["fdm"]["score"], 4), "hw_r_at_5": round(hw["r_at_5"], 4),
                    "hw_pool": [hw[arm].get("pool", 0) for arm in ("left", "right")],
                    "eh_r_at_5": round(eh["r_at_5"], 4), "eh_pool": eh.get("pool", 0),
                    "eh_ci95": [round(x, 4) for x in eh.get("ci95", [])], "table_md": table_markdown([result]),
                    "recall_png": result["recall_png"]})
    return figures


def eval_lam(run: str | Path, report: str | Path | None = None, **cfg: Any) -> dict[str, Any]:
    """Python API of ``umibridge eval-lam`` (the demo's ``evaluate`` stage); returns the result."""
    from umibridge.report import update_report

    config = LamEvalConfig(run=Path(run), report=None if report is None else Path(report), **cfg)
    result = evaluate(config)
    update_report(config.report, STAGE, report_figures(result))
    return result


def main(argv: list[str] | None = None) -> int:
    """CLI entry: ``umibridge eval-lam --run DIR [--out DIR]``."""
    from umibridge.report import update_report

    cfg = parse_config(LamEvalConfig, list(argv or []), prog="umibridge eval-lam")
    try:
        result = evaluate(cfg)
    except INPUT_ERRORS as e:
        print(f"umibridge eval-lam: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    update_report(cfg.report, STAGE, report_figures(result))
    print(table_markdown([result]))
    print(f"eval-lam: {result['samples']} held-out samples -> {cfg.out}/eval.json, table.md, recall.png")
    return 0
