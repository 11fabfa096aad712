"""``umibridge eval-lam``: Table II of a trained Stage 1 run (held-out episodes; see :mod:`umibridge.lam.evaluate`)."""

from __future__ import annotations

from umibridge.config import parse_config
from umibridge.lam.cli import INPUT_ERRORS, report_input_error
from umibridge.lam.config_eval import LamEvalConfig


def main(argv: list[str] | None = None) -> int:
    """CLI entry: ``umibridge eval-lam --run DIR [--out DIR]``."""
    cfg = parse_config(LamEvalConfig, list(argv or []), prog="umibridge eval-lam")
    # torch loads only once the config has parsed: `eval-lam --help` took 3.8 s of CPU with it at the top,
    # 1.0 s without (measured).
    from umibridge.lam import evaluate

    try:
        figures = evaluate.run(cfg)
    except (*INPUT_ERRORS, evaluate.SplitMismatchError, FileNotFoundError) as e:
        return report_input_error("eval-lam", e)
    print(figures["table_md"])
    print(f"eval-lam: {figures['samples']} held-out samples -> {cfg.out}/eval.json, table.md, recall.png")
    return 0
