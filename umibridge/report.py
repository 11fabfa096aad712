"""The demo report: ``report.json`` (one key per stage, with its figures) and ``report.md``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from umibridge.io import atomic_write_json, atomic_write_text, read_json


def update_report(path: str | Path | None, stage: str, figures: dict[str, Any]) -> None:
    """Set ``report[stage] = figures`` in ``path`` (atomically) and re-render ``report.md`` beside it.

    A ``None`` path is a no-op, so stages can be run without a report.
    """
    if path is None:
        return
    path = Path(path)
    report = read_json(path) if path.exists() else {}
    report[stage] = figures
    atomic_write_json(path, report)
    atomic_write_text(path.with_suffix(".md"), render_markdown(report, base=path.parent))


def _link(target: str, base: Path | None) -> str:
    """A plot path as the markdown file beside ``base`` should link it (relative when possible)."""
    if base is None:
        return target
    try:
        return str(Path(target).resolve().relative_to(base.resolve()))
    except ValueError:
        return target


def render_markdown(report: dict[str, Any], base: Path | None = None) -> str:
    """Human-readable rendering: one section per stage, scalars in a table, images inline.

    A string figure whose key ends in ``_md`` (e.g. a results table) is markdown and goes in verbatim.

    Args:
        report: the report dict.
        base: the folder of the markdown file; PNG links under it are made relative.
    """
    lines = ["# umibridge demo report", ""]
    for stage, figures in report.items():
        lines += [f"## {stage}", ""]
        if not isinstance(figures, dict):
            lines += [f"{figures}", ""]
            continue
        scalars = {k: v for k, v in figures.items() if isinstance(v, (int, float, str, bool)) or v is None}
        if scalars:
            lines += ["| figure | value |", "|---|---|"]
            lines += [f"| {k} | {_fmt(v)} |" for k, v in scalars.items()
                      if not str(v).endswith(".png") and not k.endswith("_md")]
            lines.append("")
        lines += [f"{v}\n" for k, v in figures.items() if k.endswith("_md") and isinstance(v, str)]  # verbatim
        for k, v in figures.items():
            if isinstance(v, str) and v.endswith(".png"):
                lines += [f"![{k}]({_link(v, base)})", ""]
        nested = {k: v for k, v in figures.items() if isinstance(v, (dict, list))}
        if nested:
            lines += ["```json", json.dumps(nested, indent=2, sort_keys=True, default=str), "```", ""]
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
