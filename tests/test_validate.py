"""``umibridge validate`` catches damaged datasets by name."""

from __future__ import annotations

import json
import shutil

import pytest
from test_convert_world import write_umi_session  # noqa: I001

from umibridge.converters import convert_source
from umibridge.converters.validate import main, validate_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("validate")
    write_umi_session(root / "raw/wipe/s001", (24, 30))
    out = root / "ds"
    convert_source("hifi_umi", root / "raw", out, resolution="64x64", vcodec="h264")
    return out


def codes(path):
    return {f.code for f in validate_dataset(path)}


def test_clean_dataset_passes(dataset, capsys):
    assert main([str(dataset)]) == 0
    assert "OK" in capsys.readouterr().out


def test_totals_mismatch(dataset, tmp_path):
    d = shutil.copytree(dataset, tmp_path / "d")
    info = json.loads((d / "meta/info.json").read_text())
    info["total_episodes"] = 3
    (d / "meta/info.json").write_text(json.dumps(info))
    assert "episode_count_mismatch" in codes(d)
    assert main([str(d)]) == 1


def test_missing_rows_and_truncated_video(dataset, tmp_path):
    import pyarrow.parquet as pq

    d = shutil.copytree(dataset, tmp_path / "d")
    p = next((d / "data").rglob("*.parquet"))
    t = pq.read_table(p)
    pq.write_table(t.slice(0, t.num_rows - 2), p)
    mp4 = next((d / "videos/observation.images.head").rglob("*.mp4"))
    mp4.write_bytes(mp4.read_bytes()[:-2000])
    found = codes(d)
    assert "frame_count_mismatch" in found
    assert found & {"video_frame_count_mismatch", "video_undecodable"}


def test_not_a_dataset(tmp_path):
    assert codes(tmp_path) == {"missing_info"}
