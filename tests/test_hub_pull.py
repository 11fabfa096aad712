"""A feature cache through a faked Hub: ``umibridge publish`` uploads it, ``umibridge features pull`` brings it
back (or lists it with ``--dry-run``), and ``train-policy --data.features ORG/NAME`` reads it (no network)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from huggingface_hub.hf_api import RepoFile, RepoFolder
from huggingface_hub.utils import filter_repo_objects
from test_cli_help import SOURCE, _flag_help, _run_help, _squeeze, field_docstrings

from umibridge import cli
from umibridge.features.pull import PullConfig
from umibridge.features.store import FeatureStore


class FakeHub:
    """Stands in for the Hub: a folder per dataset repo, written by the upload calls, read by the download ones."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.downloads: list[dict] = []

    def repo(self, repo_id: str) -> Path:
        return self.root / repo_id.replace("/", "--")

    # ---- HfApi ----------------------------------------------------------------------------------
    def api(self, token=None):
        hub = self

        class Api:
            def create_repo(self, repo_id, **kw):
                hub.repo(repo_id).mkdir(parents=True, exist_ok=True)

            def upload_large_folder(self, repo_id, folder_path, ignore_patterns, **kw):
                folder = Path(folder_path)
                rels = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
                from huggingface_hub.utils import DEFAULT_IGNORE_PATTERNS

                for rel in filter_repo_objects(rels, ignore_patterns=[*ignore_patterns, *DEFAULT_IGNORE_PATTERNS]):
                    (hub.repo(repo_id) / rel).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(folder / rel, hub.repo(repo_id) / rel)

            def create_commit(self, repo_id, operations, **kw):
                for op in operations:
                    (hub.repo(repo_id) / op.path_in_repo).parent.mkdir(parents=True, exist_ok=True)
                    (hub.repo(repo_id) / op.path_in_repo).write_bytes(op.path_or_fileobj)

            def create_tag(self, *a, **kw):
                pass

            def list_repo_tree(self, repo_id, recursive, revision, repo_type):
                assert recursive and repo_type == "dataset"
                root = hub.repo(repo_id)
                if not root.is_dir():
                    from huggingface_hub.errors import RepositoryNotFoundError

                    raise RepositoryNotFoundError(f"404 {repo_id}", response=None)
                for p in sorted(root.rglob("*")):
                    rel = p.relative_to(root).as_posix()
                    yield (RepoFile(path=rel, size=p.stat().st_size, oid="0" * 40) if p.is_file()
                           else RepoFolder(path=rel, oid="0" * 40))

        return Api()

    # ---- snapshot_download ------------------------------------------------------------------------
    def snapshot_download(self, repo_id, *, repo_type, allow_patterns=None, cache_dir=None, local_files_only=False,
                          revision=None, local_dir=None, **kw):
        self.downloads.append({"repo_id": repo_id, "allow_patterns": allow_patterns, "local_dir": local_dir,
                               "local_files_only": local_files_only})
        assert repo_type == "dataset"
        src = self.repo(repo_id)
        dest = Path(local_dir) if local_dir is not None else self.root.parent / "hf_cache" / repo_id.replace("/", "--")
        if local_files_only:
            if not dest.is_dir():
                from huggingface_hub.errors import LocalEntryNotFoundError

                raise LocalEntryNotFoundError("not in the cache and outgoing traffic has been disabled")
            return str(dest)
        rels = sorted(p.relative_to(src).as_posix() for p in src.rglob("*") if p.is_file())
        for rel in filter_repo_objects(rels, allow_patterns=allow_patterns):
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src / rel, dest / rel)
        (dest / ".cache/huggingface").mkdir(parents=True, exist_ok=True)  # as local_dir downloads leave
        (dest / ".cache/huggingface/marker").write_text("x")
        return str(dest)


@pytest.fixture
def hub(tmp_path, monkeypatch) -> FakeHub:
    fake = FakeHub(tmp_path / "hub")
    monkeypatch.setattr("umibridge.publish.hub.HfApi", fake.api)
    monkeypatch.setattr("umibridge.features.pull.HfApi", fake.api)
    monkeypatch.setattr("umibridge.features.pull.snapshot_download", fake.snapshot_download)
    monkeypatch.setattr("umibridge.features.store.snapshot_download", fake.snapshot_download)
    monkeypatch.setenv("HF_TOKEN", "hf_test")
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    # huggingface_hub reads HF_HUB_OFFLINE once, at import (CI exports it): the fake hub stands in for the network
    monkeypatch.setattr("umibridge.features.pull.constants.HF_HUB_OFFLINE", False)
    return fake


def _publish(folder: Path, repo_id: str, *flags: str) -> None:
    assert cli.main(["publish", str(folder), "--repo-id", repo_id, *flags]) == 0


def _pull(capsys, *args: str) -> dict:
    capsys.readouterr()
    rc = cli.main(["features", "pull", *args])
    out = capsys.readouterr()
    assert rc == 0, out.err
    return json.loads(out.out)


