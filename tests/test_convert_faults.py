"""Fault tests: corrupted inputs give named rejections (the rest convert); SIGKILL + resume is lossless."""

from __future__ import annotations

import os
import random
import shutil
import signal
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_convert_world import KIN_CFG, write_egodex_clip, write_marvin_file, write_umi_session  # noqa: I001

from umibridge import converters
from umibridge.converters import ConvertExecutorConfig, make_config
from umibridge.converters.validate import validate_dataset
from umibridge.io import read_jsonl

RES = "64x64"


def strip_moov(path: Path) -> None:
    """Remove the top-level ``moov`` box (the mp4 index) in place."""
    data, out, i = path.read_bytes(), bytearray(), 0
    while i < len(data):
        size, kind = struct.unpack(">I4s", data[i: i + 8])
        size = size or len(data) - i
        if kind != b"moov":
            out += data[i: i + size]
        i += size
    path.write_bytes(bytes(out))


def rewrite_zip(path: Path, drop_prefix: str | None = None, replace: dict[str, bytes] | None = None) -> None:
    tmp = path.with_suffix(".tmp")
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(tmp, "w") as zout:
        for item in zin.infolist():
            if drop_prefix and item.filename.startswith(drop_prefix):
                continue
            zout.writestr(item, (replace or {}).get(item.filename, zin.read(item.filename)))
    os.replace(tmp, path)


def rejections(out: Path) -> dict[str, str]:
    return {r["episode_id"]: r["reason"] for r in read_jsonl(out / "exclusions.jsonl")}


