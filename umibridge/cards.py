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


DEFAULT_LICENSE = "other"
"""The card's ``license:`` unless one is given: the sources' own terms apply (EgoDex's, a lab's recordings)."""

# The license ids the Hub accepts in a card's ``license:`` (its lower-case SPDX ids, plus ``other``/``unknown``).
HUB_LICENSES = frozenset("""
apache-2.0 mit openrail bigscience-openrail-m creativeml-openrail-m bigscience-bloom-rail-1.0 bigcode-openrail-m
afl-3.0 artistic-2.0 bsl-1.0 bsd bsd-2-clause bsd-3-clause bsd-3-clause-clear c-uda cc cc0-1.0 cc-by-2.0
cc-by-2.5 cc-by-3.0 cc-by-4.0 cc-by-sa-3.0 cc-by-sa-4.0 cc-by-nc-2.0 cc-by-nc-3.0 cc-by-nc-4.0 cc-by-nd-4.0
cc-by-nc-nd-3.0 cc-by-nc-nd-4.0 cc-by-nc-sa-2.0 cc-by-nc-sa-3.0 cc-by-nc-sa-4.0 cdla-sharing-1.0
cdla-permissive-1.0 cdla-permissive-2.0 wtfpl ecl-2.0 epl-1.0 epl-2.0 etalab-2.0 eupl-1.1 eupl-1.2 agpl-3.0 gfdl
gpl gpl-2.0 gpl-3.0 lgpl lgpl-2.1 lgpl-3.0 isc lppl-1.3c ms-pl mpl-2.0 odc-by odbl openrail++ osl-3.0 postgresql
ofl-1.1 ncsa unlicense zlib pddl lgpl-lr apple-ascl unknown other
""".split())


class CardError(ValueError):
    """A card template is missing or uses a placeholder that has no value."""


def check_license(license: str) -> str:
    """``license`` as the Hub writes it (lower case), or :class:`CardError` naming the closest known id.

    SPDX ids are case-insensitive (``CC-BY-NC-4.0`` is ``cc-by-nc-4.0``); the Hub lists them in lower case.
    """
    import difflib

    lid = str(license).strip().lower()
    if lid not in HUB_LICENSES:
        hint = difflib.get_close_matches(lid, sorted(HUB_LICENSES), n=1)
        raise CardError(f"license {license!r} is not an SPDX id the Hub knows"
                        + (f" (did you mean {hint[0]!r}?)" if hint else "") + "; use 'other' for custom terms")
    return lid


_FRONT_MATTER = re.compile(r"\A---\n(.*?\n)---\n", re.DOTALL)


def publish_card(text: str, repo_id: str, license: str, old_repo_id: str | None = None) -> str:
    """A card as published to ``repo_id``: YAML ``license:`` set, title ``# <repo_id>: ...``.

    The first ``# `` heading is the title: a convert-time name (``old_repo_id``, e.g. ``umibridge/hifi_umi``) at
    its start is replaced by ``repo_id``, any other title gets ``repo_id: `` in front. A card without YAML front
    matter (a feature cache's) gets one holding the license.
    """
    front = _FRONT_MATTER.match(text)
    head, body = (front.group(1), text[front.end():]) if front else ("", "\n" + text)
    was = re.search(r"^license:\s*(\S+)\s*$", head, re.MULTILINE)
    if was:
        head = f"{head[:was.start()]}license: {license}{head[was.end():]}"
        body = body.replace(f"**License:** `{was.group(1)}`", f"**License:** `{license}`")
    else:
        head = f"license: {license}\n{head}"

    def retitle(m: re.Match) -> str:
        title = m.group(1)
        for old in (old_repo_id, repo_id):
            if old and title.startswith(old):
                title = title[len(old):].lstrip(" :")
                break
        return f"# {repo_id}: {title}" if title else f"# {repo_id}"

    return f"---\n{head}---\n" + re.sub(r"^# (.*)$", retitle, body, count=1, flags=re.MULTILINE)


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


def card_values(root: Path, *, command: str, repo_id: str, kind: str,
                license: str = DEFAULT_LICENSE) -> dict[str, Any]:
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
                cards_dir: Path | None = None, license: str = DEFAULT_LICENSE) -> str:
    """Render the ``<kind>.md`` card template for the dataset at ``root`` (LeRobot datasets; other
    kinds, e.g. feature shards, pass their own values in ``extra`` and need no info.json).

    Args:
        kind: the template's name (``hifi_umi``, ``egodex``, ...).
        root: the dataset folder.
        command: the command line that built the dataset (shown on the card).
        repo_id: the dataset's Hub id.
        extra: more placeholder values; they override the computed ones.
        cards_dir: a folder of templates to use instead of the packaged ones.
        license: the card's license id (:func:`check_license`); ``umibridge publish --license`` sets it.
    """
    root = Path(root)
    template = load_template(kind, cards_dir)
    values: dict[str, Any] = {"repo_id": repo_id, "kind": kind, "command": command, "license": license}
    if (root / "meta" / "info.json").is_file():
        values.update(card_values(root, command=command, repo_id=repo_id, kind=kind, license=license))
    values.update(extra or {})
    return render_template(template, values)
