"""``umibridge publish <path> --repo-id ORG/NAME [--dry-run]``: push a finalized dataset or feature cache.

Only publishable folders go up (docs/engineering.md, "Publishing"):

* a LeRobot dataset (``meta/info.json``) that passes :func:`umibridge.converters.validate.validate_dataset`
  and carries its card (``README.md``, rendered by the converter); or
* a feature cache: a folder holding ``feature_store.json`` (written by ``umibridge features``).

The upload is ``huggingface_hub.HfApi.upload_large_folder`` (resumable, multi-worker). The
token comes from the environment only (``HF_TOKEN``); it never enters a config, a log or the
plan. ``--dry-run`` prints the exact plan as JSON (files, sizes, card) and touches nothing.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from umibridge.config import ConfigError, parse_config

# Never uploaded: LeRobot's temporary PNGs, our crash leftovers and staging state. huggingface_hub
# matches these with fnmatch, where ``*`` and ``**`` alike also match ``/``: "*/x/**" covers every
# depth but the top, hence the separate top-level forms.
IGNORE_PATTERNS = ["images/**", "*.partial", "*.partial/**", ".staging/**", "*/.staging/**", "__pycache__/**",
                   "*/__pycache__/**"]
LEROBOT_TAG = "v3.0"  # LeRobot readers resolve their revision from this tag (docs/engineering.md, "Publishing")


class NotPublishable(RuntimeError):
    """The folder is not a finalized, valid dataset or feature cache (the message says why)."""


@dataclass
class PublishConfig:
    """Options of ``umibridge publish``.

    Attributes:
        path: the dataset or feature-cache folder (also accepted as the first positional argument).
        repo_id: the Hub dataset repo, ``org/name``.
        dry_run: print the plan and stop.
        private: create the repo private.
        revision: branch to push to (None: the default branch).
        num_workers: upload workers of ``upload_large_folder`` (None: the library's default).
    """

    path: Path = Path(".")
    repo_id: str = ""
    dry_run: bool = False
    private: bool = False
    revision: str | None = None
    num_workers: int | None = None

    def __post_init__(self) -> None:
        if self.repo_id.count("/") != 1 or not all(self.repo_id.split("/")):
            raise ConfigError(f"--repo_id must look like org/name, got {self.repo_id!r}")


def _uploaded_files(root: Path) -> list[str]:
    """Paths under ``root`` (posix, relative) that ``upload_large_folder`` sends, sorted.

    Filtered by huggingface_hub's own matcher over :data:`IGNORE_PATTERNS` plus the defaults it
    adds (``.git/``, ``.cache/huggingface/``), so the plan cannot drift from the upload.
    """
    from huggingface_hub.utils import DEFAULT_IGNORE_PATTERNS, filter_repo_objects

    on_disk = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    return list(filter_repo_objects(on_disk, ignore_patterns=[*IGNORE_PATTERNS, *DEFAULT_IGNORE_PATTERNS]))


def plan(path: str | Path, repo_id: str) -> dict[str, Any]:
    """What would be uploaded: kind, files with sizes, total, and the card; raises :class:`NotPublishable`."""
    from umibridge.converters.validate import validate_dataset

    root = Path(path)
    if (root / "meta" / "info.json").is_file():
        kind = "lerobot_dataset"
        findings = validate_dataset(root)
        if findings:
            raise NotPublishable(f"{root} fails validation: " + "; ".join(map(str, findings[:5])))
        if not (root / "README.md").is_file():
            raise NotPublishable(f"{root} has no README.md card (convert writes one)")
    elif (root / "feature_store.json").is_file():
        kind = "feature_cache"
    else:
        raise NotPublishable(f"{root} is neither a LeRobot dataset (meta/info.json) nor a feature cache "
                             "(feature_store.json)")
    if list(root.rglob("*.partial")):
        raise NotPublishable(f"{root} holds *.partial leftovers of an unfinished write")
    files = [{"path": rel, "bytes": (root / rel).stat().st_size} for rel in _uploaded_files(root)]
    card = root / "README.md"
    return {
        "repo_id": repo_id, "repo_type": "dataset", "kind": kind, "folder": str(root.resolve()),
        "files": files, "n_files": len(files), "total_bytes": sum(f["bytes"] for f in files),
        "ignore_patterns": IGNORE_PATTERNS, "tag": LEROBOT_TAG if kind == "lerobot_dataset" else None,
        "card": card.read_text(encoding="utf-8") if card.is_file() else None,
    }


def upload(p: dict[str, Any], private: bool = False, revision: str | None = None,
           num_workers: int | None = None) -> None:
    """Create the repo and run the resumable large-folder upload of plan ``p`` (token: ``$HF_TOKEN``)."""
    from huggingface_hub import HfApi

    token = os.environ.get("HF_TOKEN")
    if not token:
        raise NotPublishable("HF_TOKEN is not set: export it (tokens are read from the environment only)")
    api = HfApi(token=token)
    api.create_repo(p["repo_id"], repo_type="dataset", private=private, exist_ok=True)
    if revision:
        api.create_branch(p["repo_id"], repo_type="dataset", branch=revision, exist_ok=True)
    kwargs = {"num_workers": num_workers} if num_workers else {}
    api.upload_large_folder(repo_id=p["repo_id"], folder_path=p["folder"], repo_type="dataset", revision=revision,
                            # a copy: upload_large_folder appends its defaults to the list it is given
                            ignore_patterns=list(IGNORE_PATTERNS), private=private, **kwargs)
    if p["tag"]:
        api.create_tag(p["repo_id"], tag=p["tag"], repo_type="dataset", revision=revision, exist_ok=True)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``umibridge publish``."""
    from umibridge.converters.validate import positional_first

    argv = positional_first(list(sys.argv[1:] if argv is None else argv), "path")
    cfg = parse_config(PublishConfig, argv, prog="umibridge publish")
    try:
        p = plan(cfg.path, cfg.repo_id)
        if cfg.dry_run:
            print(json.dumps(p, indent=2))
            return 0
        upload(p, private=cfg.private, revision=cfg.revision, num_workers=cfg.num_workers)
    except NotPublishable as e:
        print(f"umibridge publish: {e}", file=sys.stderr)
        return 1
    print(f"published {p['n_files']} files ({p['total_bytes']} bytes) to {p['repo_id']}")
    return 0
