"""``umibridge features pull --repo-id ORG/NAME``: download a published feature cache from a hub.

The cache is what ``umibridge publish <features folder>`` uploaded (``feature_store.json``, the card, one
safetensors shard and manifest per dataset/camera/episode range). ``--dry-run`` lists the files that
would come, with their sizes, from the hub's tree listing (``HfApi.list_repo_tree``; offline: from the
cached snapshot) and downloads nothing. The download is ``huggingface_hub.snapshot_download``: into
``--out`` when given, else into the Hugging Face cache, where ``FeatureStore.open(repo_id)`` (and
``--features ORG/NAME`` of the stages) then finds it without the network. Every pulled shard is
sha256-checked against ``feature_store.json``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from huggingface_hub import HfApi, constants, snapshot_download
from huggingface_hub.hf_api import RepoFile
from huggingface_hub.utils import DEFAULT_IGNORE_PATTERNS, filter_repo_objects

from umibridge.config import ConfigError, InputError, is_hub_repo_id, one_line
from umibridge.features.cache import STORE_INDEX


class PullError(InputError):
    """The repo cannot be had (unknown, offline and not cached, network) or holds no feature cache."""


@dataclass
class PullConfig:
    """``umibridge features pull``: download a published feature cache."""

    repo_id: str = ""
    """the hub dataset repo of the cache, ``org/name`` (what ``umibridge publish`` uploaded)."""
    revision: str | None = None
    """branch, tag or commit to pull (None: the default branch)."""
    out: Path | None = None
    """folder to download into (None: the Hugging Face cache, where ``--features ORG/NAME`` finds it)."""
    include: list[str] = field(default_factory=list)
    """globs of the shards to pull (``hifi_umi/*``, ``marvin/left_wrist/*``); the index and the card always come.
    Empty: everything."""
    dry_run: bool = False
    """list the files that would be downloaded, with their sizes, and download nothing."""
    offline: bool = False
    """never touch the network: serve from the local Hugging Face cache only (also implied by ``HF_HUB_OFFLINE=1``)."""
    hf_cache_dir: str | None = None
    """Hugging Face cache folder (default: the HF default)."""

    def __post_init__(self) -> None:
        if not is_hub_repo_id(self.repo_id):
            raise ConfigError(f"--repo_id must be a hub dataset repo id org/name, got {self.repo_id!r}")
        if self.out is not None:
            self.out = Path(self.out)
            if self.out.exists() and not self.out.is_dir():
                raise ConfigError(f"--out {self.out} is not a folder")

    def allow_patterns(self) -> list[str] | None:
        """The ``allow_patterns`` of the download (None: every file)."""
        return [STORE_INDEX, "README.md", *self.include] if self.include else None

    def is_offline(self) -> bool:
        """``--offline`` or ``HF_HUB_OFFLINE=1``."""
        return self.offline or constants.HF_HUB_OFFLINE


def _local_files(root: Path) -> list[dict[str, Any]]:
    """Files of a downloaded folder with their sizes, less huggingface_hub's own ``.cache/huggingface/``."""
    on_disk = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    return [{"path": rel, "bytes": (root / rel).stat().st_size}
            for rel in filter_repo_objects(on_disk, ignore_patterns=DEFAULT_IGNORE_PATTERNS)]


def _download(cfg: PullConfig) -> Path:
    try:
        return Path(snapshot_download(cfg.repo_id, repo_type="dataset", revision=cfg.revision,
                                      allow_patterns=cfg.allow_patterns(), cache_dir=cfg.hf_cache_dir,
                                      local_dir=cfg.out, local_files_only=cfg.is_offline()))
    except Exception as e:  # LocalEntryNotFoundError, RepositoryNotFoundError, HTTP and network errors
        raise _hub_error(cfg, e) from None


def _hub_error(cfg: PullConfig, e: Exception) -> PullError:
    offline = " (offline: only the local Hugging Face cache is read)" if cfg.is_offline() else ""
    return PullError(f"--repo_id {cfg.repo_id}: the hub dataset repo could not be had{offline}: "
                     f"{type(e).__name__}: {one_line(e)[:300]}")


def listing(cfg: PullConfig) -> list[dict[str, Any]]:
    """``[{"path", "bytes"}]`` of the files a pull would download (sorted), without downloading.

    Online: the repo's tree at ``revision`` (``HfApi.list_repo_tree``, recursive; a shard's size is its
    file's, LFS or not). Offline: the cached snapshot's files.
    """
    if cfg.is_offline():
        cached = _local_files(_download(cfg))
        keep = set(filter_repo_objects([f["path"] for f in cached], allow_patterns=cfg.allow_patterns()))
        return [f for f in cached if f["path"] in keep]
    try:
        tree = HfApi().list_repo_tree(cfg.repo_id, recursive=True, revision=cfg.revision, repo_type="dataset")
        sizes = {f.path: int(f.size) for f in tree if isinstance(f, RepoFile)}
    except Exception as e:  # RepositoryNotFoundError, RevisionNotFoundError, HTTP and network errors
        raise _hub_error(cfg, e) from None
    return [{"path": rel, "bytes": sizes[rel]}
            for rel in sorted(filter_repo_objects(sizes, allow_patterns=cfg.allow_patterns()))]


def run(cfg: PullConfig) -> dict[str, Any]:
    """Pull (or, with ``dry_run``, list) the feature cache ``cfg.repo_id``; returns the figures.

    Returns:
        ``{"repo_id", "revision", "dry_run", "files": [{"path", "bytes"}], "n_files", "total_bytes"}`` plus,
        after a download, ``"local"`` (the folder) and ``"datasets"`` (the store's datasets).

    Raises:
        PullError: the repo cannot be had, holds no ``feature_store.json``, or a pulled shard fails its sha256.
    """
    from umibridge.features.store import FeatureStore, FeatureStoreError

    figures: dict[str, Any] = {"repo_id": cfg.repo_id, "revision": cfg.revision, "dry_run": cfg.dry_run}
    if cfg.dry_run:
        files = listing(cfg)
        if STORE_INDEX not in {f["path"] for f in files}:
            raise PullError(f"{cfg.repo_id} holds no {STORE_INDEX}: not a feature cache (publish one with "
                            "`umibridge publish <features folder>`)")
    else:
        local = _download(cfg)
        try:
            store = FeatureStore(local)
        except FeatureStoreError as e:
            raise PullError(f"{cfg.repo_id}: {e}") from None
        bad = store.verify()
        if bad:
            raise PullError(f"{cfg.repo_id}: pulled shards {bad[:5]} differ from {STORE_INDEX} (size or sha256); "
                            "pull again")
        files = _local_files(local)
        figures.update(local=str(local), datasets=store.datasets())
    figures.update(files=files, n_files=len(files), total_bytes=sum(f["bytes"] for f in files))
    return figures
