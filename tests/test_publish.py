"""Publishing offline: the dry-run plan, the rendered card, and the upload call on a monkeypatched HfApi."""

from __future__ import annotations

import json

import pytest
from test_convert_world import write_umi_session  # noqa: I001

from umibridge import converters, publish
from umibridge.cards import CardError, render_card
from umibridge.converters import make_config
from umibridge.publish.cli import main as publish_main


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("publish")
    write_umi_session(root / "raw/wipe/s001", (24,))
    out = root / "hifi_umi"
    converters.run(make_config("hifi_umi", root / "raw", out, resolution="64x64", vcodec="h264", repo_id="me/umi-test"))
    return out


def test_card_has_schema_conventions_and_rebuild_command(dataset):
    card = (dataset / "README.md").read_text()
    assert "| `observation.state` | float32 | (20,) |" in card
    assert "FIRST TWO ROWS" in card and "LEFT first" in card
    assert "umibridge convert hifi-umi --src" in card and "--resolution 64x64" in card and "--vcodec h264" in card
    assert "license: other" in card and "me/umi-test" in card
    assert "{{" not in card


def test_render_any_kind_and_unknown_placeholder(tmp_path, dataset):
    (tmp_path / "feature_shards.md").write_text("# {{ repo_id }} {{ kind }} {{ n_shards }}\n")
    text = render_card("feature_shards", tmp_path, command="x", repo_id="a/b", extra={"n_shards": 3},
                       cards_dir=tmp_path)
    assert text == "# a/b feature_shards 3\n"
    (tmp_path / "bad.md").write_text("{{ nope }}")
    with pytest.raises(CardError):
        render_card("bad", dataset, command="x", repo_id="a/b", cards_dir=tmp_path)


def test_dry_run_prints_exact_plan(dataset, capsys):
    assert publish_main([str(dataset), "--repo-id", "me/umi-test", "--dry-run"]) == 0
    plan = json.loads(capsys.readouterr().out)
    on_disk = sorted(p.relative_to(dataset).as_posix() for p in dataset.rglob("*") if p.is_file())
    assert [f["path"] for f in plan["files"]] == on_disk
    # the card and build.json go up without the local paths of their command line: their sizes are the uploaded ones
    assert plan["rewritten"] == ["README.md", "meta/umibridge/build.json"]
    assert plan["total_bytes"] == sum((dataset / f).stat().st_size for f in on_disk if f not in plan["rewritten"]) + \
        sum(f["bytes"] for f in plan["files"] if f["path"] in plan["rewritten"])
    assert plan["kind"] == "lerobot_dataset" and plan["tag"] == "v3.0" and plan["license"] == "other"
    local_card = (dataset / "README.md").read_text()
    local_card = local_card.replace(str(dataset.parent / "raw"), "<local>/raw")
    local_card = local_card.replace(str(dataset), "<local>/hifi_umi")
    assert plan["card"] == local_card
    assert "_texts" not in plan


def test_plan_leaves_out_what_the_upload_ignores_at_every_depth(tmp_path, dataset):
    import shutil

    root = tmp_path / "with_leftovers"
    shutil.copytree(dataset, root)
    published = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    leftovers = ["images/observation.images.head/frame_0.png", "__pycache__/a.pyc", "meta/__pycache__/b.pyc",
                 ".staging/unit.json", "data/.staging/unit.json", ".git/HEAD", ".cache/huggingface/upload/a.metadata"]
    for rel in leftovers:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text("x")
    assert [f["path"] for f in publish.plan(root, "me/x")["files"]] == published


def test_refuses_invalid_or_unfinished_folders(tmp_path, dataset, capsys):
    assert publish_main([str(tmp_path), "--repo-id", "me/x", "--dry-run"]) == 1
    broken = tmp_path / "broken"
    import shutil

    shutil.copytree(dataset, broken)
    info = json.loads((broken / "meta/info.json").read_text())
    info["total_frames"] += 1
    (broken / "meta/info.json").write_text(json.dumps(info))
    assert publish_main([str(broken), "--repo-id", "me/x", "--dry-run"]) == 1
    assert "frame_count_mismatch" in capsys.readouterr().err


def test_upload_uses_large_folder_with_env_token_only(dataset, monkeypatch, capsys):
    calls = []

    class RecordingHfApi:
        def __init__(self, token=None):
            calls.append(("init", token))

        def __getattr__(self, name):
            return lambda *a, **k: calls.append((name, a, k))

    monkeypatch.setattr("umibridge.publish.hub.HfApi", RecordingHfApi)
    monkeypatch.delenv("HF_TOKEN", raising=False)
    assert publish_main([str(dataset), "--repo-id", "me/umi-test"]) == 1
    assert calls == []
    monkeypatch.setenv("HF_TOKEN", "hf_secret_value")
    assert publish_main([str(dataset), "--repo-id", "me/umi-test"]) == 0
    names = [c[0] for c in calls]
    assert names == ["init", "create_repo", "upload_large_folder", "create_commit", "create_tag"]
    up = calls[2][2]
    assert up["folder_path"] == str(dataset.resolve()) and up["repo_type"] == "dataset"
    assert "images/**" in up["ignore_patterns"]
    # the rewritten files are left out of the folder upload and committed with their published text
    assert {"README.md", "meta/umibridge/build.json"} <= set(up["ignore_patterns"])
    commit = calls[3][2]
    assert [op.path_in_repo for op in commit["operations"]] == ["README.md", "meta/umibridge/build.json"]
    out = capsys.readouterr()
    assert "hf_secret_value" not in out.out + out.err


