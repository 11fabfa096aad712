"""FeatureStore.open on a hub repo id pulls only the requested shards (the Hub is faked, offline)."""

from __future__ import annotations

import fnmatch
import shutil
from pathlib import Path

import numpy as np
import pytest

from umibridge.features.store import FeatureStore, MissingShardError


def test_hub_pull_fetches_only_requested_shards(tiny_features, tmp_path, monkeypatch):
    calls = []

    def fake_snapshot_download(repo_id, repo_type, allow_patterns, cache_dir, local_files_only, revision):
        # Stands in for the Hub: copies the files of a local "remote" that match the patterns.
        calls.append({"repo_id": repo_id, "repo_type": repo_type, "allow_patterns": allow_patterns})
        dest = tmp_path / "hf_cache" / repo_id.replace("/", "--")
        for f in Path(tiny_features).rglob("*"):
            rel = f.relative_to(tiny_features).as_posix()
            if f.is_file() and (allow_patterns is None or any(fnmatch.fnmatch(rel, p) for p in allow_patterns)):
                (dest / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(f, dest / rel)
        return str(dest)

    monkeypatch.setattr("umibridge.features.store.snapshot_download", fake_snapshot_download)
    store = FeatureStore.open("org/umibridge-features", allow_patterns="hifi_umi/head/*", offline=True)
    assert calls[0]["repo_type"] == "dataset"
    assert set(calls[0]["allow_patterns"]) == {"feature_store.json", "README.md", "hifi_umi/head/*"}
    pulled = {p.relative_to(store.root).parts[0] for p in Path(store.root).rglob("*.safetensors")}
    assert pulled == {"hifi_umi"}

    local = FeatureStore.open(tiny_features)
    ep = local.episodes("hifi_umi", "head")[0]
    np.testing.assert_array_equal(store.get("hifi_umi", "head", ep), local.get("hifi_umi", "head", ep))
    np.testing.assert_array_equal(store.frame_indices("hifi_umi", "head", ep),
                                  local.frame_indices("hifi_umi", "head", ep))
    with pytest.raises(MissingShardError):
        store.get("egodex", "head", local.episodes("egodex", "head")[0])