def test_egodex_corruptions_are_named_and_the_rest_convert(tmp_path):
    d = tmp_path / "raw/part1/pour"
    for i in range(6):
        write_egodex_clip(d, i, seed=i)
    (d / "1.hdf5").write_bytes((d / "1.hdf5").read_bytes()[: (d / "1.hdf5").stat().st_size // 2])
    strip_moov(d / "2.mp4")
    with h5py.File(d / "3.hdf5", "a") as f:
        f["transforms/leftHand"][5, 0, 3] = np.nan
    write_egodex_clip(tmp_path / "short", 4, n=15, seed=4)
    shutil.copy(tmp_path / "short/4.mp4", d / "4.mp4")  # 15 video frames for 20 poses
    (d / "5.mp4").unlink()
    write_egodex_clip(d, 6, seed=6, session="not-a-session", old_description=True)
    out = tmp_path / "egodex"
    fig = converters.run(make_config("egodex", tmp_path / "raw", out, resolution=RES, vcodec="h264"))
    assert rejections(out) == {
        "egodex:part1/pour/1": "truncated_hdf5", "egodex:part1/pour/2": "mp4_unreadable",
        "egodex:part1/pour/3": "nan_pose", "egodex:part1/pour/4": "stream_length_mismatch",
        "egodex:part1/pour/5": "mp4_missing",
    }
    assert fig["episodes"] == 2 and fig["rejections"] == 5
    assert validate_dataset(out) == []
    recs = read_jsonl(out / "meta/umibridge/episodes.jsonl")
    assert [r["episode_id"] for r in recs] == ["egodex:part1/pour/0", "egodex:part1/pour/6"]
    assert recs[1]["task"] == "old style text" and recs[1]["operator"] is None and recs[1]["scene"] is None


def test_umi_zarr_corruptions_are_named(tmp_path):
    raw = tmp_path / "raw"
    write_umi_session(raw / "wipe/s001", (24, 30))
    write_umi_session(raw / "wipe/s002", (24, 30))
    write_umi_session(raw / "wipe/s003", (24, 30))
    rewrite_zip(raw / "wipe/s002/dataset.zarr.zip", drop_prefix="data/robot1_eef_pos")
    ends = np.array([24, 60], dtype=np.int64).tobytes()  # the data holds 54 frames
    rewrite_zip(raw / "wipe/s003/dataset.zarr.zip", replace={"meta/episode_ends/0": ends})
    out = tmp_path / "umi"
    converters.run(make_config("hifi_umi", raw, out, resolution=RES, vcodec="h264"))
    assert rejections(out) == {
        "hifi_umi:wipe/s002#0": "missing_key", "hifi_umi:wipe/s002#1": "missing_key",
        "hifi_umi:wipe/s003#0": "episode_ends_mismatch", "hifi_umi:wipe/s003#1": "episode_ends_mismatch",
    }
    assert [r["episode_id"] for r in read_jsonl(out / "meta/umibridge/episodes.jsonl")] == [
        "hifi_umi:wipe/s001#0", "hifi_umi:wipe/s001#1"]
    assert validate_dataset(out) == []


@pytest.mark.skipif(not KIN_CFG.is_file(), reason="Marvin kinematics config absent")
def test_marvin_corruptions_are_named(tmp_path):
    d = tmp_path / "raw/fold/s001"
    for i in range(5):
        write_marvin_file(d / f"episode_{i:06d}.hdf5", seed=i)
    with h5py.File(d / "episode_000001.hdf5", "a") as f:
        t = f["images/head/timestamp_ns"][()]
        t[[3, 4]] = t[[4, 3]]
        f["images/head/timestamp_ns"][...] = t
    with h5py.File(d / "episode_000002.hdf5", "a") as f:
        f["observations/arms/qpos"][7, 2] = np.nan
    with h5py.File(d / "episode_000003.hdf5", "a") as f:  # the arm log stops half-way through the episode
        g = f["observations/arms"]
        t, q = g["timestamp_ns"][()], g["qpos"][()]
        del g["timestamp_ns"], g["qpos"]
        g["timestamp_ns"], g["qpos"] = t[: len(t) // 2], q[: len(t) // 2]
    p = d / "episode_000004.hdf5"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 3])
    out = tmp_path / "marvin"
    converters.run(make_config("marvin", tmp_path / "raw", out, resolution=RES, vcodec="h264",
                               kinematics_config=KIN_CFG))
    assert rejections(out) == {
        "marvin:fold/s001/episode_000001": "non_monotonic_timestamps",
        "marvin:fold/s001/episode_000002": "nan_pose",
        "marvin:fold/s001/episode_000003": "stream_length_mismatch",
        "marvin:fold/s001/episode_000004": "truncated_hdf5",
    }
    assert validate_dataset(out) == []


@pytest.mark.skipif(not KIN_CFG.is_file(), reason="Marvin kinematics config absent")
def test_marvin_format_reason_is_the_raise_sites_not_words_in_the_message(tmp_path):
    """A folder or @format value that says "missing" does not turn a bad header into ``missing_key``."""
    import pickle

    from umibridge.converters.base import EpisodeRef, RejectedEpisode
    from umibridge.converters.marvin.config_marvin import MarvinConfig
    from umibridge.converters.marvin.marvin import MarvinConverter
    from umibridge.formats.marvin_teleop import MarvinFormatError

    src = tmp_path / "missing_frames"
    cfg = MarvinConfig(src=src, kinematics_config=KIN_CFG)
    for i, (key, value) in enumerate([("format", "missing"), ("schema_version", 2)]):
        p = src / f"episode_{i:06d}.hdf5"
        write_marvin_file(p, seed=i)
        with h5py.File(p, "a") as f:
            f.attrs[key] = value
        with pytest.raises(RejectedEpisode) as rejected:
            MarvinConverter().load(EpisodeRef(f"marvin:{p.stem}", p.name, (p.name,)), cfg)
        assert rejected.value.reason == "bad_shape", rejected.value.detail
    err = pickle.loads(pickle.dumps(MarvinFormatError("missing_key", "x.hdf5: missing dataset 'qpos'")))
    assert (err.reason, str(err)) == ("missing_key", "x.hdf5: missing dataset 'qpos'")


def _content(out: Path) -> dict:
    """Everything a reader sees: data rows, episode index, identity records, decoded video frames."""
    import av
    import pyarrow.parquet as pq

    c = {"data": [pq.read_table(p).to_pylist() for p in sorted((out / "data").rglob("*.parquet"))]}
    eps = [pq.read_table(p).drop_columns([]).to_pylist() for p in sorted((out / "meta/episodes").rglob("*.parquet"))]
    c["episodes"] = eps
    c["identity"] = read_jsonl(out / "meta/umibridge/episodes.jsonl")
    c["exclusions"] = read_jsonl(out / "exclusions.jsonl")
    for mp4 in sorted((out / "videos").rglob("*.mp4")):
        with av.open(str(mp4)) as f:
            frames = [fr.to_ndarray(format="rgb24") for fr in f.decode(video=0)]
        c[str(mp4.relative_to(out))] = np.stack(frames).tobytes()
    return c


def descendants(pid: int) -> set[int]:
    """Live (not zombie) processes below ``pid``, from /proc."""
    parent_of = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z":
            parent_of[int(stat.parent.name)] = int(fields[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parent_of.items() if parent in frontier} - found
        found |= frontier
    return found


def assert_all_exit(pids: set[int]) -> None:
    """Every one of ``pids`` exits (the kernel delivers their parent-death signal within moments;
    the bound is only there so that a leak fails instead of hanging)."""
    def running(pid: int) -> bool:
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except OSError:
            return False

    deadline = time.monotonic() + 60
    alive = set(pids)
    while alive and time.monotonic() < deadline:
        alive = {p for p in alive if running(p)}
        time.sleep(0.05)
    assert not alive, f"processes of the killed run still alive: {sorted(alive)}"


def _committed(units: Path) -> int:
    return len([p for p in units.glob("*") if not p.name.endswith(".partial")]) if units.is_dir() else 0


# One codec: the kill points and the resume do not depend on it (both codecs' bytes are checked in
# test_convert_writer); libsvtav1 is LeRobot's default and the slower encoder, so the kills land mid-encode.
@pytest.mark.parametrize("vcodec", ["libsvtav1"])
def test_sigkill_at_random_points_then_resume_gives_identical_content(tmp_path, vcodec):
    raw = tmp_path / "raw"
    write_umi_session(raw / "wipe/s001", (24, 30, 20, 26, 22, 28))
    write_umi_session(raw / "wipe/s002", (24, 30))
    rewrite_zip(raw / "wipe/s002/dataset.zarr.zip", drop_prefix="data/camera0_rgb")
    clean = tmp_path / "clean"
    converters.run(make_config("hifi_umi", raw, clean, resolution=RES, vcodec=vcodec,
                               executor=ConvertExecutorConfig(workers=2)))

    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "umibridge.cli", "convert", "hifi-umi", "--src", str(raw), "--out", str(out),
           "--resolution", RES, "--vcodec", vcodec, "--executor.workers", "2"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    units = out.with_name(".killed.staging") / "units"
    rng = random.Random(0)
    # kill points follow progress, not wall time (the machine is shared): after 1 and 4 committed
    # units plus a random delay (mid-episode: encoding, manifest writing), then during aggregation
    triggers = [lambda: _committed(units) >= 1, lambda: _committed(units) >= 4,
                lambda: out.with_name(out.name + ".partial").exists()]
    kills = 0
    for trigger in triggers:
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
        while proc.poll() is None and not trigger():
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 0.3))
        children = descendants(proc.pid)
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.wait()
        assert_all_exit(children)  # no worker (nor datatrove's manager process) outlives the killed run
        # no reader ever sees a half dataset: the output is either absent or whole
        assert not out.exists() or validate_dataset(out, decode=False) == []
    assert kills >= 2
    subprocess.run(cmd, check=True, env=env, capture_output=True, cwd=tmp_path)
    assert validate_dataset(out) == []
    assert not list(tmp_path.rglob("*.partial"))
    assert _content(out) == _content(clean)