def test_published_cache_has_no_logs_bookkeeping_or_local_paths(tiny_features, hub, tmp_path):
    assert (tiny_features / "logs").is_dir() and (tiny_features / ".hashes").is_dir()  # what extraction leaves
    _publish(tiny_features, "org/feats", "--license", "CC-BY-4.0")
    remote = hub.repo("org/feats")
    sent = sorted(p.relative_to(remote).as_posix() for p in remote.rglob("*") if p.is_file())
    assert not [r for r in sent if r.startswith(("logs/", ".")) or "/." in r], sent
    assert "feature_store.json" in sent and any(r.endswith(".safetensors") for r in sent)
    local_roots = {str(tiny_features), str(tiny_features.resolve()), str(tmp_path), str(Path.home())}
    for rel in sent:
        data = (remote / rel).read_bytes()
        assert not [r for r in local_roots if r.encode() in data], rel
        assert b"/tmp/" not in data, rel
    card = (remote / "README.md").read_text()
    assert card.startswith("---\nlicense: cc-by-4.0\n")
    assert "\n# org/feats: DINOv2 feature cache" in card and 'FeatureStore.open("org/feats"' in card
    assert (tiny_features / "README.md").read_text() != card  # the local card is left as it is


def test_pull_dry_run_lists_files_and_sizes_and_downloads_nothing(tiny_features, hub, capsys):
    _publish(tiny_features, "org/feats")
    remote = hub.repo("org/feats")
    figures = _pull(capsys, "--repo-id", "org/feats", "--dry-run")
    expected = sorted(p.relative_to(remote).as_posix() for p in remote.rglob("*") if p.is_file())
    assert [f["path"] for f in figures["files"]] == expected
    assert figures["total_bytes"] == sum((remote / f).stat().st_size for f in expected) > 0
    assert figures["n_files"] == len(expected) and figures["dry_run"] is True
    assert hub.downloads == []
    some = _pull(capsys, "--repo-id", "org/feats", "--dry-run", "--include", "[hifi_umi/*]")
    assert {f["path"].split("/")[0] for f in some["files"]} == {"feature_store.json", "README.md", "hifi_umi"}
    assert hub.downloads == []


def test_pull_downloads_into_out_and_the_store_reads_it(tiny_features, hub, tmp_path, capsys):
    _publish(tiny_features, "org/feats")
    out = tmp_path / "pulled"
    figures = _pull(capsys, "--repo-id", "org/feats", "--out", str(out), "--revision", "main")
    assert hub.downloads[-1]["local_dir"] == out and figures["local"] == str(out)
    assert ".cache/huggingface/marker" not in {f["path"] for f in figures["files"]}
    store, local = FeatureStore.open(out), FeatureStore.open(tiny_features)
    assert store.fingerprint() == local.fingerprint() and store.verify() == []
    assert figures["datasets"] == local.datasets()
    ep = local.episodes("hifi_umi", "head")[0]
    np.testing.assert_array_equal(store.get("hifi_umi", "head", ep), local.get("hifi_umi", "head", ep))


def test_pull_offline_reads_the_cache_only(tiny_features, hub, tmp_path, capsys):
    _publish(tiny_features, "org/feats")
    rc = cli.main(["features", "pull", "--repo-id", "org/feats", "--offline", "--dry-run"])
    err = capsys.readouterr().err
    assert rc == 2 and "offline" in err and "Traceback" not in err
    _pull(capsys, "--repo-id", "org/feats")  # into the (fake) HF cache
    figures = _pull(capsys, "--repo-id", "org/feats", "--offline", "--dry-run")
    assert hub.downloads[-1]["local_files_only"] is True
    assert "feature_store.json" in {f["path"] for f in figures["files"]}


def test_pull_refuses_what_is_no_feature_cache(hub, tmp_path, capsys):
    (hub.repo("org/other") / "data").mkdir(parents=True)
    (hub.repo("org/other") / "data/x.parquet").write_bytes(b"x")
    for args in (["--dry-run"], ["--out", str(tmp_path / "o")]):
        rc = cli.main(["features", "pull", "--repo-id", "org/other", *args])
        err = capsys.readouterr().err
        assert rc == 2 and "feature_store.json" in err and "Traceback" not in err, err
    rc = cli.main(["features", "pull", "--repo-id", "org/missing", "--dry-run"])
    assert rc == 2 and "org/missing" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["features", "pull", "--repo-id", "./not/an/id"])


def test_features_pull_help_shows_each_field_docstring():
    rc, text, parsed = _run_help(["features", "pull"])
    assert rc == 0 and parsed == [PullConfig]
    assert [line for line in text.splitlines() if SOURCE.search(line)] == []
    for name, doc in field_docstrings(PullConfig).items():
        shown = _flag_help(text, name)
        assert shown is not None and _squeeze(shown).startswith(_squeeze(doc)), name
    rc, text, _ = _run_help(["features"])
    assert rc == 0 and "umibridge features pull --help" in text and "--datasets" in text


def test_train_policy_reads_features_from_a_hub_repo(policy_world, hub, tmp_path, capsys):
    from test_trainer_hardening import policy_argv, run_cli

    from umibridge.io import read_json
    from umibridge.policy.data import MixtureConfig

    _publish(policy_world["features"], "org/wrist-feats")
    cfg = MixtureConfig(datasets=policy_world["datasets"], features="org/wrist-feats", filter=policy_world["filter"])
    assert cfg.features.is_dir() and FeatureStore(cfg.features).fingerprint() == \
        FeatureStore(policy_world["features"]).fingerprint()
    assert set(hub.downloads[-1]["allow_patterns"]) >= {"hifi_umi/left_wrist/*", "marvin/right_wrist/*"}
    out = tmp_path / "run"
    rc, err = run_cli(policy_argv(policy_world, out, **{"data.features": "org/wrist-feats",
                                                         "regularizer.enabled": "false", "steps": 1}), capsys)
    assert rc == 0, err
    assert read_json(out / "summary.json")["config"]["data"]["features"] == str(cfg.features)
