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
    assert plan["total_bytes"] == sum((dataset / f).stat().st_size for f in on_disk)
    assert plan["kind"] == "lerobot_dataset" and plan["tag"] == "v3.0"
    assert plan["card"] == (dataset / "README.md").read_text()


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
    assert names == ["init", "create_repo", "upload_large_folder", "create_tag"]
    up = calls[2][2]
    assert up["folder_path"] == str(dataset.resolve()) and up["repo_type"] == "dataset"
    assert "images/**" in up["ignore_patterns"]
    out = capsys.readouterr()
    assert "hf_secret_value" not in out.out + out.err