def _uploaded(calls) -> dict[str, bytes]:
    """Every file a recorded publish sent: the folder upload (its ignore patterns applied) and the commit."""
    from pathlib import Path

    from huggingface_hub.utils import DEFAULT_IGNORE_PATTERNS, filter_repo_objects

    sent: dict[str, bytes] = {}
    for name, _, kw in calls:
        if name == "upload_large_folder":
            folder = Path(kw["folder_path"])
            rels = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
            for rel in filter_repo_objects(rels, ignore_patterns=[*kw["ignore_patterns"], *DEFAULT_IGNORE_PATTERNS]):
                sent[rel] = (folder / rel).read_bytes()
        elif name == "create_commit":
            sent.update({op.path_in_repo: op.path_or_fileobj for op in kw["operations"]})
    return sent


@pytest.fixture
def recorded(monkeypatch):
    calls = []

    class RecordingHfApi:
        def __init__(self, token=None):
            pass

        def __getattr__(self, name):
            return lambda *a, **k: calls.append((name, a, k))

    monkeypatch.setattr("umibridge.publish.hub.HfApi", RecordingHfApi)
    monkeypatch.setenv("HF_TOKEN", "hf_test")
    return calls


def test_published_files_hold_no_local_path_and_no_bookkeeping(tmp_path, dataset, recorded):
    import shutil
    from pathlib import Path

    root = tmp_path / "ds"
    shutil.copytree(dataset, root)
    for rel in (".hashes/hifi_umi.head.json", "meta/.lock", "logs/datatrove-x/logs/task_00000.log", "run.lock"):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(str(root))
    assert publish_main([str(root), "--repo-id", "org/umi", "--license", "Apache-2.0"]) == 0
    sent = _uploaded(recorded)
    assert "data/chunk-000/file-000.parquet" in sent and "meta/umibridge/build.json" in sent
    assert not [r for r in sent if r.startswith(("logs/", ".")) or "/." in r or r.endswith(".lock")], sorted(sent)
    machine = {str(tmp_path), str(tmp_path.resolve()), str(dataset), str(Path.home()), str(Path.cwd())}
    for rel, data in sent.items():
        assert not [m for m in machine if m.encode() in data], rel
        assert b"/tmp/" not in data, rel
    card = sent["README.md"].decode()
    assert "\nlicense: apache-2.0\n" in card and "license: other" not in card and "**License:** `apache-2.0`" in card
    assert "\n# org/umi: HiFi-UMI" in card and "# me/umi-test" not in card  # the target repo id, not convert's
    assert "--src <local>/raw --out <local>/hifi_umi" in card
    build = json.loads(sent["meta/umibridge/build.json"])
    assert build["command"].startswith("umibridge convert hifi-umi --src <local>/raw --out <local>/hifi_umi")
    assert (root / "README.md").read_text() == (dataset / "README.md").read_text()  # nothing local is changed


def test_license_is_an_spdx_id(dataset, capsys):
    assert publish_main([str(dataset), "--repo-id", "me/x", "--dry-run", "--license", "CC-BY-NC-4.0"]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert plan["license"] == "cc-by-nc-4.0" and plan["card"].startswith("---\nlicense: cc-by-nc-4.0\n")
    with pytest.raises(SystemExit) as e:
        publish_main([str(dataset), "--repo-id", "me/x", "--dry-run", "--license", "cc-by-4"])
    assert e.value.code == 2 and "did you mean 'cc-by-4.0'" in capsys.readouterr().err


def test_publish_card_sets_license_and_title():
    from umibridge.cards import publish_card

    plain = publish_card("# DINOv2 feature cache (umibridge)\n\ntext\n", "org/f", "mit")
    assert plain == "---\nlicense: mit\n---\n\n# org/f: DINOv2 feature cache (umibridge)\n\ntext\n"
    yaml_card = "---\nlicense: other\ntags:\n- a\n---\n\n# umibridge/egodex: EgoDex\n**License:** `other`\n"
    assert publish_card(yaml_card, "org/e", "cc-by-4.0", old_repo_id="umibridge/egodex") == (
        "---\nlicense: cc-by-4.0\ntags:\n- a\n---\n\n# org/e: EgoDex\n**License:** `cc-by-4.0`\n")
    assert publish_card("---\ntags:\n- a\n---\n# t\n", "o/n", "mit") == "---\nlicense: mit\ntags:\n- a\n---\n# o/n: t\n"
