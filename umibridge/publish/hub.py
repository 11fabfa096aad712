"""The publish stage: what would be uploaded (the plan), the upload itself, and :func:`run` over both."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

from huggingface_hub import CommitOperationAdd, HfApi
from huggingface_hub.utils import DEFAULT_IGNORE_PATTERNS, filter_repo_objects

from umibridge.cards import DEFAULT_LICENSE, publish_card
from umibridge.converters.validate import validate_dataset
from umibridge.publish.config_publish import PublishConfig

# Never uploaded: LeRobot's temporary PNGs, our crash leftovers and staging state, datatrove's executor
# logs/completions/stats (``logs/``, a feature cache's), and local bookkeeping: every hidden file or
# folder at any depth (``.hashes/`` video-hash memos, ``.staging/``, ``.<name>.lock``) and lock files.
# huggingface_hub matches these with fnmatch, where ``*`` and ``**`` alike also match ``/``: "*/x/**"
# covers every depth but the top, hence the separate top-level forms.
IGNORE_PATTERNS = ["images/**", "*.partial", "*.partial/**", ".staging/**", "*/.staging/**", "__pycache__/**",
                   "*/__pycache__/**", "logs/**", ".*", "*/.*", "*.lock"]
TEXT_SUFFIXES = (".md", ".json", ".jsonl", ".txt", ".yaml", ".yml", ".csv")
"""Files checked for local absolute paths (and uploaded rewritten when they hold one); binaries are sent as they are."""
LOCAL = "<local>"
"""What a local absolute path's folders become in an uploaded file: ``/home/me/raw/egodex`` -> ``<local>/egodex``."""
# An absolute path: a "/" that starts a token (not inside a word, a URL, a relative path or "<local>/x").
_ABS_PATH = re.compile(r"(?<![\w.~:/<>$*)\]}-])/[\w.@+~-]+(?:/[\w.@+~-]*)*")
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


def scrub_paths(text: str) -> str:
    """``text`` with each local absolute path cut to ``<local>/<its last name>`` (the command lines in cards
    and ``build.json`` name the machine's folders; a published file must not).
    """
    def cut(m: re.Match) -> str:
        name = [part for part in m.group(0).split("/") if part]
        return f"{LOCAL}/{name[-1]}" if name else LOCAL

    return _ABS_PATH.sub(cut, text)


def _published_text(root: Path, rel: str, repo_id: str, license: str) -> str | None:
    """The text ``rel`` is uploaded with when it differs from the file (None: uploaded as it is).

    ``README.md`` is the card as published (:func:`umibridge.cards.publish_card`: license, the target
    repo id as its title); every text file loses its local absolute paths (:func:`scrub_paths`).
    """
    path = root / rel
    if not rel.endswith(TEXT_SUFFIXES):
        return None
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        return None
    new = text
    if rel == "README.md":
        build = root / "meta" / "umibridge" / "build.json"
        try:
            old_id = json.loads(build.read_text()).get("repo_id") if build.is_file() else None
        except ValueError:
            old_id = None
        new = publish_card(new, repo_id, license, old_repo_id=old_id)
        new = new.replace("<this folder or hub repo id>", repo_id)  # the feature card's reading example
    new = scrub_paths(new)
    return None if new == text else new


def plan(path: str | Path, repo_id: str, license: str = DEFAULT_LICENSE) -> dict[str, Any]:
    """What would be uploaded: kind, files with sizes, total, and the card; raises :class:`NotPublishable`.

    ``rewritten`` lists the files uploaded with other bytes than on disk (the card, files that named local
    absolute paths); their ``bytes`` are the uploaded ones. ``card`` is the card as published.
    """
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
    files, rewritten = [], {}
    for rel in _uploaded_files(root):
        text = _published_text(root, rel, repo_id, license)
        if text is not None:
            rewritten[rel] = text
        files.append({"path": rel, "bytes": len(text.encode()) if text is not None else (root / rel).stat().st_size})
    card = rewritten.get("README.md")
    if card is None and (root / "README.md").is_file():
        card = (root / "README.md").read_text(encoding="utf-8")
    return {
        "repo_id": repo_id, "repo_type": "dataset", "kind": kind, "folder": str(root.resolve()),
        "files": files, "n_files": len(files), "total_bytes": sum(f["bytes"] for f in files),
        "ignore_patterns": IGNORE_PATTERNS, "tag": LEROBOT_TAG if kind == "lerobot_dataset" else None,
        "license": license, "rewritten": sorted(rewritten), "card": card,
        "_texts": rewritten,  # not printed (run's callers drop it): the rewritten files' uploaded text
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
    texts = p.get("_texts") or {}
    api.upload_large_folder(repo_id=p["repo_id"], folder_path=p["folder"], repo_type="dataset", revision=revision,
                            # a new list (upload_large_folder appends its defaults to it); the rewritten files
                            # go up in the commit below, with their published text
                            ignore_patterns=[*IGNORE_PATTERNS, *texts], private=private, **kwargs)
    if texts:
        api.create_commit(p["repo_id"], repo_type="dataset", revision=revision,
                          operations=[CommitOperationAdd(path_in_repo=rel, path_or_fileobj=text.encode())
                                      for rel, text in sorted(texts.items())],
                          commit_message="umibridge publish: card and metadata without local paths")
    if p["tag"]:
        api.create_tag(p["repo_id"], tag=p["tag"], repo_type="dataset", revision=revision, exist_ok=True)


def run(cfg: PublishConfig) -> dict[str, Any]:
    """Plan the upload of ``cfg.path`` and, unless ``cfg.dry_run``, run it; returns the plan.

    Raises:
        NotPublishable: not a finalized, valid dataset or feature cache, or no ``HF_TOKEN``.
    """
    p = plan(cfg.path, cfg.repo_id, license=cfg.license)
    if not cfg.dry_run:
        upload(p, private=cfg.private, revision=cfg.revision, num_workers=cfg.num_workers)
    p.pop("_texts", None)
    return p
