"""Dataset cards: ``umibridge/dataset_cards/<kind>.md`` templates rendered into each dataset's README.md.

Templates are plain Markdown with ``{{ name }}`` placeholders (no code runs from a template).
The templates ship inside the package (package data). Every kind gets the same computed values, so
any template in ``dataset_cards/`` renders:

``repo_id, kind, license, command, total_episodes, total_frames, total_tasks, fps, codec,
resolution, cameras, robot_type, duration_h, schema_table, statistics_table, tasks_list, rejections,
conventions`` plus anything passed as ``extra``.
"""

from __future__ import annotations

import importlib.resources
import json
import re
from collections import Counter
from pathlib import Path
from typing import Any

from umibridge.schema import IDENTITY_PATH

CARDS_DIR = "dataset_cards"  # inside the umibridge package
_PLACEHOLDER = re.compile(r"\{\{\s*([a-z_][a-z0-9_]*)\s*\}\}")

CONVENTIONS = """\
- Frames: UMI poses in the table-tag frame, Marvin poses in the robot body frame (x forward, y left,
  z up), EgoDex hand poses in the camera frame (`inv(T_camera) @ T_wrist`), camera pose relative to
  the first camera frame of the clip.
- Units: metres, radians; gripper openings in metres. Marvin logs are converted from degrees/mm.
- Rotations: 6-D = the FIRST TWO ROWS of R, row-major (UMI `mat_to_rot6d`), never columns.
- Arms: every bimanual vector is LEFT first, then right (UMI robot0 = right, robot1 = left).
- `observation.state` = per arm the pose at t relative to t-1 (identity at t = 0) + absolute gripper;
  `action` = per arm the pose at t+1 relative to t + gripper at t+1 (last row holds still);
  `observation.ee_pose` = absolute pose in the episode frame.
- Per-episode source identity (file, sha256, session, operator, scene, task):
  `meta/umibridge/episodes.jsonl`; rejected raw episodes and why: `exclusions.jsonl`."""


class CardError(ValueError):
    """A card template is missing or uses a placeholder that has no value."""


def _schema_table(features: dict[str, Any]) -> str:
    rows = ["| feature | dtype | shape | names |", "|---|---|---|---|"]
    for k, v in features.items():
        names = v.get("names")
        if isinstance(names, list) and len(names) > 6:
            names = f"{', '.join(map(str, names[:3]))}, ... ({len(names)})"
        rows.append(f"| `{k}` | {v.get('dtype')} | {tuple(v.get('shape', ()))} | {names} |")
    return "\n".join(rows)


def _stats_table(stats: dict[str, Any], features: dict[str, Any]) -> str:
    rows = ["| feature | min | max | mean | std |", "|---|---|---|---|---|"]
    for k, s in stats.items():
        if features.get(k, {}).get("dtype") in ("video", "image") or k in ("index", "frame_index", "episode_index",
                                                                             "task_index"):
            continue
        def fmt(key: str, s=s) -> str:
            import numpy as np

            a = np.asarray(s.get(key, []), dtype=float).ravel()
            return f"{a.min():.4g}..{a.max():.4g}" if a.size > 1 else (f"{a[0]:.4g}" if a.size else "")
        rows.append(f"| `{k}` | {fmt('min')} | {fmt('max')} | {fmt('mean')} | {fmt('std')} |")
    return "\n".join(rows)


def card_values(root: Path, *, command: str, repo_id: str, kind: str, license: str = "other") -> dict[str, Any]:
    """The values every template can use, read from the dataset's own files."""
    from umibridge.io import read_jsonl

    info = json.loads((root / "meta" / "info.json").read_text())
    stats_path = root / "meta" / "stats.json"
    stats = json.loads(stats_path.read_text()) if stats_path.is_file() else {}
    feats = info.get("features", {})
    videos = [v for v in feats.values() if v.get("dtype") == "video"]
    vinfo = videos[0].get("info", {}) if videos else {}
    rejected = read_jsonl(root / "exclusions.jsonl")
    reasons = Counter(r["reason"] for r in rejected)
    tasks = sorted({r.get("task") for r in read_jsonl(root / IDENTITY_PATH)} - {None})
    fps = info.get("fps") or 1
    return {
        "repo_id": repo_id, "kind": kind, "license": license, "command": command,
        "total_episodes": info.get("total_episodes"), "total_frames": info.get("total_frames"),
        "total_tasks": info.get("total_tasks"), "fps": info.get("fps"), "robot_type": info.get("robot_type"),
        "codec": vinfo.get("video.codec", "n/a"),
        "resolution": f"{vinfo.get('video.height', '?')}x{vinfo.get('video.width', '?')}" if videos else "n/a",
        "duration_h": f"{info.get('total_frames', 0) / fps / 3600:.3f}",
        "cameras": ", ".join(k.rsplit(".", 1)[-1].replace("_", " ") for k, v in feats.items()
                             if v.get("dtype") == "video") or "none",
        "schema_table": _schema_table(feats), "statistics_table": _stats_table(stats, feats),
        "tasks_list": "\n".join(f"- {t}" for t in tasks) or "- (none)",
        "rejections": (", ".join(f"{k}: {v}" for k, v in sorted(reasons.items())) or "none"),
        "conventions": CONVENTIONS,
    }


def render_template(text: str, values: dict[str, Any]) -> str:
    """Substitute ``{{ name }}`` placeholders; an unknown name raises :class:`CardError`."""
    def sub(m: re.Match) -> str:
        if m.group(1) not in values:
            raise CardError(f"card placeholder {{{{ {m.group(1)} }}}} has no value; known: {sorted(values)}")
        return str(values[m.group(1)])

    return _PLACEHOLDER.sub(sub, text)


def load_template(kind: str, cards_dir: Path | None = None) -> str:
    """The text of the ``<kind>.md`` card template: the packaged one, or the one in ``cards_dir``.

    Raises:
        CardError: no such template.
    """
    template = (Path(cards_dir) if cards_dir is not None
                else importlib.resources.files("umibridge") / CARDS_DIR) / f"{kind}.md"
    if not template.is_file():
        raise CardError(f"no card template {template}")
    return template.read_text(encoding="utf-8")


def render_card(kind: str, root: str | Path, *, command: str, repo_id: str, extra: dict[str, Any] | None = None,
                cards_dir: Path | None = None) -> str:
    """Render the ``<kind>.md`` card template for the dataset at ``root`` (LeRobot datasets; other
    kinds, e.g. feature shards, pass their own values in ``extra`` and need no info.json).

    Args:
        kind: the template's name (``hifi_umi``, ``egodex``, ...).
        root: the dataset folder.
        command: the command line that built the dataset (shown on the card).
        repo_id: the dataset's Hub id.
        extra: more placeholder values; they override the computed ones.
        cards_dir: a folder of templates to use instead of the packaged ones.
    """
    root = Path(root)
    template = load_template(kind, cards_dir)
    values: dict[str, Any] = {"repo_id": repo_id, "kind": kind, "command": command, "license": "other"}
    if (root / "meta" / "info.json").is_file():
        values.update(card_values(root, command=command, repo_id=repo_id, kind=kind))
    values.update(extra or {})
    return render_template(template, values)
