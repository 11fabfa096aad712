"""The publish stage: what would be uploaded (the plan), the upload itself, and :func:`run` over both."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from huggingface_hub import HfApi
from huggingface_hub.utils import DEFAULT_IGNORE_PATTERNS, filter_repo_objects

from umibridge.converters.validate import validate_dataset
from umibridge.publish.config_publish import PublishConfig

# Never uploaded: LeRobot's temporary PNGs, our crash leftovers and staging state. huggingface_hub
# matches these with fnmatch, where ``*`` and ``**`` alike also match ``/``: "*/x/**" covers every
# depth but the top, hence the separate top-level forms.
IGNORE_PATTERNS = ["images/**", "*.partial", "*.partial/**", ".staging/**", "*/.staging/**", "__pycache__/**",
                   "*/__pycache__/**"]
LEROBOT_TAG = "v3.0"  # LeRobot readers resolve their revision from this tag (docs/engineering.md, "Publishing")


class NotPublishable(RuntimeError):
    """The folder is not a finalized, valid dataset or feature cache (the message says why)."""


def _uploaded_files(root: Path) -> list[str]:
    """Paths under ``root`` (posix, relative) that ``upload_large_folder`` sends, sorted.

    Filtered by huggingface_hub's own matcher over :data:`IGNORE_PATTERNS` plus the defaults it
    adds (``.git/``, ``.cache/huggingface/``), so the plan cannot drift from the upload.
    """
    on_disk = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    return list(filter_repo_objects(on_disk, ignore_patterns=[*IGNORE_PATTERNS, *DEFAULT_IGNORE_PATTERNS]))


def plan(path: str | Path, repo_id: str) -> dict[str, Any]:
    """What would be uploaded: kind, files with sizes, total, and the card; raises :class:`NotPublishable`."""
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


def run(cfg: PublishConfig) -> dict[str, Any]:
    """Plan the upload of ``cfg.path`` and, unless ``cfg.dry_run``, run it; returns the plan.

    Raises:
        NotPublishable: not a finalized, valid dataset or feature cache, or no ``HF_TOKEN``.
    """
    p = plan(cfg.path, cfg.repo_id)
    if not cfg.dry_run:
        upload(p, private=cfg.private, revision=cfg.revision, num_workers=cfg.num_workers)
    return p
