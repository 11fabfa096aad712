"""Fail unless a demo ``report.json`` holds every stage's entry and no entry reports an error.

Usage: ``python .ci/check_report.py outputs/demo/report.json``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

STAGES = ("synth", "convert", "features", "pair", "filter", "lam", "evaluate", "policy", "deploy", "demo")
ERROR_KEYS = ("error", "errors", "exception", "traceback")


def problems(report: dict, stages=STAGES) -> list[str]:
    """Every missing or empty stage entry, and every error field (at any depth) of the entries."""
    out = [f"stage {s!r} missing or empty" for s in stages if not isinstance(report.get(s), dict) or not report[s]]

    def walk(value, where: str) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                if k in ERROR_KEYS and v:
                    out.append(f"{where}.{k} = {str(v)[:200]}")
                elif k == "status" and str(v).lower() in ("error", "failed"):
                    out.append(f"{where}.status = {v}")
                walk(v, f"{where}.{k}")
        elif isinstance(value, list):
            for i, v in enumerate(value):
                walk(v, f"{where}[{i}]")

    for s in stages:
        walk(report.get(s), s)
    convert = report.get("convert") or {}
    for source, figures in convert.items():
        if isinstance(figures, dict) and "episodes" in figures and not figures["episodes"]:
            out.append(f"convert.{source}: 0 episodes")
    policy = report.get("policy") or {}
    if isinstance(policy, dict) and policy and not policy.get("trained_vlm_params"):
        # the Stage 2 regularizer acts through the VLM prefix: a frozen VLM leaves it nothing to change
        out.append(f"policy.trained_vlm_params = {policy.get('trained_vlm_params')!r}: the VLM was not trained")
    return out


def main(argv: list[str]) -> int:
    """Check the report named by ``argv[1]``; 0 when every stage is there without an error."""
    path = Path(argv[1] if len(argv) > 1 else "outputs/demo/report.json")
    if not path.is_file():
        print(f"check_report: {path} not found (the demo did not finish)", file=sys.stderr)
        return 1
    found = problems(json.loads(path.read_text()))
    for p in found:
        print(f"check_report: {p}", file=sys.stderr)
    print(f"check_report: {path}: {'FAILED' if found else 'ok'} ({len(STAGES)} stages checked)")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
