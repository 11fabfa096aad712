"""The streaming unit merge produces what LeRobot's ``aggregate_datasets`` produces, and stays mergeable by it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from umibridge.converters import open_dataset
from umibridge.converters.merge import MergeError, merge_datasets
from umibridge.converters.validate import validate_dataset


def _units(tiny_datasets, source: str) -> list[Path]:
    staging = tiny_datasets["datasets"].with_name(tiny_datasets["datasets"].name + ".staging")
    return sorted(p for p in (staging / source / "units").glob("*/dataset") if p.is_dir())


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def _frames(mp4: Path) -> list[tuple[int, bytes]]:
    import av

    with av.open(str(mp4)) as c:
        return [(f.pts, f.to_ndarray(format="rgb24").tobytes()) for f in c.decode(video=0)]


def _assert_same_dataset(a: Path, b: Path) -> None:
    import pyarrow.parquet as pq

    assert _files(a) == _files(b)
    assert json.loads((a / "meta/info.json").read_text()) == json.loads((b / "meta/info.json").read_text())
    sa, sb = (json.loads((p / "meta/stats.json").read_text()) for p in (a, b))
    assert sa.keys() == sb.keys()
    for key in sa:
        for stat in sa[key]:
            np.testing.assert_allclose(sa[key][stat], sb[key][stat], rtol=1e-12, atol=1e-12, err_msg=f"{key}/{stat}")
    for name in _files(a):
        if name.endswith(".parquet"):  # same values; column types may differ (aggregate round-trips via pandas)
            assert pq.read_table(a / name).to_pylist() == pq.read_table(b / name).to_pylist(), name
        elif name.endswith(".mp4"):
            assert _frames(a / name) == _frames(b / name), name


@pytest.mark.parametrize("video_mb", [None, 0.004])  # 0.004 MB: a new mp4 every unit or two (rotation path)
def test_merge_equals_aggregate_datasets(tiny_datasets, tmp_path, video_mb):
    from lerobot.datasets.aggregate import aggregate_datasets

    units = _units(tiny_datasets, "hifi_umi")
    assert len(units) >= 3
    merge_datasets(units, tmp_path / "mine", "umibridge/merged", video_files_size_in_mb=video_mb)
    aggregate_datasets([f"umibridge/u{i}" for i in range(len(units))], "umibridge/merged", roots=units,
                       aggr_root=tmp_path / "lerobot", video_files_size_in_mb=video_mb)
    _assert_same_dataset(tmp_path / "mine", tmp_path / "lerobot")
    assert validate_dataset(tmp_path / "mine") == []
    if video_mb is not None:  # several files per camera decode in parallel; a broken one is named alone
        head = sorted((tmp_path / "mine/videos/observation.images.head").rglob("*.mp4"))
        assert len(head) > 1
        head[1].write_bytes(head[1].read_bytes()[:200])
        findings = validate_dataset(tmp_path / "mine")
        assert [(x.code, x.detail.split(":")[0]) for x in findings] == [
            ("video_undecodable", str(head[1].relative_to(tmp_path / "mine")))]


def test_merge_equals_aggregate_datasets_with_different_encoder_info(tiny_datasets, tmp_path):
    """Units that disagree on an encoder key still merge; the key becomes null, as LeRobot 0.7 merges it."""
    from lerobot.datasets.aggregate import aggregate_datasets

    units = [shutil.copytree(u, tmp_path / f"u{i}") for i, u in enumerate(_units(tiny_datasets, "hifi_umi")[:3])]
    info_path = units[1] / "meta/info.json"
    info = json.loads(info_path.read_text())
    camera = next(k for k, f in info["features"].items() if f["dtype"] == "video")
    info["features"][camera]["info"]["video.crf"] = 17  # as if this unit had been encoded with another crf
    info_path.write_text(json.dumps(info, indent=4))
    merge_datasets(units, tmp_path / "mine", "umibridge/merged")
    aggregate_datasets([f"umibridge/u{i}" for i in range(len(units))], "umibridge/merged", roots=units,
                       aggr_root=tmp_path / "lerobot")
    _assert_same_dataset(tmp_path / "mine", tmp_path / "lerobot")
    merged = json.loads((tmp_path / "mine/meta/info.json").read_text())["features"]
    assert merged[camera]["info"]["video.crf"] is None
    assert all(f["info"]["video.crf"] is not None for k, f in merged.items() if f["dtype"] == "video" and k != camera)


def test_merged_dataset_loads_and_remerges_with_lerobot(tiny_datasets, tmp_path):
    from lerobot.datasets.aggregate import aggregate_datasets

    ours = tiny_datasets["datasets"] / "marvin"  # written by merge_datasets through the pipeline
    if not ours.is_dir():
        pytest.skip("Marvin dataset absent (no kinematics config)")
    ds = open_dataset(ours)
    item = ds[len(ds) - 1]
    assert item["observation.images.left_wrist"].shape[0] == 3
    copy = shutil.copytree(ours, tmp_path / "copy")
    aggregate_datasets(["umibridge/a", "umibridge/b"], "umibridge/ab", roots=[ours, copy], aggr_root=tmp_path / "ab")
    both = open_dataset(tmp_path / "ab")
    assert both.num_episodes == 2 * ds.num_episodes and len(both) == 2 * len(ds)
    assert validate_dataset(tmp_path / "ab") == []


def test_merge_refuses_a_different_dataset_kind(tiny_datasets, tmp_path):
    mixed = _units(tiny_datasets, "hifi_umi")[:1] + _units(tiny_datasets, "egodex")[:1]
    with pytest.raises(MergeError, match="differs"):
        merge_datasets(mixed, tmp_path / "mixed", "umibridge/mixed")
